// CPU channel mix of a training layer (see kernels/channel_mix_train.h): the unfused kernels in
// the order the unfused ops run them, so its values are theirs. Only h outlives the call.
#include <cstdlib>
#include <new>

#include "kernels/channel_mix_train.h"
#include "kernels/elementwise.h"
#include "kernels/gemm.h"
#include "kernels/norm.h"

namespace waffle::kernels::cpu {
namespace {

// Scratch at the engine's tensor alignment (64 bytes): Eigen's row sums (the biases' gradients)
// order their terms by the buffer's alignment, so this keeps them the unfused ops' bits.
template <class T>
struct Buffer {
  T* p;
  explicit Buffer(int64_t n) : p(static_cast<T*>(std::aligned_alloc(64, ((n * sizeof(T) + 63) / 64) * 64 + 64))) {
    if (!p) throw std::bad_alloc();
  }
  ~Buffer() { std::free(p); }
  Buffer(const Buffer&) = delete;
  Buffer& operator=(const Buffer&) = delete;
  T* data() const { return p; }
};

BatchNormParams bn_params(const ChannelMixTrainShape& s) {
  BatchNormParams p;
  p.B = s.B, p.C = s.F, p.S = s.N, p.training = true, p.momentum = s.momentum, p.eps = s.eps;
  return p;
}
GemmShape product(const ChannelMixTrainShape& s, int64_t in, int64_t out) {
  GemmShape g;
  g.B = s.B, g.Ci = in, g.Co = out, g.S = s.N;
  return g;
}

}  // namespace

template <class T>
void channel_mix_train_fwd(const T* x, const ChannelMixTrainWeights<T>& w, T* y, T* h, T* save_mean, T* save_invstd,
                           const ChannelMixTrainShape& s) {
  const int64_t tokens = s.B * s.F * s.N;
  Buffer<T> xhat(tokens), z(tokens);
  batch_norm_fwd<T>(x, w.bn_weight, w.bn_bias, w.running_mean, w.running_var, xhat.data(), save_mean, save_invstd,
                    bn_params(s));
  conv1x1_fwd<T>(xhat.data(), w.w1, w.b1, h, product(s, s.F, s.H));
  relu_fwd<T>(h, h, s.B * s.H * s.N);
  conv1x1_fwd<T>(h, w.w2, w.b2, z.data(), product(s, s.H, s.F));
  scaled_residual_fwd<T>(x, z.data(), w.scale, w.keep, y, ChannelShape{s.B, s.F, s.N});
}

template <class T>
void channel_mix_train_bwd(const T* x, const T* h, const T* dy, const T* save_mean, const T* save_invstd,
                           const ChannelMixTrainWeights<T>& w, const ChannelMixTrainGrads<T>& g,
                           const ChannelMixTrainShape& s) {
  const int64_t tokens = s.B * s.F * s.N, hidden = s.B * s.H * s.N;
  const ChannelShape sh{s.B, s.F, s.N};
  const GemmShape p1 = product(s, s.F, s.H), p2 = product(s, s.H, s.F);
  // The residual branch's output again (scaled_residual's weight gradient reads it).
  Buffer<T> z(tokens), dz(tokens), dh(hidden), xhat(tokens), dxhat(tokens), mean(s.F), invstd(s.F);
  conv1x1_fwd<T>(h, w.w2, w.b2, z.data(), p2);
  channel_scale_bwd_weight<T>(z.data(), dy, g.dscale, sh, w.keep);
  scaled_residual_fwd<T>(nullptr, dy, w.scale, w.keep, dz.data(), sh);
  conv1x1_bwd_input<T>(dz.data(), w.w2, dh.data(), p2);
  conv1x1_bwd_weight<T>(h, dz.data(), g.dw2, g.db2, p2);
  relu_bwd<T>(h, dh.data(), dh.data(), hidden);
  // xhat again, from the batch's statistics (the same values: the same kernel on the same x).
  batch_norm_fwd<T>(x, w.bn_weight, w.bn_bias, nullptr, nullptr, xhat.data(), mean.data(), invstd.data(),
                    bn_params(s));
  conv1x1_bwd_input<T>(dh.data(), w.w1, dxhat.data(), p1);
  conv1x1_bwd_weight<T>(xhat.data(), dh.data(), g.dw1, g.db1, p1);
  batch_norm_bwd<T>(x, dxhat.data(), w.bn_weight, save_mean, save_invstd, g.dx, g.dbn_weight, g.dbn_bias,
                    bn_params(s));
  binary_fwd<T>(BinaryOp::Add, g.dx, dy, g.dx, tokens);
}

#define WAFFLE_INSTANTIATE(T)                                                                                    \
  template void channel_mix_train_fwd<T>(const T*, const ChannelMixTrainWeights<T>&, T*, T*, T*, T*,              \
                                         const ChannelMixTrainShape&);                                            \
  template void channel_mix_train_bwd<T>(const T*, const T*, const T*, const T*, const T*,                       \
                                         const ChannelMixTrainWeights<T>&, const ChannelMixTrainGrads<T>&,      \
                                         const ChannelMixTrainShape&);
WAFFLE_INSTANTIATE(float)
WAFFLE_INSTANTIATE(double)

}  // namespace waffle::kernels::cpu
