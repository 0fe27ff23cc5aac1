// CUDA pointwise kernels (see kernels/elementwise.h).
#include <algorithm>

#include "kernels/cuda/check.cuh"
#include "kernels/cuda/reduce_util.cuh"
#include "kernels/cuda/scratch.cuh"
#include "kernels/device.h"
#include "kernels/elementwise.h"

namespace waffle::kernels::cuda {
namespace {

constexpr int kThreads = 256;
#define GRID_STRIDE(i, n) \
  for (int64_t i = blockIdx.x * (int64_t)blockDim.x + threadIdx.x; i < (n); i += (int64_t)gridDim.x * blockDim.x)

__global__ void relu_fwd_k(const float* x, float* y, int64_t n) {
  GRID_STRIDE(i, n) y[i] = fmaxf(x[i], 0.f);
}
__global__ void relu_bwd_k(const float* y, const float* dy, float* dx, int64_t n) {
  GRID_STRIDE(i, n) dx[i] = y[i] > 0.f ? dy[i] : 0.f;
}
__global__ void gelu_fwd_k(const float* x, float* y, int64_t n) {
  GRID_STRIDE(i, n) y[i] = 0.5f * x[i] * (1.f + erff(x[i] * 0.70710678118654752f));
}
__global__ void gelu_bwd_k(const float* x, const float* dy, float* dx, int64_t n) {
  GRID_STRIDE(i, n) {
    float cdf = 0.5f * (1.f + erff(x[i] * 0.70710678118654752f));
    float pdf = 0.3989422804014327f * expf(-0.5f * x[i] * x[i]);
    dx[i] = dy[i] * (cdf + x[i] * pdf);
  }
}
__global__ void binary_k(BinaryOp op, const float* a, const float* b, float* y, int64_t n) {
  GRID_STRIDE(i, n) {
    float u = a[i], v = b[i];
    y[i] = op == BinaryOp::Add ? u + v : op == BinaryOp::Sub ? u - v : u * v;
  }
}
__global__ void scale_k(const float* x, float s, float* y, int64_t n) { GRID_STRIDE(i, n) y[i] = s * x[i]; }
__global__ void channel_scale_k(const float* x, const float* w, float* y, ChannelShape sh) {
  const int64_t n = sh.B * sh.C * sh.S;
  GRID_STRIDE(i, n) y[i] = w[(i / sh.S) % sh.C] * x[i];
}
// dw[c] = sum over (b, s) of x dy, in two passes with a fixed order (bitwise reproducible):
// a block per (channel, batch, chunk of kScaleChunk positions) writes its double partial, then a
// thread per channel adds its partials in order. (One block per channel, as before session 6,
// left 256 blocks for 80,000 products each: 0.41 ms of the training step's backward per layer.)
constexpr int64_t kScaleChunk = 4096;
// keep (or null): the samples' factors, applied to each (batch, chunk) part in double.
__global__ void channel_scale_partial_k(const float* __restrict__ x, const float* __restrict__ dy,
                                        const float* __restrict__ keep, double* __restrict__ partial,
                                        ChannelShape sh, int64_t chunks) {
  const int64_t c = blockIdx.y, part = blockIdx.x, b = part / chunks, s0 = (part % chunks) * kScaleChunk;
  const int64_t base = (b * sh.C + c) * sh.S, s1 = min(s0 + kScaleChunk, sh.S);
  const float f = keep ? keep[b] : 1.f;
  double acc = 0;
  if (f != 0.f)  // a dropped sample adds nothing: its loads are skipped (uniform over the block)
    for (int64_t s = s0 + threadIdx.x; s < s1; s += blockDim.x) acc += double(x[base + s]) * double(dy[base + s]);
  acc = block_sum(acc);
  if (threadIdx.x == 0) partial[c * gridDim.x + part] = keep ? double(f) * acc : acc;
}
__global__ void channel_scale_finalize_k(const double* __restrict__ partial, int64_t parts, int64_t C,
                                         float* __restrict__ dw) {
  GRID_STRIDE(c, C) {
    double acc = 0;
    for (int64_t p = 0; p < parts; ++p) acc += partial[c * parts + p];
    dw[c] = static_cast<float>(acc);
  }
}
__global__ void sample_scale_k(const float* x, const float* s, float* y, int64_t B, int64_t S) {
  GRID_STRIDE(i, B * S) y[i] = s[i / S] * x[i];
}
// A row (b, c) of S positions per blockIdx.y step: the factor and the weight are read once a row,
// no division per element. __fmul_rn / __fadd_rn: the unfused ops' roundings (no contraction
// into an FMA), so the result is theirs bit for bit.
__global__ void scaled_residual_k(const float* __restrict__ x, const float* __restrict__ h,
                                  const float* __restrict__ w, const float* __restrict__ keep,
                                  float* __restrict__ y, int64_t C, int64_t S, int64_t rows) {
  for (int64_t r = blockIdx.y; r < rows; r += gridDim.y) {
    const float f = keep ? keep[r / C] : 1.f, wc = w[r % C];
    const int64_t base = r * S;
    for (int64_t s = blockIdx.x * (int64_t)blockDim.x + threadIdx.x; s < S; s += (int64_t)gridDim.x * blockDim.x) {
      const float v = __fmul_rn(f, __fmul_rn(wc, h[base + s]));
      y[base + s] = x ? __fadd_rn(x[base + s], v) : v;
    }
  }
}

}  // namespace

// At most 8192 blocks (~8 waves of an H100): large tensors loop in the threads instead of
// launching a block per 256 elements (the embedding's [B, F, N, K] passes ran at ~1 TB/s so).
#define LAUNCH(kernel, n, ...)                                                         \
  do {                                                                                 \
    if ((n) == 0) return;                                                              \
    kernel<<<grid_for((n), kThreads, 8192), kThreads, 0, as_cuda(st)>>>(__VA_ARGS__);  \
    WAFFLE_CUDA_LAUNCH_CHECK(#kernel);                                                 \
  } while (0)

void relu_fwd(const float* x, float* y, int64_t n, Stream st) { LAUNCH(relu_fwd_k, n, x, y, n); }
void relu_bwd(const float* y, const float* dy, float* dx, int64_t n, Stream st) {
  LAUNCH(relu_bwd_k, n, y, dy, dx, n);
}
void gelu_fwd(const float* x, float* y, int64_t n, Stream st) { LAUNCH(gelu_fwd_k, n, x, y, n); }
void gelu_bwd(const float* x, const float* dy, float* dx, int64_t n, Stream st) {
  LAUNCH(gelu_bwd_k, n, x, dy, dx, n);
}
void binary_fwd(BinaryOp op, const float* a, const float* b, float* y, int64_t n, Stream st) {
  LAUNCH(binary_k, n, op, a, b, y, n);
}
void scale_fwd(const float* x, double s, float* y, int64_t n, Stream st) {
  LAUNCH(scale_k, n, x, static_cast<float>(s), y, n);
}
void channel_scale_fwd(const float* x, const float* w, float* y, ChannelShape sh, Stream st) {
  LAUNCH(channel_scale_k, sh.B * sh.C * sh.S, x, w, y, sh);
}
void channel_scale_bwd_weight(const float* x, const float* dy, float* dw, ChannelShape sh, Stream st,
                              const float* keep) {
  if (sh.C == 0) return;
  const int64_t chunks = std::max<int64_t>(1, (sh.S + kScaleChunk - 1) / kScaleChunk), parts = sh.B * chunks;
  if (parts == 0) {  // no positions: the sums are empty
    WAFFLE_CUDA_CHECK(cudaMemsetAsync(dw, 0, sizeof(float) * sh.C, as_cuda(st)));
    return;
  }
  WAFFLE_CHECK(parts < (int64_t(1) << 31) && sh.C <= 65535, "channel_scale backward: B = ", sh.B, ", C = ", sh.C,
               ", S = ", sh.S, " exceed the CUDA grid");
  const Scratch partials(sizeof(double) * sh.C * parts, st);
  double* partial = partials.as<double>();
  channel_scale_partial_k<<<dim3(static_cast<unsigned>(parts), static_cast<unsigned>(sh.C)), kThreads, 0,
                            as_cuda(st)>>>(x, dy, keep, partial, sh, chunks);
  WAFFLE_CUDA_LAUNCH_CHECK("channel_scale_bwd_weight (partials)");
  channel_scale_finalize_k<<<grid_for(sh.C, kThreads), kThreads, 0, as_cuda(st)>>>(partial, parts, sh.C, dw);
  WAFFLE_CUDA_LAUNCH_CHECK("channel_scale_bwd_weight (finalize)");
}
void sample_scale_fwd(const float* x, const float* s, float* y, int64_t B, int64_t S, Stream st) {
  LAUNCH(sample_scale_k, B * S, x, s, y, B, S);
}
void scaled_residual_fwd(const float* x, const float* h, const float* w, const float* keep, float* y,
                         ChannelShape sh, Stream st) {
  const int64_t rows = sh.B * sh.C;
  if (rows == 0 || sh.S == 0) return;
  const unsigned across = static_cast<unsigned>(std::min<int64_t>((sh.S + kThreads - 1) / kThreads, 64));
  const unsigned down = static_cast<unsigned>(std::min<int64_t>(rows, 65535));
  scaled_residual_k<<<dim3(across, down), kThreads, 0, as_cuda(st)>>>(x, h, w, keep, y, sh.C, sh.S, rows);
  WAFFLE_CUDA_LAUNCH_CHECK("scaled_residual");
}

}  // namespace waffle::kernels::cuda
