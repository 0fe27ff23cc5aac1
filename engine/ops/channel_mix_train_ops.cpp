// channel_mix_train over kernels/channel_mix_train: a training layer's channel mix (BatchNorm
// with the batch's statistics, both products, LayerScale, DropPath and the residual add) as
// one op whose backward keeps only x and the hidden layer.
#include "engine/ops/op_util.h"
#include "kernels/channel_mix_train.h"

namespace waffle::ops {
namespace kc = kernels::cpu;
namespace kg = kernels::cuda;
using namespace waffle::detail;

namespace {

struct Params {  // the op's tensors, contiguous, in the order of its inputs after x
  Tensor bn_weight, bn_bias, w1, b1, w2, b2, scale, keep;
  std::vector<double> keep_host;
  template <class T> kernels::ChannelMixTrainWeights<T> weights(const Tensor& rm, const Tensor& rv) const {
    kernels::ChannelMixTrainWeights<T> w;
    w.bn_weight = bn_weight.data<T>(), w.bn_bias = bn_bias.data<T>(), w.w1 = w1.data<T>(), w.b1 = b1.data<T>();
    w.w2 = w2.data<T>(), w.b2 = b2.data<T>(), w.scale = scale.data<T>();
    w.running_mean = mut_ptr<T>(rm), w.running_var = mut_ptr<T>(rv);
    w.keep = keep.defined() ? keep.data<T>() : nullptr;
    w.keep_host = keep_host.empty() ? nullptr : keep_host.data();
    return w;
  }
};

struct ChannelMixTrainBackward : Node {
  Tensor x, h, mean, invstd;
  Params p;
  kernels::ChannelMixTrainShape s;
  ChannelMixTrainBackward() : Node("channel_mix_train") {}
  std::vector<Tensor> backward(const Tensor& g_in) override {
    Tensor dy = g_in.contiguous();
    std::vector<Tensor> grads;
    for (const Shape& shape : input_shapes) grads.push_back(Tensor::empty(shape, dy.dtype(), dy.device()));
    WAFFLE_DISPATCH("channel_mix_train", dy, T,
                    kc::channel_mix_train_bwd<T>(x.data<T>(), h.data<T>(), dy.data<T>(), mean.data<T>(),
                                                 invstd.data<T>(), p.weights<T>(Tensor(), Tensor()), pointers<T>(grads),
                                                 scratch(dy, true).data<T>(), s),
                    kg::channel_mix_train_bwd(x.data<float>(), h.data<float>(), dy.data<float>(), mean.data<float>(),
                                              invstd.data<float>(), p.weights<float>(Tensor(), Tensor()),
                                              pointers<float>(grads), s, stream));
    for (size_t i = 0; i < grads.size(); ++i)
      if (!needs_grad(int(i))) grads[i] = Tensor();
    return grads;
  }
  Tensor scratch(const Tensor& like, bool backward) const {
    return Tensor::empty({kc::channel_mix_train_scratch(s, backward)}, like.dtype());
  }
  template <class T> static kernels::ChannelMixTrainGrads<T> pointers(const std::vector<Tensor>& g) {
    return {g[0].data<T>(), g[1].data<T>(), g[2].data<T>(), g[3].data<T>(),
            g[4].data<T>(), g[5].data<T>(), g[6].data<T>(), g[7].data<T>()};
  }
  void release() override { x = h = mean = invstd = Tensor(); p = Params(); }
};

void check_matrix(const char* op, const char* name, const Tensor& t, const Tensor& x, int64_t rows, int64_t cols) {
  check_float(op, name, t);
  check_same(op, x, "x", t, name);
  WAFFLE_CHECK(t.ndim() >= 2 && t.size(0) == rows && t.numel() == rows * cols, op, ": ", name, " ", t.describe(),
               " needs [", rows, ", ", cols, ", 1...]");
}

}  // namespace

Tensor channel_mix_train(const Tensor& x_in, const BatchNormArgs& bn, const Tensor& w1_in, const Tensor& b1_in,
                         const Tensor& w2_in, const Tensor& b2_in, const Tensor& scale_in,
                         const std::vector<double>& keep) {
  const char* op = "channel_mix_train";
  check_float(op, "x", x_in);
  WAFFLE_CHECK(x_in.ndim() == 3, op, ": x ", x_in.describe(), " needs [B, F, N]");
  const int64_t B = x_in.size(0), F = x_in.size(1), N = x_in.size(2);
  WAFFLE_CHECK(w1_in.defined() && w1_in.ndim() >= 2, op, ": w1 needs [H, F, 1...]");
  const int64_t H = w1_in.size(0);
  check_training_batch_norm(op, bn, x_in);
  check_matrix(op, "w1", w1_in, x_in, H, F);
  check_vector(op, "b1", b1_in, x_in, H);
  check_matrix(op, "w2", w2_in, x_in, F, H);
  check_vector(op, "b2", b2_in, x_in, F);
  check_vector(op, "scale", scale_in, x_in, F);
  check_sample_factors(op, keep, B);

  Tensor x = x_in.contiguous();
  Params p{bn.weight.contiguous(), bn.bias.contiguous(), w1_in.contiguous(), b1_in.contiguous(), w2_in.contiguous(),
           b2_in.contiguous(), scale_in.contiguous(), sample_factors(keep, x), keep};
  kernels::ChannelMixTrainShape s;
  s.B = B, s.F = F, s.H = H, s.N = N, s.momentum = bn.momentum, s.eps = bn.eps, s.tf32 = use_tf32();
  Tensor y = empty_like(x), h = Tensor::empty({B, H, N}, x.dtype(), x.device());
  Tensor mean = Tensor::empty({F}, x.dtype(), x.device()), invstd = Tensor::empty({F}, x.dtype(), x.device());
  WAFFLE_DISPATCH(op, x, T,
                  kc::channel_mix_train_fwd<T>(x.data<T>(), p.weights<T>(bn.running_mean, bn.running_var), y.data<T>(),
                                               h.data<T>(), mean.data<T>(), invstd.data<T>(),
                                               Tensor::empty({kc::channel_mix_train_scratch(s, false)}, x.dtype()).data<T>(),
                                               s),
                  kg::channel_mix_train_fwd(x.data<float>(), p.weights<float>(bn.running_mean, bn.running_var),
                                            y.data<float>(), h.data<float>(), mean.data<float>(), invstd.data<float>(),
                                            s, stream));
  if (auto n = make_node<ChannelMixTrainBackward>(
          {&x_in, &bn.weight, &bn.bias, &w1_in, &b1_in, &w2_in, &b2_in, &scale_in})) {
    n->x = x.detach();
    n->h = h;
    n->mean = mean;
    n->invstd = invstd;
    n->p = p;
    for (Tensor* t : {&n->p.bn_weight, &n->p.bn_bias, &n->p.w1, &n->p.b1, &n->p.w2, &n->p.b2, &n->p.scale})
      *t = t->detach();
    n->s = s;
    attach(y, n);
  }
  return y;
}

}  // namespace waffle::ops
