// Engine ops over kernels/elementwise: relu, gelu, add, sub, mul, scale, channel_scale,
// drop_path, scaled_residual. Each validates its inputs, runs the kernel and records its backward.
#include "engine/ops/op_util.h"
#include "kernels/elementwise.h"

namespace waffle::ops {
namespace kc = kernels::cpu;
namespace kg = kernels::cuda;
using namespace waffle::detail;

namespace {

Tensor binary(kernels::BinaryOp op, const char* name, const Tensor& a_in, const Tensor& b_in) {
  check_float(name, "a", a_in);
  check_float(name, "b", b_in);
  check_same(name, a_in, "a", b_in, "b");
  WAFFLE_CHECK(a_in.shape() == b_in.shape(), name, ": shapes ", shape_str(a_in.shape()), " and ",
               shape_str(b_in.shape()), " differ (no broadcasting)");
  Tensor a = a_in.contiguous(), b = b_in.contiguous(), y = empty_like(a);
  const int64_t n = a.numel();
  WAFFLE_DISPATCH(name, a, T, kc::binary_fwd<T>(op, a.data<T>(), b.data<T>(), y.data<T>(), n),
                  kg::binary_fwd(op, a.data<float>(), b.data<float>(), y.data<float>(), n, stream));
  return y;
}

struct AddBackward : Node {
  double sign_b;
  AddBackward(const char* op, double s) : Node(op), sign_b(s) {}
  std::vector<Tensor> backward(const Tensor& g) override {
    return {needs_grad(0) ? g : Tensor(), needs_grad(1) ? (sign_b > 0 ? g : scale(g, -1.0)) : Tensor()};
  }
};
struct MulBackward : Node {
  Tensor a, b;
  MulBackward() : Node("mul") {}
  std::vector<Tensor> backward(const Tensor& g) override {
    return {needs_grad(0) ? mul(g, b) : Tensor(), needs_grad(1) ? mul(g, a) : Tensor()};
  }
  void release() override { a = b = Tensor(); }
};
struct ReluBackward : Node {
  Tensor y;
  ReluBackward() : Node("relu") {}
  std::vector<Tensor> backward(const Tensor& g_in) override {
    Tensor g = g_in.contiguous(), dx = empty_like(g);
    const int64_t n = g.numel();
    WAFFLE_DISPATCH("relu", g, T, kc::relu_bwd<T>(y.data<T>(), g.data<T>(), dx.data<T>(), n),
                    kg::relu_bwd(y.data<float>(), g.data<float>(), dx.data<float>(), n, stream));
    return {dx};
  }
  void release() override { y = Tensor(); }
};
struct GeluBackward : Node {
  Tensor x;
  GeluBackward() : Node("gelu") {}
  std::vector<Tensor> backward(const Tensor& g_in) override {
    Tensor g = g_in.contiguous(), dx = empty_like(g);
    const int64_t n = g.numel();
    WAFFLE_DISPATCH("gelu", g, T, kc::gelu_bwd<T>(x.data<T>(), g.data<T>(), dx.data<T>(), n),
                    kg::gelu_bwd(x.data<float>(), g.data<float>(), dx.data<float>(), n, stream));
    return {dx};
  }
  void release() override { x = Tensor(); }
};
struct ScaleBackward : Node {
  double s;
  explicit ScaleBackward(double s_) : Node("scale"), s(s_) {}
  std::vector<Tensor> backward(const Tensor& g) override { return {scale(g, s)}; }
};

kernels::ChannelShape channel_shape(const Tensor& x) {
  kernels::ChannelShape sh;
  sh.B = x.size(0);
  sh.C = x.size(1);
  sh.S = x.numel() / std::max<int64_t>(1, sh.B * sh.C);
  return sh;
}

Tensor channel_scale_impl(const Tensor& x, const Tensor& w) {
  Tensor y = empty_like(x);
  auto sh = channel_shape(x);
  WAFFLE_DISPATCH("channel_scale", x, T, kc::channel_scale_fwd<T>(x.data<T>(), w.data<T>(), y.data<T>(), sh),
                  kg::channel_scale_fwd(x.data<float>(), w.data<float>(), y.data<float>(), sh, stream));
  return y;
}

struct ChannelScaleBackward : Node {
  Tensor x, w;
  Shape w_shape;
  ChannelScaleBackward() : Node("channel_scale") {}
  std::vector<Tensor> backward(const Tensor& g_in) override {
    Tensor g = g_in.contiguous();
    Tensor dx = needs_grad(0) ? channel_scale_impl(g, w) : Tensor();
    Tensor dw;
    if (needs_grad(1)) {
      dw = Tensor::empty({w.numel()}, g.dtype(), g.device());
      auto sh = channel_shape(g);
      WAFFLE_DISPATCH("channel_scale", g, T,
                      kc::channel_scale_bwd_weight<T>(x.data<T>(), g.data<T>(), dw.data<T>(), sh),
                      kg::channel_scale_bwd_weight(x.data<float>(), g.data<float>(), dw.data<float>(), sh, stream));
      dw = dw.reshape(w_shape);
    }
    return {dx, dw};
  }
  void release() override { x = w = Tensor(); }
};

struct SampleScaleBackward : Node {
  Tensor s;
  SampleScaleBackward() : Node("drop_path") {}
  std::vector<Tensor> backward(const Tensor& g_in) override;
  void release() override { s = Tensor(); }
};

Tensor sample_scale(const Tensor& x_in, const Tensor& s) {
  Tensor x = x_in.contiguous(), y = empty_like(x);
  const int64_t B = x.size(0), S = x.numel() / std::max<int64_t>(1, B);
  WAFFLE_DISPATCH("drop_path", x, T, kc::sample_scale_fwd<T>(x.data<T>(), s.data<T>(), y.data<T>(), B, S),
                  kg::sample_scale_fwd(x.data<float>(), s.data<float>(), y.data<float>(), B, S, stream));
  return y;
}
std::vector<Tensor> SampleScaleBackward::backward(const Tensor& g) { return {sample_scale(g, s)}; }

Tensor scaled_residual_impl(const Tensor& x, const Tensor& h, const Tensor& w, const Tensor& keep) {
  Tensor y = empty_like(h);
  const auto sh = channel_shape(h);
  const bool with_x = x.defined(), with_keep = keep.defined();
  WAFFLE_DISPATCH("scaled_residual", h, T,
                  kc::scaled_residual_fwd<T>(with_x ? x.data<T>() : nullptr, h.data<T>(), w.data<T>(),
                                             with_keep ? keep.data<T>() : nullptr, y.data<T>(), sh),
                  kg::scaled_residual_fwd(with_x ? x.data<float>() : nullptr, h.data<float>(), w.data<float>(),
                                          with_keep ? keep.data<float>() : nullptr, y.data<float>(), sh, stream));
  return y;
}

// dx = g; dh = keep[b] w[c] g; dw[c] = sum over b of keep[b] sum over positions of h g.
struct ScaledResidualBackward : Node {
  Tensor h, w, keep;  // keep undefined: all 1
  Shape w_shape;
  ScaledResidualBackward() : Node("scaled_residual") {}
  std::vector<Tensor> backward(const Tensor& g_in) override {
    Tensor g = g_in.contiguous();
    Tensor dh = needs_grad(1) ? scaled_residual_impl(Tensor(), g, w, keep) : Tensor();
    Tensor dw;
    if (needs_grad(2)) {
      dw = Tensor::empty({w.numel()}, g.dtype(), g.device());
      const auto sh = channel_shape(g);
      const bool with_keep = keep.defined();
      WAFFLE_DISPATCH("scaled_residual", g, T,
                      kc::channel_scale_bwd_weight<T>(h.data<T>(), g.data<T>(), dw.data<T>(), sh,
                                                      with_keep ? keep.data<T>() : nullptr),
                      kg::channel_scale_bwd_weight(h.data<float>(), g.data<float>(), dw.data<float>(), sh, stream,
                                                   with_keep ? keep.data<float>() : nullptr));
      dw = dw.reshape(w_shape);
    }
    return {needs_grad(0) ? g_in : Tensor(), dh, dw};
  }
  void release() override { h = w = keep = Tensor(); }
};

}  // namespace

Tensor add(const Tensor& a, const Tensor& b) {
  Tensor y = binary(kernels::BinaryOp::Add, "add", a, b);
  if (auto n = make_node<AddBackward>({&a, &b}, "add", 1.0)) attach(y, n);
  return y;
}
Tensor sub(const Tensor& a, const Tensor& b) {
  Tensor y = binary(kernels::BinaryOp::Sub, "sub", a, b);
  if (auto n = make_node<AddBackward>({&a, &b}, "sub", -1.0)) attach(y, n);
  return y;
}
Tensor mul(const Tensor& a, const Tensor& b) {
  Tensor y = binary(kernels::BinaryOp::Mul, "mul", a, b);
  if (auto n = make_node<MulBackward>({&a, &b})) {
    if (n->needs_grad(0)) n->b = b.detach().contiguous();
    if (n->needs_grad(1)) n->a = a.detach().contiguous();
    attach(y, n);
  }
  return y;
}

Tensor relu(const Tensor& x_in) {
  check_float("relu", "x", x_in);
  Tensor x = x_in.contiguous(), y = empty_like(x);
  const int64_t n = x.numel();
  WAFFLE_DISPATCH("relu", x, T, kc::relu_fwd<T>(x.data<T>(), y.data<T>(), n),
                  kg::relu_fwd(x.data<float>(), y.data<float>(), n, stream));
  if (auto node = make_node<ReluBackward>({&x_in})) {
    node->y = y.detach();
    attach(y, node);
  }
  return y;
}

Tensor gelu(const Tensor& x_in) {
  check_float("gelu", "x", x_in);
  Tensor x = x_in.contiguous(), y = empty_like(x);
  const int64_t n = x.numel();
  WAFFLE_DISPATCH("gelu", x, T, kc::gelu_fwd<T>(x.data<T>(), y.data<T>(), n),
                  kg::gelu_fwd(x.data<float>(), y.data<float>(), n, stream));
  if (auto node = make_node<GeluBackward>({&x_in})) {
    node->x = x.detach();
    attach(y, node);
  }
  return y;
}

Tensor scale(const Tensor& x_in, double s) {
  check_float("scale", "x", x_in);
  Tensor x = x_in.contiguous(), y = empty_like(x);
  const int64_t n = x.numel();
  WAFFLE_DISPATCH("scale", x, T, kc::scale_fwd<T>(x.data<T>(), s, y.data<T>(), n),
                  kg::scale_fwd(x.data<float>(), s, y.data<float>(), n, stream));
  if (auto node = make_node<ScaleBackward>({&x_in}, s)) attach(y, node);
  return y;
}

Tensor channel_scale(const Tensor& x_in, const Tensor& w) {
  check_float("channel_scale", "x", x_in);
  check_float("channel_scale", "w", w);
  check_same("channel_scale", x_in, "x", w, "w");
  WAFFLE_CHECK(x_in.ndim() >= 2 && w.numel() == x_in.size(1), "channel_scale: x ", x_in.describe(),
               " needs [B, C, ...] with w of C elements, got w ", w.describe());
  Tensor x = x_in.contiguous();
  Tensor wc = w.contiguous();
  Tensor y = channel_scale_impl(x, wc);
  if (auto n = make_node<ChannelScaleBackward>({&x_in, &w})) {
    if (n->needs_grad(1)) n->x = x.detach();
    n->w = wc.detach();
    n->w_shape = w.shape();
    attach(y, n);
  }
  return y;
}

std::vector<double> drop_path_factors(int64_t B, double p, bool training, Generator& rng) {
  WAFFLE_CHECK(p >= 0.0 && p < 1.0, "drop_path: probability ", p, " must be in [0, 1)");
  std::vector<double> keep;
  if (!training || p == 0.0) return keep;
  keep.resize(size_t(B));
  for (double& k : keep) k = rng.uniform() >= p ? 1.0 / (1.0 - p) : 0.0;
  return keep;
}

Tensor drop_path(const Tensor& x, double p, bool training, Generator& rng) {
  check_float("drop_path", "x", x);
  const std::vector<double> keep = drop_path_factors(x.size(0), p, training, rng);
  if (keep.empty()) return x;
  Tensor s = sample_factors(keep, x);
  Tensor y = sample_scale(x, s);
  if (auto n = make_node<SampleScaleBackward>({&x})) {
    n->s = s;
    attach(y, n);
  }
  return y;
}

Tensor scaled_residual(const Tensor& x_in, const Tensor& h_in, const Tensor& w_in, const std::vector<double>& keep) {
  const char* op = "scaled_residual";
  check_float(op, "x", x_in);
  check_float(op, "h", h_in);
  check_float(op, "w", w_in);
  check_same(op, x_in, "x", h_in, "h");
  check_same(op, x_in, "x", w_in, "w");
  WAFFLE_CHECK(x_in.shape() == h_in.shape() && x_in.ndim() >= 2, op, ": x ", x_in.describe(), " and h ",
               h_in.describe(), " must be one shape [B, C, ...]");
  WAFFLE_CHECK(w_in.numel() == x_in.size(1), op, ": w ", w_in.describe(), " needs ", x_in.size(1),
               " elements, one a channel of x ", x_in.describe());
  check_sample_factors(op, keep, x_in.size(0));
  Tensor x = x_in.contiguous(), h = h_in.contiguous(), w = w_in.contiguous();
  Tensor k = sample_factors(keep, x);
  Tensor y = scaled_residual_impl(x, h, w, k);
  if (auto n = make_node<ScaledResidualBackward>({&x_in, &h_in, &w_in})) {
    if (n->needs_grad(2)) n->h = h.detach();
    n->w = w.detach();
    n->keep = k;
    n->w_shape = w_in.shape();
    attach(y, n);
  }
  return y;
}

}  // namespace waffle::ops
