// CUDA pointwise kernels (see kernels/elementwise.h).
#include "kernels/cuda/check.cuh"
#include "kernels/cuda/reduce_util.cuh"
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
// One block per channel; a fixed reduction order, so the result is bitwise reproducible.
__global__ void channel_scale_bwd_weight_k(const float* x, const float* dy, float* dw, ChannelShape sh) {
  const int64_t c = blockIdx.x;
  float acc = 0.f;
  for (int64_t b = 0; b < sh.B; ++b) {
    const int64_t base = (b * sh.C + c) * sh.S;
    for (int64_t s = threadIdx.x; s < sh.S; s += blockDim.x) acc += x[base + s] * dy[base + s];
  }
  acc = block_sum(acc);
  if (threadIdx.x == 0) dw[c] = acc;
}
__global__ void sample_scale_k(const float* x, const float* s, float* y, int64_t B, int64_t S) {
  GRID_STRIDE(i, B * S) y[i] = s[i / S] * x[i];
}

}  // namespace

#define LAUNCH(kernel, n, ...)                                                      \
  do {                                                                              \
    if ((n) == 0) return;                                                           \
    kernel<<<grid_for((n), kThreads), kThreads, 0, as_cuda(st)>>>(__VA_ARGS__);     \
    WAFFLE_CUDA_LAUNCH_CHECK(#kernel);                                              \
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
void channel_scale_bwd_weight(const float* x, const float* dy, float* dw, ChannelShape sh, Stream st) {
  if (sh.C == 0) return;
  channel_scale_bwd_weight_k<<<static_cast<unsigned>(sh.C), kThreads, 0, as_cuda(st)>>>(x, dy, dw, sh);
  WAFFLE_CUDA_LAUNCH_CHECK("channel_scale_bwd_weight");
}
void sample_scale_fwd(const float* x, const float* s, float* y, int64_t B, int64_t S, Stream st) {
  LAUNCH(sample_scale_k, B * S, x, s, y, B, S);
}

}  // namespace waffle::kernels::cuda
