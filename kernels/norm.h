// Normalization kernels: batch norm (per-channel statistics over batch and positions) and
// layer norm over the channels of points.
// Layout: batch norm x [B, C, S] (S = product of the trailing dims: N, H*W or N*K);
//         layer norm x [B, C, N], statistics per column (b, n), stored as [B, N].
// Per-channel statistics (save_mean, save_invstd) are what the forward normalized with: the
// batch's (biased variance) in training, the running ones in eval; backward reads them back.
// weight / bias may be null (no affine: weight 1, bias 0); running_mean / running_var may be
// null in training (no running statistics kept). Backward outputs that are null are skipped.
// cpu: templated on float/double, double accumulators, OpenMP over channels (batch norm) or
//      columns (layer norm).
// cuda: float, deterministic without atomics. A per-channel reduction cuts the channel's
//      B*S elements into a fixed number of chunks (a function of the shape only); one block
//      per (chunk, channel) reduces its chunk in double in a fixed tree order, and one thread
//      per channel adds the chunk partials in order. Elementwise passes use a 2-d grid of
//      (position blocks, rows b*C + c). Layer norm's per-column statistics: a block of 8 warps
//      covers 32 columns, each warp a strided eighth of the channels, the 8 partials added in
//      order through shared memory.
#pragma once
#include <cstdint>

#include "kernels/common.h"

namespace waffle::kernels {

struct BatchNormParams {
  int64_t B = 1, C = 1, S = 1;
  bool training = true;
  double momentum = 0.1, eps = 1e-5;
};

// Training with the batch's statistics over x [B, C, S] (the fused training mixes' BatchNorm).
inline BatchNormParams batch_norm_training(int64_t B, int64_t C, int64_t S, double momentum, double eps) {
  BatchNormParams p;
  p.B = B, p.C = C, p.S = S, p.training = true, p.momentum = momentum, p.eps = eps;
  return p;
}

struct LayerNormParams {
  int64_t B = 1, C = 1, N = 1;
  double eps = 1e-5;
};

namespace cpu {
// Training: y from the batch statistics, save_* written, running_* (if non-null) updated as
//   running_mean = (1 - momentum) running_mean + momentum mean
//   running_var  = (1 - momentum) running_var  + momentum var * M / (M - 1)   (M = B*S > 1).
// Eval: y from the running statistics, which save_* copy (save_invstd = 1/sqrt(var + eps)).
template <class T>
void batch_norm_fwd(const T* x, const T* weight, const T* bias, T* running_mean, T* running_var,
                    T* y, T* save_mean, T* save_invstd, const BatchNormParams& p);
// Training: dx through the batch statistics; eval: dx = dy * weight * invstd.
// dweight = sum dy * xhat, dbias = sum dy over B and S (both modes).
template <class T>
void batch_norm_bwd(const T* x, const T* dy, const T* weight, const T* save_mean,
                    const T* save_invstd, T* dx, T* dweight, T* dbias, const BatchNormParams& p);

template <class T>
void layer_norm_fwd(const T* x, const T* weight, const T* bias, T* y, T* save_mean, T* save_rstd,
                    const LayerNormParams& p);
template <class T>
void layer_norm_bwd(const T* x, const T* dy, const T* weight, const T* save_mean,
                    const T* save_rstd, T* dx, T* dweight, T* dbias, const LayerNormParams& p);
}  // namespace cpu

namespace cuda {
// `workspace`: device memory of *_workspace_doubles(p) doubles (chunk partials and
// per-channel coefficients).
int64_t batch_norm_workspace_doubles(const BatchNormParams& p);
// y may be null: the statistics (save_*, running_*) only.
void batch_norm_fwd(const float* x, const float* weight, const float* bias, float* running_mean,
                    float* running_var, float* y, float* save_mean, float* save_invstd,
                    const BatchNormParams& p, double* workspace, Stream s);
void batch_norm_bwd(const float* x, const float* dy, const float* weight, const float* save_mean,
                    const float* save_invstd, float* dx, float* dweight, float* dbias,
                    const BatchNormParams& p, double* workspace, Stream s);

int64_t layer_norm_workspace_doubles(const LayerNormParams& p);
void layer_norm_fwd(const float* x, const float* weight, const float* bias, float* y,
                    float* save_mean, float* save_rstd, const LayerNormParams& p, Stream s);
void layer_norm_bwd(const float* x, const float* dy, const float* weight, const float* save_mean,
                    const float* save_rstd, float* dx, float* dweight, float* dbias,
                    const LayerNormParams& p, double* workspace, Stream s);
}  // namespace cuda

}  // namespace waffle::kernels
