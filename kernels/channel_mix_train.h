// The channel mix of a training layer in one op (SPEC section 3), BatchNorm with the batch's
// statistics:  xhat = bn(x),  h = relu(w1 xhat + b1),  y = x + keep[b] scale (w2 h + b2).
//   x, y [B, F, N]; h [B, H, N] (kept for backward: the only saved activation besides x);
//   bn_weight / bn_bias / b2 / scale [F], w1 [H, F], b1 [H], w2 [F, H]; keep [B] the
//   DropPath factors (null: all 1). save_mean / save_invstd [F]: the batch statistics;
//   running_mean / running_var (null: not kept) updated as kernels/norm.h's batch norm does.
// Backward writes every gradient (each pointer non-null).
// cpu: the unfused kernels in sequence (batch_norm, conv1x1, relu, conv1x1, scaled_residual
//   and their backwards), templated on float/double: the reference the CUDA form is checked on.
// cuda: float, no per-layer temporaries beyond one [B, H, N] in backward. xhat lives in y's
//   buffer until the first product has read it; the products are cuBLAS's (TF32 if `tf32`).
//   The bias and ReLU are one pass over h; LayerScale and DropPath go into the second product
//   (scale folded into w2's rows, keep[b] its alpha) accumulating onto y = x + keep scale b2.
//   Backward never forms the gradient of xhat or of w2 h: with Q = sum dh' xnorm^T and
//   db1 = sum dh' (dh' the pre-activation gradient), BatchNorm's sums over positions are
//   sum dxhat = w1^T db1 and sum dxhat xnorm = colsum(w1 . Q); dw1 = Q diag(bn_weight) +
//   db1 bn_bias^T; dscale = rowsum(w2 . dW) + b2 sum keep dy (dW = sum keep dy h^T). dx is then
//   one pass dy - k (m1 + xnorm m2) and one product accumulating (w1 diag(k))^T dh' onto it.
#pragma once
#include <cstdint>

#include "kernels/common.h"

namespace waffle::kernels {

struct ChannelMixTrainShape {
  int64_t B = 1, F = 1, H = 1, N = 1;
  double momentum = 0.1, eps = 1e-5;
  bool tf32 = false;  // CUDA only: TF32 tensor cores for the products
};

template <class T>
struct ChannelMixTrainWeights {
  const T *bn_weight = nullptr, *bn_bias = nullptr, *w1 = nullptr, *b1 = nullptr, *w2 = nullptr, *b2 = nullptr,
          *scale = nullptr;
  T *running_mean = nullptr, *running_var = nullptr;
  const T* keep = nullptr;            // [B] (device memory on CUDA) or null
  const double* keep_host = nullptr;  // CUDA: the same factors on the host (the products' alphas)
};

template <class T>
struct ChannelMixTrainGrads {
  T *dx = nullptr, *dbn_weight = nullptr, *dbn_bias = nullptr, *dw1 = nullptr, *db1 = nullptr, *dw2 = nullptr,
    *db2 = nullptr, *dscale = nullptr;
};

namespace cpu {
// scratch: channel_mix_train_scratch(s, backward) elements (the caller's: its allocator keeps
// large blocks warm, where fresh pages cost the CPU a third of the layer's time).
int64_t channel_mix_train_scratch(const ChannelMixTrainShape& s, bool backward);
template <class T>
void channel_mix_train_fwd(const T* x, const ChannelMixTrainWeights<T>& w, T* y, T* h, T* save_mean, T* save_invstd,
                           T* scratch, const ChannelMixTrainShape& s);
template <class T>
void channel_mix_train_bwd(const T* x, const T* h, const T* dy, const T* save_mean, const T* save_invstd,
                           const ChannelMixTrainWeights<T>& w, const ChannelMixTrainGrads<T>& g, T* scratch,
                           const ChannelMixTrainShape& s);
}  // namespace cpu

namespace cuda {
void channel_mix_train_fwd(const float* x, const ChannelMixTrainWeights<float>& w, float* y, float* h,
                           float* save_mean, float* save_invstd, const ChannelMixTrainShape& s, Stream st);
void channel_mix_train_bwd(const float* x, const float* h, const float* dy, const float* save_mean,
                           const float* save_invstd, const ChannelMixTrainWeights<float>& w,
                           const ChannelMixTrainGrads<float>& g, const ChannelMixTrainShape& s, Stream st);
}  // namespace cuda

}  // namespace waffle::kernels
