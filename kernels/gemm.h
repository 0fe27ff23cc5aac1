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

// One term of ops::linear_sum: y (+)= w x over B samples of N points, x [B, C, N] (channels
// first) or [B, N, C] (x_last), f32 or f16 (x_f16: w then comes as f16 too, the product in fp16
// with fp32 sums), w [F, C], y f32 [B, F, N] or [B, N, F] (y_last); accumulate adds to y.
struct LinearTermShape {
  int64_t B = 1, N = 1, C = 1, F = 1;
  bool x_last = false, x_f16 = false, y_last = false, accumulate = false;
  bool tf32 = false;  // f32 terms: TF32 tensor cores for the product
};

namespace cuda {
void linear_term_fwd(const void* x, const void* w, float* y, const LinearTermShape& t, Stream s);
// y [B, F, N] (y_last false) or [B, N, F] = bias[f] at every point.
void bias_fill(const float* bias, float* y, int64_t B, int64_t N, int64_t F, bool y_last, Stream s);
// y = bias + w x in one pass for a channels-first f32 term x [B, C, N] of few channels
// (bias_small_product_fits(C)), w [F, C]: the fill and that term together.
bool bias_small_product_fits(int64_t C);
void bias_small_product(const float* bias, const float* x, const float* w, float* y, int64_t B, int64_t N, int64_t C,
                        int64_t F, bool y_last, Stream s);
void conv1x1_fwd(const float* x, const float* w, const float* bias, float* y, const GemmShape& g, Stream s);
void conv1x1_bwd_input(const float* dy, const float* w, float* dx, const GemmShape& g, Stream s);
void conv1x1_bwd_weight(const float* x, const float* dy, float* dw, float* dbias, const GemmShape& g,
                        Stream s);
}  // namespace cuda

}  // namespace waffle::kernels
