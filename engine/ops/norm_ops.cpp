// Engine ops over kernels/norm: batch_norm (x [B, C, ...], per-channel statistics over B and
// the trailing dims, running statistics updated in place in training) and layer_norm
// (x [B, C, N], statistics over C per point). Each validates its inputs, runs the kernel and
// records a backward that reuses the statistics the forward normalized with.
#include "engine/ops/op_util.h"
#include "kernels/norm.h"

namespace waffle::ops {
namespace kc = kernels::cpu;
namespace kg = kernels::cuda;
using namespace waffle::detail;

namespace {

// weight / bias / running statistics: optional, C elements, same device and dtype as x.
void check_channel_param(const char* op, const char* name, const Tensor& t, const Tensor& x, int64_t C) {
  if (!t.defined()) return;
  check_float(op, name, t);
  check_same(op, x, "x", t, name);
  WAFFLE_CHECK(t.numel() == C, op, ": '", name, "' is ", t.describe(), " but x ", shape_str(x.shape()),
               " has ", C, " channels (dim 1); expected ", C, " elements");
}

template <class T> const T* ptr(const Tensor& t) { return t.defined() ? t.data<T>() : nullptr; }

Tensor grad_buffer(bool needed, const Shape& shape, const Tensor& like) {
  return needed ? Tensor::empty(shape, like.dtype(), like.device()) : Tensor();
}

struct BatchNormBackward : Node {
  Tensor x, weight, mean, invstd;
  kernels::BatchNormParams p;
  BatchNormBackward() : Node("batch_norm") {}
  std::vector<Tensor> backward(const Tensor& g_in) override {
    Tensor dy = g_in.contiguous();
    Tensor dx = grad_buffer(needs_grad(0), input_shapes[0], dy);
    Tensor dw = grad_buffer(needs_grad(1), input_shapes[1], dy);
    Tensor db = grad_buffer(needs_grad(2), input_shapes[2], dy);
    WAFFLE_DISPATCH("batch_norm", dy, T,
                    kc::batch_norm_bwd<T>(x.data<T>(), dy.data<T>(), ptr<T>(weight), mean.data<T>(),
                                          invstd.data<T>(), mut_ptr<T>(dx), mut_ptr<T>(dw), mut_ptr<T>(db), p),
                    [&] {
                      Tensor ws = Tensor::empty({kg::batch_norm_workspace_doubles(p)}, DType::F64, dy.device());
                      kg::batch_norm_bwd(x.data<float>(), dy.data<float>(), ptr<float>(weight),
                                         mean.data<float>(), invstd.data<float>(), mut_ptr<float>(dx),
                                         mut_ptr<float>(dw), mut_ptr<float>(db), p, ws.data<double>(), stream);
                    }());
    return {dx, dw, db};
  }
  void release() override { x = weight = mean = invstd = Tensor(); }
};

struct LayerNormBackward : Node {
  Tensor x, weight, mean, rstd;
  kernels::LayerNormParams p;
  LayerNormBackward() : Node("layer_norm") {}
  std::vector<Tensor> backward(const Tensor& g_in) override {
    Tensor dy = g_in.contiguous();
    Tensor dx = grad_buffer(needs_grad(0), input_shapes[0], dy);
    Tensor dw = grad_buffer(needs_grad(1), input_shapes[1], dy);
    Tensor db = grad_buffer(needs_grad(2), input_shapes[2], dy);
    WAFFLE_DISPATCH("layer_norm", dy, T,
                    kc::layer_norm_bwd<T>(x.data<T>(), dy.data<T>(), ptr<T>(weight), mean.data<T>(),
                                          rstd.data<T>(), mut_ptr<T>(dx), mut_ptr<T>(dw), mut_ptr<T>(db), p),
                    [&] {
                      Tensor ws = Tensor::empty({kg::layer_norm_workspace_doubles(p)}, DType::F64, dy.device());
                      kg::layer_norm_bwd(x.data<float>(), dy.data<float>(), ptr<float>(weight),
                                         mean.data<float>(), rstd.data<float>(), mut_ptr<float>(dx),
                                         mut_ptr<float>(dw), mut_ptr<float>(db), p, ws.data<double>(), stream);
                    }());
    return {dx, dw, db};
  }
  void release() override { x = weight = mean = rstd = Tensor(); }
};

}  // namespace

Tensor batch_norm(const Tensor& x_in, const Tensor& weight_in, const Tensor& bias_in,
                  Tensor& running_mean, Tensor& running_var, bool training, double momentum, double eps) {
  const char* op = "batch_norm";
  check_float(op, "x", x_in);
  WAFFLE_CHECK(x_in.ndim() >= 2, op, ": x ", x_in.describe(), " needs [B, C, ...]");
  const int64_t B = x_in.size(0), C = x_in.size(1);
  const int64_t S = x_in.numel() / std::max<int64_t>(1, B * C);
  check_channel_param(op, "weight", weight_in, x_in, C);
  check_channel_param(op, "bias", bias_in, x_in, C);
  check_channel_param(op, "running_mean", running_mean, x_in, C);
  check_channel_param(op, "running_var", running_var, x_in, C);
  WAFFLE_CHECK(eps > 0, op, ": eps ", eps, " must be positive");
  if (training) {
    WAFFLE_CHECK(B * S > 1, op, ": training needs more than one value per channel, but x ",
                 shape_str(x_in.shape()), " has ", B * S, "; use eval mode or a larger batch");
    WAFFLE_CHECK(momentum >= 0 && momentum <= 1, op, ": momentum ", momentum, " must be in [0, 1]");
  } else {
    WAFFLE_CHECK(running_mean.defined() && running_var.defined(), op,
                 ": eval mode needs running_mean and running_var (got ",
                 running_mean.defined() ? "" : "no running_mean ", running_var.defined() ? "" : "no running_var",
                 ")");
  }
  for (const Tensor* t : {&running_mean, &running_var})
    WAFFLE_CHECK(!t->defined() || t->is_contiguous(), op, ": running statistics ", t->describe(),
                 " are updated in place and must be contiguous");

  Tensor x = x_in.contiguous();
  Tensor weight = weight_in.defined() ? weight_in.contiguous() : Tensor();
  Tensor bias = bias_in.defined() ? bias_in.contiguous() : Tensor();
  Tensor y = empty_like(x);
  Tensor mean = Tensor::empty({C}, x.dtype(), x.device()), invstd = Tensor::empty({C}, x.dtype(), x.device());
  kernels::BatchNormParams p;
  p.B = B;
  p.C = C;
  p.S = S;
  p.training = training;
  p.momentum = momentum;
  p.eps = eps;
  WAFFLE_DISPATCH(op, x, T,
                  kc::batch_norm_fwd<T>(x.data<T>(), ptr<T>(weight), ptr<T>(bias), mut_ptr<T>(running_mean),
                                        mut_ptr<T>(running_var), y.data<T>(), mean.data<T>(), invstd.data<T>(), p),
                  [&] {
                    Tensor ws = Tensor::empty({kg::batch_norm_workspace_doubles(p)}, DType::F64, x.device());
                    kg::batch_norm_fwd(x.data<float>(), ptr<float>(weight), ptr<float>(bias),
                                       mut_ptr<float>(running_mean), mut_ptr<float>(running_var), y.data<float>(),
                                       mean.data<float>(), invstd.data<float>(), p, ws.data<double>(), stream);
                  }());
  if (auto n = make_node<BatchNormBackward>({&x_in, &weight_in, &bias_in})) {
    n->x = x.detach();
    if (weight.defined()) n->weight = weight.detach();
    n->mean = mean;
    n->invstd = invstd;
    n->p = p;
    attach(y, n);
  }
  return y;
}

Tensor layer_norm(const Tensor& x_in, const Tensor& weight_in, const Tensor& bias_in, double eps) {
  const char* op = "layer_norm";
  check_float(op, "x", x_in);
  WAFFLE_CHECK(x_in.ndim() == 3, op, ": x ", x_in.describe(), " needs [B, C, N] (normalized over C)");
  const int64_t C = x_in.size(1);
  check_channel_param(op, "weight", weight_in, x_in, C);
  check_channel_param(op, "bias", bias_in, x_in, C);
  WAFFLE_CHECK(eps > 0, op, ": eps ", eps, " must be positive");
  Tensor x = x_in.contiguous();
  Tensor weight = weight_in.defined() ? weight_in.contiguous() : Tensor();
  Tensor bias = bias_in.defined() ? bias_in.contiguous() : Tensor();
  kernels::LayerNormParams p;
  p.B = x.size(0);
  p.C = C;
  p.N = x.size(2);
  p.eps = eps;
  Tensor y = empty_like(x);
  Tensor mean = Tensor::empty({p.B, p.N}, x.dtype(), x.device()), rstd = Tensor::empty({p.B, p.N}, x.dtype(), x.device());
  WAFFLE_DISPATCH(op, x, T,
                  kc::layer_norm_fwd<T>(x.data<T>(), ptr<T>(weight), ptr<T>(bias), y.data<T>(), mean.data<T>(),
                                        rstd.data<T>(), p),
                  kg::layer_norm_fwd(x.data<float>(), ptr<float>(weight), ptr<float>(bias), y.data<float>(),
                                     mean.data<float>(), rstd.data<float>(), p, stream));
  if (auto n = make_node<LayerNormBackward>({&x_in, &weight_in, &bias_in})) {
    n->x = x.detach();
    if (weight.defined()) n->weight = weight.detach();
    n->mean = mean;
    n->rstd = rstd;
    n->p = p;
    attach(y, n);
  }
  return y;
}

}  // namespace waffle::ops
