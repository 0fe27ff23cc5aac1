// 1x1 convolution as a batched matrix product, with groups.
// x [B, Ci, S], w [Co, Ci/G] (row-major), bias [Co] or null, y [B, Co, S]:
//   y[b, g*Cog + o, s] = sum_i w[g*Cog + o, i] * x[b, g*Cig + i, s] + bias[...].
// cpu: Eigen GEMM per (batch, group) on row-major maps (Eigen threads the GEMM with OpenMP).
// cuda: cuBLAS strided-batched SGEMM over the batch; strict fp32 unless `tf32` is set.
#pragma once
#include <cstdint>

#include "kernels/common.h"

namespace waffle::kernels {

struct GemmShape {
  int64_t B = 1, Ci = 1, Co = 1, S = 1;
  int groups = 1;
  bool tf32 = false;  // CUDA only: TF32 tensor cores for the products
};

namespace cpu {
template <class T> void conv1x1_fwd(const T* x, const T* w, const T* bias, T* y, const GemmShape& g);
template <class T> void conv1x1_bwd_input(const T* dy, const T* w, T* dx, const GemmShape& g);
// dw (and dbias if non-null) are overwritten with the gradient summed over the batch.
template <class T>
void conv1x1_bwd_weight(const T* x, const T* dy, T* dw, T* dbias, const GemmShape& g);
}  // namespace cpu

namespace cuda {
void conv1x1_fwd(const float* x, const float* w, const float* bias, float* y, const GemmShape& g, Stream s);
void conv1x1_bwd_input(const float* dy, const float* w, float* dx, const GemmShape& g, Stream s);
void conv1x1_bwd_weight(const float* x, const float* dy, float* dw, float* dbias, const GemmShape& g,
                        Stream s);
}  // namespace cuda

}  // namespace waffle::kernels
