// CPU channel mix of a training layer (see kernels/channel_mix_train.h): the unfused kernels in
// the order the unfused ops run them, so its values are theirs. Only h outlives the call.

#include "kernels/channel_mix_train.h"
#include "kernels/elementwise.h"
#include "kernels/gemm.h"
#include "kernels/norm.h"

namespace waffle::kernels::cpu {
namespace {

GemmShape product(const ChannelMixTrainShape& s, int64_t in, int64_t out) {
  GemmShape g;
  g.B = s.B, g.Ci = in, g.Co = out, g.S = s.N;
  return g;
}

// Buffers within the scratch start 64 bytes apart at least (16 elements): Eigen's row sums (the
// biases' gradients) order their terms by a buffer's alignment, and the engine's tensors, which
// the unfused ops use, are 64-byte aligned.
int64_t padded(int64_t n) { return (n + 15) / 16 * 16; }

}  // namespace

int64_t channel_mix_train_scratch(const ChannelMixTrainShape& s, bool backward) {
  const int64_t tokens = padded(s.B * s.F * s.N);
  return backward ? 2 * tokens + padded(s.B * s.H * s.N) + 2 * padded(s.F) : tokens;
}

template <class T>
void channel_mix_train_fwd(const T* x, const ChannelMixTrainWeights<T>& w, T* y, T* h, T* save_mean, T* save_invstd,
                           T* scratch, const ChannelMixTrainShape& s) {
  T* xhat = scratch;  // then the second product's output
  batch_norm_fwd<T>(x, w.bn_weight, w.bn_bias, w.running_mean, w.running_var, xhat, save_mean, save_invstd,
                    batch_norm_training(s.B, s.F, s.N, s.momentum, s.eps));
  conv1x1_fwd<T>(xhat, w.w1, w.b1, h, product(s, s.F, s.H));
  relu_fwd<T>(h, h, s.B * s.H * s.N);
  T* z = scratch;
  conv1x1_fwd<T>(h, w.w2, w.b2, z, product(s, s.H, s.F));
  scaled_residual_fwd<T>(x, z, w.scale, w.keep, y, ChannelShape{s.B, s.F, s.N});
}

template <class T>
void channel_mix_train_bwd(const T* x, const T* h, const T* dy, const T* save_mean, const T* save_invstd,
                           const ChannelMixTrainWeights<T>& w, const ChannelMixTrainGrads<T>& g, T* scratch,
                           const ChannelMixTrainShape& s) {
  const int64_t tokens = s.B * s.F * s.N, hidden = s.B * s.H * s.N;
  const ChannelShape sh{s.B, s.F, s.N};
  const GemmShape p1 = product(s, s.F, s.H), p2 = product(s, s.H, s.F);
  // Two token buffers, each used twice: z then xhat, dz then dxhat.
  T *z = scratch, *dz = z + padded(tokens), *dh = dz + padded(tokens), *mean = dh + padded(hidden),
    *invstd = mean + padded(s.F);
  T *xhat = z, *dxhat = dz;
  // The residual branch's output again (scaled_residual's weight gradient reads it).
  conv1x1_fwd<T>(h, w.w2, w.b2, z, p2);
  channel_scale_bwd_weight<T>(z, dy, g.dscale, sh, w.keep);
  scaled_residual_fwd<T>(nullptr, dy, w.scale, w.keep, dz, sh);
  conv1x1_bwd_input<T>(dz, w.w2, dh, p2);
  conv1x1_bwd_weight<T>(h, dz, g.dw2, g.db2, p2);
  relu_bwd<T>(h, dh, dh, hidden);
  // xhat again, from the batch's statistics (the same values: the same kernel on the same x).
  const BatchNormParams bn = batch_norm_training(s.B, s.F, s.N, s.momentum, s.eps);
  batch_norm_fwd<T>(x, w.bn_weight, w.bn_bias, nullptr, nullptr, xhat, mean, invstd, bn);
  conv1x1_bwd_input<T>(dh, w.w1, dxhat, p1);
  conv1x1_bwd_weight<T>(xhat, dh, g.dw1, g.db1, p1);
  batch_norm_bwd<T>(x, dxhat, w.bn_weight, save_mean, save_invstd, g.dx, g.dbn_weight, g.dbn_bias, bn);
  binary_fwd<T>(BinaryOp::Add, g.dx, dy, g.dx, tokens);
}

#define WAFFLE_INSTANTIATE(T)                                                                                    \
  template void channel_mix_train_fwd<T>(const T*, const ChannelMixTrainWeights<T>&, T*, T*, T*, T*, T*,          \
                                         const ChannelMixTrainShape&);                                            \
  template void channel_mix_train_bwd<T>(const T*, const T*, const T*, const T*, const T*,                       \
                                         const ChannelMixTrainWeights<T>&, const ChannelMixTrainGrads<T>&, T*,  \
                                         const ChannelMixTrainShape&);
WAFFLE_INSTANTIATE(float)
WAFFLE_INSTANTIATE(double)

}  // namespace waffle::kernels::cpu
