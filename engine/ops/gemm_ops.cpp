// conv1x1 over kernels/gemm: the network's every pointwise linear layer.
#include "engine/ops/op_util.h"
#include "kernels/gemm.h"

namespace waffle::ops {
using namespace waffle::detail;

namespace {

struct Conv1x1Args {
  kernels::GemmShape g;
  Shape out_shape;
};

Conv1x1Args conv1x1_args(const Tensor& x, const Tensor& w, const Tensor& bias, int groups) {
  const char* op = "conv1x1";
  check_float(op, "x", x);
  check_float(op, "w", w);
  check_same(op, x, "x", w, "w");
  WAFFLE_CHECK(x.ndim() >= 2, op, ": x ", x.describe(), " needs [B, Ci, ...]");
  WAFFLE_CHECK(w.ndim() >= 2, op, ": w ", w.describe(), " needs [Co, Ci/groups, 1...]");
  for (int d = 2; d < w.ndim(); ++d)
    WAFFLE_CHECK(w.size(d) == 1, op, ": w ", w.describe(), " is not a 1x1 kernel");
  WAFFLE_CHECK(groups >= 1 && x.size(1) % groups == 0 && w.size(0) % groups == 0, op, ": ", groups,
               " groups do not divide Ci = ", x.size(1), " and Co = ", w.size(0));
  WAFFLE_CHECK(w.size(1) * groups == x.size(1), op, ": x has ", x.size(1), " channels but w ",
               shape_str(w.shape()), " expects ", w.size(1) * groups, " (", groups, " groups)");
  Conv1x1Args a;
  a.g.B = x.size(0);
  a.g.Ci = x.size(1);
  a.g.Co = w.size(0);
  a.g.S = x.numel() / std::max<int64_t>(1, a.g.B * a.g.Ci);
  a.g.groups = groups;
  a.g.tf32 = use_tf32();
  if (bias.defined()) {
    check_same(op, x, "x", bias, "bias");
    WAFFLE_CHECK(bias.numel() == a.g.Co, op, ": bias ", bias.describe(), " needs ", a.g.Co, " elements");
  }
  a.out_shape = x.shape();
  a.out_shape[1] = a.g.Co;
  return a;
}

struct Conv1x1Backward : Node {
  Tensor x, w;
  kernels::GemmShape g;
  Shape w_shape, b_shape;
  Conv1x1Backward() : Node("conv1x1") {}
  std::vector<Tensor> backward(const Tensor& g_in) override {
    Tensor dy = g_in.contiguous();
    Tensor dx, dw, db;
    if (needs_grad(0)) {
      dx = Tensor::empty(input_shapes[0], dy.dtype(), dy.device());
      WAFFLE_DISPATCH("conv1x1", dy, T,
                      kernels::cpu::conv1x1_bwd_input<T>(dy.data<T>(), w.data<T>(), dx.data<T>(), g),
                      kernels::cuda::conv1x1_bwd_input(dy.data<float>(), w.data<float>(), dx.data<float>(), g, stream));
    }
    if (needs_grad(1) || needs_grad(2)) {
      dw = Tensor::empty(w_shape, dy.dtype(), dy.device());
      if (needs_grad(2)) db = Tensor::empty(b_shape, dy.dtype(), dy.device());
      WAFFLE_DISPATCH("conv1x1", dy, T,
                      kernels::cpu::conv1x1_bwd_weight<T>(x.data<T>(), dy.data<T>(), dw.data<T>(),
                                                          db.defined() ? db.data<T>() : nullptr, g),
                      kernels::cuda::conv1x1_bwd_weight(x.data<float>(), dy.data<float>(), dw.data<float>(),
                                                        db.defined() ? db.data<float>() : nullptr, g, stream));
      if (!needs_grad(1)) dw = Tensor();
    }
    return {dx, dw, db};
  }
  void release() override { x = w = Tensor(); }
};

}  // namespace

Tensor conv1x1(const Tensor& x_in, const Tensor& w_in, const Tensor& bias_in, int groups) {
  Conv1x1Args a = conv1x1_args(x_in, w_in, bias_in, groups);
  Tensor x = x_in.contiguous(), w = w_in.contiguous();
  Tensor bias = bias_in.defined() ? bias_in.contiguous() : Tensor();
  Tensor y = Tensor::empty(a.out_shape, x.dtype(), x.device());
  WAFFLE_DISPATCH("conv1x1", x, T,
                  kernels::cpu::conv1x1_fwd<T>(x.data<T>(), w.data<T>(), bias.defined() ? bias.data<T>() : nullptr,
                                               y.data<T>(), a.g),
                  kernels::cuda::conv1x1_fwd(x.data<float>(), w.data<float>(),
                                             bias.defined() ? bias.data<float>() : nullptr, y.data<float>(), a.g, stream));
  if (auto n = make_node<Conv1x1Backward>({&x_in, &w_in, &bias_in})) {
    if (n->needs_grad(1) || n->needs_grad(2)) n->x = x.detach();
    if (n->needs_grad(0)) n->w = w.detach();
    n->g = a.g;
    n->w_shape = w_in.shape();
    n->b_shape = bias_in.defined() ? bias_in.shape() : Shape{};
    attach(y, n);
  }
  return y;
}

}  // namespace waffle::ops
