// CUDA 1x1 convolution (see kernels/gemm.h) on cuBLAS. Our tensors are row-major; cuBLAS is
// column-major, so each product is issued transposed: Y^T = X^T W^T, etc.
#include <cublas_v2.h>

#include <algorithm>
#include <cstdint>

#include "kernels/cuda/check.cuh"
#include "kernels/cuda/cublas_handle.cuh"
#include "kernels/cuda/reduce_util.cuh"
#include "kernels/gemm.h"

namespace waffle::kernels::cuda {
namespace {

// y[b][o][:] = bias[o]: a row (b, o) per blockIdx.y, 16-byte stores where the rows allow (the
// per-element form with an index division wrote the embedding's 60 MB in 95 us on an H100).
template <int V>
__global__ void bias_broadcast_k(const float* __restrict__ bias, float* __restrict__ y, int64_t rows, int64_t Co,
                                 int64_t S) {
  for (int64_t row = blockIdx.y; row < rows; row += gridDim.y) {
    const float v = bias[row % Co];
    float* out = y + row * S;
    for (int64_t i = (int64_t(blockIdx.x) * blockDim.x + threadIdx.x) * V; i < S;
         i += int64_t(gridDim.x) * blockDim.x * V) {
      if constexpr (V == 4) *reinterpret_cast<float4*>(out + i) = make_float4(v, v, v, v);
      else out[i] = v;
    }
  }
}
// y[r][f] = bias[f] for the rows r of a [rows, F] matrix (the channels-last fill of bias_fill):
// a block a row at a time, its threads along it (an index division a element took 64-bit
// remainders over the 15 M elements of the embedding's tokens).
__global__ void bias_rows_k(const float* __restrict__ bias, float* __restrict__ y, int64_t rows, int64_t F) {
  for (int64_t r = blockIdx.x; r < rows; r += gridDim.x)
    for (int64_t f = threadIdx.x; f < F; f += blockDim.x) y[r * F + f] = bias[f];
}
// y = bias + w x for a term of few channels (C <= kSmallC, f32, channels first): the bias fill
// and that term's product in one pass (cuBLAS's product over K = 5 read and wrote the
// embedding's 60 MB tokens once more: 50 us beside the fill's 25, H100, session 18, ncu).
// Channels-last y: a block kSmallPoints points at a time, their x (strided by N) staged in
// shared memory by coalesced loads, its threads along f with w's row and the bias in registers
// (a block a point, each thread loading the point's C channels itself, waited on those loads
// point after point: 138 us for the embedding's 60 MB, H100, session 19, ncu); channels-first:
// a block row a (b, f), its threads along n. Sums in channel order from the bias, fp32.
constexpr int kSmallC = 8;
constexpr int kSmallPoints = 32;
template <bool kYLast>
__global__ void bias_small_product_k(const float* __restrict__ bias, const float* __restrict__ x,
                                     const float* __restrict__ w, float* __restrict__ y, int64_t B, int64_t N, int C,
                                     int64_t F) {
  if constexpr (kYLast) {
    __shared__ float xs[kSmallC][kSmallPoints];
    const int64_t rows = B * N;
    for (int64_t r0 = int64_t(blockIdx.x) * kSmallPoints; r0 < rows; r0 += int64_t(gridDim.x) * kSmallPoints) {
      for (int i = threadIdx.x; i < C * kSmallPoints; i += blockDim.x) {
        const int c = i / kSmallPoints, p = i % kSmallPoints;
        const int64_t r = r0 + p;
        xs[c][p] = r < rows ? x[((r / N) * C + c) * N + r % N] : 0.f;
      }
      __syncthreads();
      const int points = static_cast<int>(rows - r0 < kSmallPoints ? rows - r0 : kSmallPoints);
      for (int64_t f = threadIdx.x; f < F; f += blockDim.x) {
        float wv[kSmallC];
#pragma unroll
        for (int c = 0; c < kSmallC; ++c) wv[c] = c < C ? w[f * C + c] : 0.f;
        const float b0 = bias[f];
        for (int p = 0; p < points; ++p) {
          float acc = b0;
#pragma unroll
          for (int c = 0; c < kSmallC; ++c)
            if (c < C) acc = fmaf(wv[c], xs[c][p], acc);
          y[(r0 + p) * F + f] = acc;
        }
      }
      __syncthreads();  // xs is rewritten for the next points
    }
  } else {
    for (int64_t r = blockIdx.y; r < B * F; r += gridDim.y) {
      const int64_t b = r / F, f = r % F;
      float wv[kSmallC];
#pragma unroll
      for (int c = 0; c < kSmallC; ++c) wv[c] = c < C ? w[f * C + c] : 0.f;
      for (int64_t n = int64_t(blockIdx.x) * blockDim.x + threadIdx.x; n < N; n += int64_t(gridDim.x) * blockDim.x) {
        float acc = bias[f];
#pragma unroll
        for (int c = 0; c < kSmallC; ++c)
          if (c < C) acc = fmaf(wv[c], x[(b * C + c) * N + n], acc);
        y[r * N + n] = acc;
      }
    }
  }
}

// One block per output channel, fixed order: deterministic.
__global__ void bias_grad_k(const float* dy, float* dbias, int64_t B, int64_t Co, int64_t S) {
  const int64_t o = blockIdx.x;
  float acc = 0.f;
  for (int64_t b = 0; b < B; ++b)
    for (int64_t s = threadIdx.x; s < S; s += blockDim.x) acc += dy[(b * Co + o) * S + s];
  acc = block_sum(acc);
  if (threadIdx.x == 0) dbias[o] = acc;
}

}  // namespace

void bias_fill(const float* bias, float* y, int64_t B, int64_t N, int64_t F, bool y_last, Stream s) {
  if (B * N * F == 0) return;
  if (y_last) {
    const unsigned blocks = unsigned(std::min<int64_t>(B * N, 8192));
    bias_rows_k<<<blocks, 256, 0, as_cuda(s)>>>(bias, y, B * N, F);
    WAFFLE_CUDA_LAUNCH_CHECK("bias_fill (channels last)");
    return;
  }
  const int64_t rows = B * F;
  const bool vec = N % 4 == 0 && reinterpret_cast<uintptr_t>(y) % 16 == 0;
  const unsigned per_row = unsigned(std::min<int64_t>((N / (vec ? 4 : 1) + 255) / 256, 64));
  const dim3 grid(per_row, unsigned(std::min<int64_t>(rows, 65535)));
  if (vec) bias_broadcast_k<4><<<grid, 256, 0, as_cuda(s)>>>(bias, y, rows, F, N);
  else bias_broadcast_k<1><<<grid, 256, 0, as_cuda(s)>>>(bias, y, rows, F, N);
  WAFFLE_CUDA_LAUNCH_CHECK("bias_fill");
}

bool bias_small_product_fits(int64_t C) { return C >= 1 && C <= kSmallC; }

void bias_small_product(const float* bias, const float* x, const float* w, float* y, int64_t B, int64_t N, int64_t C,
                        int64_t F, bool y_last, Stream s) {
  WAFFLE_CHECK(bias_small_product_fits(C), "bias_small_product: C = ", C, " is not in [1, ", kSmallC, "]");
  if (B * N * F == 0) return;
  if (y_last) {
    const int64_t blocks = std::min<int64_t>((B * N + kSmallPoints - 1) / kSmallPoints, 8192);
    bias_small_product_k<true><<<unsigned(blocks), 256, 0, as_cuda(s)>>>(bias, x, w, y, B, N, int(C), F);
  } else {
    const dim3 grid(unsigned(std::min<int64_t>((N + 255) / 256, 64)), unsigned(std::min<int64_t>(B * F, 65535)));
    bias_small_product_k<false><<<grid, 256, 0, as_cuda(s)>>>(bias, x, w, y, B, N, int(C), F);
  }
  WAFFLE_CUDA_LAUNCH_CHECK("bias_small_product");
}

// Column-major, per sample: x is (N x C, ld N) channels first or (C x N, ld C) channels last,
// w (C x F, ld C), y (N x F, ld N) channels first or (F x N, ld F) channels last. Channels-first
// y = x w: A = x (transposed if channels last), B = w. Channels-last y = w^T x: A = w transposed,
// B = x (transposed if channels first).
void linear_term_fwd(const void* x, const void* w, float* y, const LinearTermShape& t, Stream s) {
  if (t.B * t.N * t.F == 0) return;
  const float alpha = 1.f, beta = t.accumulate ? 1.f : 0.f;
  const int ldx = static_cast<int>(t.x_last ? t.C : t.N), ldw = static_cast<int>(t.C);
  const cublasOperation_t x_op_cf = t.x_last ? CUBLAS_OP_T : CUBLAS_OP_N;  // as A of y = x w
  const cublasOperation_t x_op_cl = t.x_last ? CUBLAS_OP_N : CUBLAS_OP_T;  // as B of y = w^T x
  const void *A = t.y_last ? w : x, *Bm = t.y_last ? x : w;
  const cublasOperation_t op_a = t.y_last ? CUBLAS_OP_T : x_op_cf, op_b = t.y_last ? x_op_cl : CUBLAS_OP_N;
  const int lda = t.y_last ? ldw : ldx, ldb = t.y_last ? ldx : ldw;
  const long long stride_a = t.y_last ? 0 : t.C * t.N, stride_b = t.y_last ? t.C * t.N : 0;
  const int m = static_cast<int>(t.y_last ? t.F : t.N), n = static_cast<int>(t.y_last ? t.N : t.F);
  const int ldy = m;
  const cudaDataType_t type = t.x_f16 ? CUDA_R_16F : CUDA_R_32F;
  const cublasComputeType_t compute =
      t.x_f16 ? CUBLAS_COMPUTE_32F : (t.tf32 ? CUBLAS_COMPUTE_32F_FAST_TF32 : CUBLAS_COMPUTE_32F);
  WAFFLE_CUBLAS_CHECK(cublasGemmStridedBatchedEx(cublas_handle(s, t.tf32), op_a, op_b, m, n, static_cast<int>(t.C),
                                                 &alpha, A, type, lda, stride_a, Bm, type, ldb, stride_b, &beta, y,
                                                 CUDA_R_32F, ldy, t.F * t.N, static_cast<int>(t.B), compute,
                                                 CUBLAS_GEMM_DEFAULT));
}

void conv1x1_fwd(const float* x, const float* w, const float* bias, float* y, const GemmShape& g, Stream s) {
  const int64_t cig = g.Ci / g.groups, cog = g.Co / g.groups, n = g.B * g.Co * g.S;
  if (n == 0) return;
  float beta = 0.f;
  if (bias) {
    bias_fill(bias, y, g.B, g.S, g.Co, false, s);  // y [B, Co, S] = bias, the products added onto it
    beta = 1.f;
  }
  const float alpha = 1.f;
  cublasHandle_t h = cublas_handle(s, g.tf32);
  for (int gr = 0; gr < g.groups; ++gr)
    WAFFLE_CUBLAS_CHECK(cublasSgemmStridedBatched(
        h, CUBLAS_OP_N, CUBLAS_OP_N, (int)g.S, (int)cog, (int)cig, &alpha,
        x + gr * cig * g.S, (int)g.S, g.Ci * g.S,
        w + gr * cog * cig, (int)cig, 0, &beta,
        y + gr * cog * g.S, (int)g.S, g.Co * g.S, (int)g.B));
}

void conv1x1_bwd_input(const float* dy, const float* w, float* dx, const GemmShape& g, Stream s) {
  const int64_t cig = g.Ci / g.groups, cog = g.Co / g.groups;
  if (g.B * g.Ci * g.S == 0) return;
  const float alpha = 1.f, beta = 0.f;
  cublasHandle_t h = cublas_handle(s, g.tf32);
  for (int gr = 0; gr < g.groups; ++gr)
    WAFFLE_CUBLAS_CHECK(cublasSgemmStridedBatched(
        h, CUBLAS_OP_N, CUBLAS_OP_T, (int)g.S, (int)cig, (int)cog, &alpha,
        dy + gr * cog * g.S, (int)g.S, g.Co * g.S,
        w + gr * cog * cig, (int)cig, 0, &beta,
        dx + gr * cig * g.S, (int)g.S, g.Ci * g.S, (int)g.B));
}

void conv1x1_bwd_weight(const float* x, const float* dy, float* dw, float* dbias, const GemmShape& g,
                        Stream s) {
  const int64_t cig = g.Ci / g.groups, cog = g.Co / g.groups;
  const float alpha = 1.f;
  cublasHandle_t h = cublas_handle(s, g.tf32);
  for (int64_t b = 0; b < g.B; ++b) {
    const float beta = b == 0 ? 0.f : 1.f;  // accumulate over the batch in order
    for (int gr = 0; gr < g.groups; ++gr)
      WAFFLE_CUBLAS_CHECK(cublasSgemm(
          h, CUBLAS_OP_T, CUBLAS_OP_N, (int)cig, (int)cog, (int)g.S, &alpha,
          x + (b * g.Ci + gr * cig) * g.S, (int)g.S,
          dy + (b * g.Co + gr * cog) * g.S, (int)g.S, &beta,
          dw + gr * cog * cig, (int)cig));
  }
  if (g.B == 0) WAFFLE_CUDA_CHECK(cudaMemsetAsync(dw, 0, g.Co * cig * sizeof(float), as_cuda(s)));
  if (dbias) {
    bias_grad_k<<<(unsigned)g.Co, 256, 0, as_cuda(s)>>>(dy, dbias, g.B, g.Co, g.S);
    WAFFLE_CUDA_LAUNCH_CHECK("bias_grad");
  }
}

}  // namespace waffle::kernels::cuda
