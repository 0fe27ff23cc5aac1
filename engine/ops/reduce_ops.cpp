// Engine ops over kernels/reduce: sum and mean of all elements.
#include "engine/ops/op_util.h"
#include "kernels/reduce.h"

namespace waffle::ops {
using namespace waffle::detail;

namespace {
struct SumBackward : Node {
  Shape in;
  double factor;
  SumBackward(const char* op, Shape s, double f) : Node(op), in(std::move(s)), factor(f) {}
  std::vector<Tensor> backward(const Tensor& g) override {
    // d sum / dx = g everywhere (times 1/n for the mean): one fill with the scalar.
    return {Tensor::full(in, g.item() * factor, g.dtype(), g.device())};
  }
};

Tensor sum_impl(const Tensor& x_in) {
  Tensor x = x_in.contiguous();
  Tensor y = Tensor::empty({}, x.dtype(), x.device());
  const int64_t n = x.numel();
  WAFFLE_DISPATCH("sum", x, T, kernels::cpu::sum_fwd<T>(x.data<T>(), n, y.data<T>()), [&] {
    Tensor ws = Tensor::empty({kernels::cuda::sum_workspace_floats(n)}, DType::F32, x.device());
    kernels::cuda::sum_fwd(x.data<float>(), n, y.data<float>(), ws.data<float>(), stream);
  }());
  return y;
}
}  // namespace

Tensor sum(const Tensor& x) {
  check_float("sum", "x", x);
  Tensor y = sum_impl(x);
  if (auto n = make_node<SumBackward>({&x}, "sum", x.shape(), 1.0)) attach(y, n);
  return y;
}

Tensor mean(const Tensor& x) {
  check_float("mean", "x", x);
  WAFFLE_CHECK(x.numel() > 0, "mean: empty tensor ", x.describe());
  const double f = 1.0 / static_cast<double>(x.numel());
  Tensor y = scale(sum_impl(x), f);
  y = y.detach();
  if (auto n = make_node<SumBackward>({&x}, "mean", x.shape(), f)) attach(y, n);
  return y;
}

}  // namespace waffle::ops
