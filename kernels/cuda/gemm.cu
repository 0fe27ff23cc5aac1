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

void conv1x1_fwd(const float* x, const float* w, const float* bias, float* y, const GemmShape& g, Stream s) {
  const int64_t cig = g.Ci / g.groups, cog = g.Co / g.groups, n = g.B * g.Co * g.S;
  if (n == 0) return;
  float beta = 0.f;
  if (bias) {
    const int64_t rows = g.B * g.Co;
    const bool vec = g.S % 4 == 0 && reinterpret_cast<uintptr_t>(y) % 16 == 0;
    const unsigned per_row = unsigned(std::min<int64_t>((g.S / (vec ? 4 : 1) + 255) / 256, 64));
    const dim3 grid(per_row, unsigned(std::min<int64_t>(rows, 65535)));
    if (vec) bias_broadcast_k<4><<<grid, 256, 0, as_cuda(s)>>>(bias, y, rows, g.Co, g.S);
    else bias_broadcast_k<1><<<grid, 256, 0, as_cuda(s)>>>(bias, y, rows, g.Co, g.S);
    WAFFLE_CUDA_LAUNCH_CHECK("bias_broadcast");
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
