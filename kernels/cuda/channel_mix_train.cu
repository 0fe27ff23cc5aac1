// CUDA channel mix of a training layer (see kernels/channel_mix_train.h). Our tensors are
// row-major [B, C, N]; cuBLAS is column-major, so each product is issued transposed, as in
// kernels/cuda/gemm.cu. Elementwise passes take one block per (b, c) row of N positions, and
// per-row sums are one block's fixed tree (double): every run gives the same bits. The row loops
// are unrolled 4 times: more loads in flight (the passes ran near 60 % of HBM's rate).
#include <algorithm>

#include "kernels/channel_mix_train.h"
#include "kernels/cuda/check.cuh"
#include "kernels/cuda/cublas_handle.cuh"
#include "kernels/cuda/reduce_util.cuh"
#include "kernels/cuda/scratch.cuh"
#include "kernels/device.h"
#include "kernels/norm.h"

namespace waffle::kernels::cuda {
namespace {

constexpr int kThreads = 256;

// h = relu(h + b1[c]) over the rows of h [B, H, N].
__global__ void bias_relu_k(float* h, const float* b1, int64_t H, int64_t N) {
  const int64_t row = blockIdx.x;
  const float b = b1[row % H];
  float* r = h + row * N;
#pragma unroll 4
  for (int64_t n = threadIdx.x; n < N; n += blockDim.x) r[n] = fmaxf(r[n] + b, 0.f);
}
// y = x + keep[b] v[c] over [B, C, N].
__global__ void add_channel_k(const float* x, const float* v, const float* keep, float* y, int64_t C, int64_t N) {
  const int64_t row = blockIdx.x;
  const float a = (keep ? keep[row / C] : 1.f) * v[row % C];
#pragma unroll 4
  for (int64_t n = threadIdx.x; n < N; n += blockDim.x) y[row * N + n] = x[row * N + n] + a;
}
// dh = h > 0 ? dh : 0 in place, and each row's sum of the result.
__global__ void relu_mask_rowsum_k(const float* h, float* dh, double* rowsum, int64_t N) {
  const int64_t row = blockIdx.x;
  double acc = 0;
#pragma unroll 4
  for (int64_t n = threadIdx.x; n < N; n += blockDim.x) {
    const float v = h[row * N + n] > 0.f ? dh[row * N + n] : 0.f;
    dh[row * N + n] = v;
    acc += v;
  }
  acc = block_sum(acc);
  if (threadIdx.x == 0) rowsum[row] = acc;
}
// xn = (x - mean[c]) invstd[c]
__global__ void normalize_k(const float* x, const float* mean, const float* invstd, float* xn, int64_t C, int64_t N) {
  const int64_t row = blockIdx.x, c = row % C;
  const float m = mean[c], is = invstd[c];
#pragma unroll 4
  for (int64_t n = threadIdx.x; n < N; n += blockDim.x) xn[row * N + n] = (x[row * N + n] - m) * is;
}
// dx = dy - k[c] (m1[c] + xn m2[c]); xn may be dx itself (read before written, same element).
// And each row's sum of dy.
__global__ void bn_dx_partial_k(const float* dy, const float* xn, const float* coef, float* dx, double* rowsum,
                                int64_t C, int64_t N) {
  const int64_t row = blockIdx.x, c = row % C;
  const float k = coef[c], m1 = coef[C + c], m2 = coef[2 * C + c];
  double acc = 0;
#pragma unroll 4
  for (int64_t n = threadIdx.x; n < N; n += blockDim.x) {
    const float d = dy[row * N + n];
    acc += d;
    dx[row * N + n] = d - k * (m1 + xn[row * N + n] * m2);
  }
  acc = block_sum(acc);
  if (threadIdx.x == 0) rowsum[row] = acc;
}
// w2s = diag(scale) w2 [F, H], sb2 = scale b2.
__global__ void scale_rows_k(const float* w2, const float* b2, const float* scale, float* w2s, float* sb2, int64_t F,
                             int64_t H) {
  for (int64_t i = blockIdx.x * int64_t(blockDim.x) + threadIdx.x; i < F * H; i += int64_t(gridDim.x) * blockDim.x) {
    w2s[i] = scale[i / H] * w2[i];
    if (i % H == 0) sb2[i / H] = scale[i / H] * b2[i / H];
  }
}
// The first layer's and BatchNorm's gradients from Q [H, F] and the hidden rows' sums, one block
// per input channel j, its threads over the hidden channels i (block sums: a fixed tree):
// db1, dbn_weight, dbn_bias, dw1, the coefficients of dx (k, m1, m2) and w1k = w1 diag(k) for
// dx's product.
__global__ void __launch_bounds__(kThreads) first_layer_grads_k(const double* rs1, const float* q, const float* w1,
                                                               const float* bn_weight, const float* bn_bias,
                                                               const float* invstd, int64_t B, int64_t F, int64_t H,
                                                               double M, float* db1, float* dbn_weight,
                                                               float* dbn_bias, float* dw1, float* coef, float* w1k) {
  const int64_t j = blockIdx.x;
  const float gamma = bn_weight[j], beta = bn_bias[j], k = gamma * invstd[j];
  double sum_dxhat = 0, sum_dxhat_xn = 0;
  for (int64_t i = threadIdx.x; i < H; i += blockDim.x) {
    double d = 0;  // db1[i]: the samples' row sums in order
    for (int64_t b = 0; b < B; ++b) d += rs1[b * H + i];
    if (j == 0) db1[i] = float(d);
    const double w = w1[i * F + j], qij = q[i * F + j];
    sum_dxhat += w * d;
    sum_dxhat_xn += w * qij;
    dw1[i * F + j] = float(qij * gamma + d * beta);
    w1k[i * F + j] = w1[i * F + j] * k;
  }
  sum_dxhat = block_sum(sum_dxhat);
  sum_dxhat_xn = block_sum(sum_dxhat_xn);
  if (threadIdx.x != 0) return;
  dbn_weight[j] = float(sum_dxhat_xn);
  dbn_bias[j] = float(sum_dxhat);
  coef[j] = k;
  coef[F + j] = float(sum_dxhat / M);
  coef[2 * F + j] = float(sum_dxhat_xn / M);
}
// The second layer's and LayerScale's gradients from dW = sum keep dy h^T [F, H] and the token
// rows' sums, one block per output channel i, its threads over the hidden channels j.
__global__ void __launch_bounds__(kThreads) second_layer_grads_k(const double* rs2, const float* dw, const float* w2,
                                                                const float* b2, const float* scale,
                                                                const float* keep, int64_t B, int64_t F, int64_t H,
                                                                float* dw2, float* db2, float* dscale) {
  const int64_t i = blockIdx.x;
  const float s = scale[i];
  double ds = 0;
  for (int64_t j = threadIdx.x; j < H; j += blockDim.x) {
    ds += double(w2[i * H + j]) * dw[i * H + j];
    dw2[i * H + j] = s * dw[i * H + j];
  }
  ds = block_sum(ds);
  if (threadIdx.x != 0) return;
  double d = 0;
  for (int64_t b = 0; b < B; ++b) d += (keep ? keep[b] : 1.f) * rs2[b * F + i];
  dscale[i] = float(ds + double(b2[i]) * d);
  db2[i] = float(s * d);
}
unsigned blocks_for(int64_t n) { return grid_for(n, kThreads); }
void check_rows(int64_t rows) {
  WAFFLE_CHECK(rows < (int64_t(1) << 31), "channel_mix_train (CUDA): ", rows, " rows exceed one grid");
}

// Per-sample alphas: all equal (one strided-batched product) or not (one product a sample).
bool uniform_keep(const double* keep, int64_t B) {
  for (int64_t b = 1; keep && b < B; ++b)
    if (keep[b] != keep[0]) return false;
  return true;
}
float alpha_of(const double* keep, int64_t b) { return keep ? float(keep[b]) : 1.f; }

// OUT_b [m, N] = alpha_b op(W) IN_b [k, N] + beta OUT_b for every sample b, with W row-major
// [rows, w_cols]: op N (W is [m, k], forward) or T (W is [k, m], the input's gradient).
void per_sample_product(cublasHandle_t h, cublasOperation_t op, const float* w, int64_t w_cols, const float* in,
                        float* out, int64_t m, int64_t k, const ChannelMixTrainShape& s, const double* keep, float beta) {
  const int n = int(s.N);
  if (uniform_keep(keep, s.B)) {
    const float a = alpha_of(keep, 0);
    WAFFLE_CUBLAS_CHECK(cublasSgemmStridedBatched(h, CUBLAS_OP_N, op, n, int(m), int(k), &a, in, n, k * s.N, w,
                                                  int(w_cols), 0, &beta, out, n, m * s.N, int(s.B)));
    return;
  }
  for (int64_t b = 0; b < s.B; ++b) {
    const float a = alpha_of(keep, b);
    WAFFLE_CUBLAS_CHECK(cublasSgemm(h, CUBLAS_OP_N, op, n, int(m), int(k), &a, in + b * k * s.N, n, w, int(w_cols),
                                    &beta, out + b * m * s.N, n));
  }
}
// Y_b [Co, N] = alpha_b W [Co, Ci] X_b + beta Y_b.
void product_fwd(cublasHandle_t h, const float* w, const float* x, float* y, int64_t Ci, int64_t Co,
                 const ChannelMixTrainShape& s, const double* keep, float beta) {
  per_sample_product(h, CUBLAS_OP_N, w, Ci, x, y, Co, Ci, s, keep, beta);
}
// DX_b [Ci, N] = alpha_b W^T DY_b + beta DX_b (W [Co, Ci]).
void product_bwd_input(cublasHandle_t h, const float* w, const float* dy, float* dx, int64_t Ci, int64_t Co,
                       const ChannelMixTrainShape& s, const double* keep, float beta) {
  per_sample_product(h, CUBLAS_OP_T, w, Ci, dy, dx, Ci, Co, s, keep, beta);
}
// DW [Co, Ci] = sum_b keep_b DY_b X_b^T, the samples added in order. (Chunks of positions in a
// strided batch, summed after, were no faster: H100, fused fwd + bwd TF32 1.263 ms a product a
// sample, 1.229 / 1.271 / 1.463 / 1.342 ms in 4 / 8 / 16 / 32 chunks.)
void product_bwd_weight(cublasHandle_t h, const float* x, const float* dy, float* dw, int64_t Ci, int64_t Co,
                        const ChannelMixTrainShape& s, const double* keep) {
  for (int64_t b = 0; b < s.B; ++b) {
    const float a = alpha_of(keep, b), beta = b == 0 ? 0.f : 1.f;
    WAFFLE_CUBLAS_CHECK(cublasSgemm(h, CUBLAS_OP_T, CUBLAS_OP_N, int(Ci), int(Co), int(s.N), &a, x + b * Ci * s.N,
                                    int(s.N), dy + b * Co * s.N, int(s.N), &beta, dw, int(Ci)));
  }
}

}  // namespace

void channel_mix_train_fwd(const float* x, const ChannelMixTrainWeights<float>& w, float* y, float* h,
                           float* save_mean, float* save_invstd, const ChannelMixTrainShape& s, Stream st) {
  check_rows(s.B * std::max(s.F, s.H));
  WAFFLE_CHECK(s.N < (int64_t(1) << 31) && s.F * s.N < (int64_t(1) << 40),
               "channel_mix_train (CUDA): ", s.N, " positions exceed cuBLAS's int dimensions");
  const BatchNormParams p = batch_norm_training(s.B, s.F, s.N, s.momentum, s.eps);
  Scratch ws(kernels::cuda::batch_norm_workspace_doubles(p) * sizeof(double), st);
  Scratch small((s.F * s.H + s.F) * sizeof(float), st);
  float *w2s = small.as<float>(), *sb2 = w2s + s.F * s.H;
  const cudaStream_t cs = as_cuda(st);
  cublasHandle_t hb = cublas_handle(st, s.tf32);
  // xhat in y's buffer: the first product reads it before y is written.
  batch_norm_fwd(x, w.bn_weight, w.bn_bias, w.running_mean, w.running_var, y, save_mean, save_invstd, p,
                 ws.as<double>(), st);
  if (s.B * s.N == 0) return;
  product_fwd(hb, w.w1, y, h, s.F, s.H, s, nullptr, 0.f);
  bias_relu_k<<<unsigned(s.B * s.H), kThreads, 0, cs>>>(h, w.b1, s.H, s.N);
  WAFFLE_CUDA_LAUNCH_CHECK("channel_mix_train bias_relu");
  scale_rows_k<<<blocks_for(s.F * s.H), kThreads, 0, cs>>>(w.w2, w.b2, w.scale, w2s, sb2, s.F, s.H);
  WAFFLE_CUDA_LAUNCH_CHECK("channel_mix_train scale_rows");
  add_channel_k<<<unsigned(s.B * s.F), kThreads, 0, cs>>>(x, sb2, w.keep, y, s.F, s.N);
  WAFFLE_CUDA_LAUNCH_CHECK("channel_mix_train add_channel");
  product_fwd(hb, w2s, h, y, s.H, s.F, s, w.keep_host, 1.f);
}

void channel_mix_train_bwd(const float* x, const float* h, const float* dy, const float* save_mean,
                           const float* save_invstd, const ChannelMixTrainWeights<float>& w,
                           const ChannelMixTrainGrads<float>& g, const ChannelMixTrainShape& s, Stream st) {
  check_rows(s.B * std::max(s.F, s.H));
  const cudaStream_t cs = as_cuda(st);
  cublasHandle_t hb = cublas_handle(st, s.tf32);
  Scratch dh_buf(s.B * s.H * s.N * sizeof(float), st);
  Scratch sums((s.B * s.H + s.B * s.F) * sizeof(double), st);
  Scratch small((4 * s.F * s.H + s.F) * sizeof(float), st);
  float* dh = dh_buf.as<float>();
  double *rs1 = sums.as<double>(), *rs2 = rs1 + s.B * s.H;
  float *w2s = small.as<float>(), *sb2 = w2s + s.F * s.H, *dw = sb2 + s.F, *q = dw + s.F * s.H, *w1k = q + s.F * s.H;
  Scratch coef_buf(3 * s.F * sizeof(float), st);
  float* coef = coef_buf.as<float>();
  scale_rows_k<<<blocks_for(s.F * s.H), kThreads, 0, cs>>>(w.w2, w.b2, w.scale, w2s, sb2, s.F, s.H);
  WAFFLE_CUDA_LAUNCH_CHECK("channel_mix_train scale_rows");
  product_bwd_weight(hb, h, dy, dw, s.H, s.F, s, w.keep_host);
  product_bwd_input(hb, w2s, dy, dh, s.H, s.F, s, w.keep_host, 0.f);
  relu_mask_rowsum_k<<<unsigned(s.B * s.H), kThreads, 0, cs>>>(h, dh, rs1, s.N);
  WAFFLE_CUDA_LAUNCH_CHECK("channel_mix_train relu_mask_rowsum");
  // xnorm in dx's buffer: Q's product and dx's first pass read it there.
  normalize_k<<<unsigned(s.B * s.F), kThreads, 0, cs>>>(x, save_mean, save_invstd, g.dx, s.F, s.N);
  WAFFLE_CUDA_LAUNCH_CHECK("channel_mix_train normalize");
  product_bwd_weight(hb, g.dx, dh, q, s.F, s.H, s, nullptr);
  first_layer_grads_k<<<unsigned(s.F), kThreads, 0, cs>>>(rs1, q, w.w1, w.bn_weight, w.bn_bias, save_invstd, s.B, s.F,
                                                          s.H, double(s.B * s.N), g.db1, g.dbn_weight, g.dbn_bias,
                                                          g.dw1, coef, w1k);
  WAFFLE_CUDA_LAUNCH_CHECK("channel_mix_train first_layer_grads");
  // dx's first pass also sums dy's rows (the second layer's bias and LayerScale need them).
  bn_dx_partial_k<<<unsigned(s.B * s.F), kThreads, 0, cs>>>(dy, g.dx, coef, g.dx, rs2, s.F, s.N);
  WAFFLE_CUDA_LAUNCH_CHECK("channel_mix_train bn_dx_partial");
  second_layer_grads_k<<<unsigned(s.F), kThreads, 0, cs>>>(rs2, dw, w.w2, w.b2, w.scale, w.keep, s.B, s.F, s.H,
                                                           g.dw2, g.db2, g.dscale);
  WAFFLE_CUDA_LAUNCH_CHECK("channel_mix_train second_layer_grads");
  product_bwd_input(hb, w1k, dh, g.dx, s.F, s.H, s, nullptr, 1.f);
}

}  // namespace waffle::kernels::cuda
