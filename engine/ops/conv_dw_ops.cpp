// conv_dw3x3 over kernels/conv_dw: the spatial mix's depth-wise 3x3 grid filter
// (x [B, C, H, W], w [C, 1, 3, 3], bias [C]; stride 1, zero padding 1).
#include "engine/ops/op_util.h"
#include "kernels/conv_dw.h"

namespace waffle::ops {
namespace kc = kernels::cpu;
namespace kg = kernels::cuda;
using namespace waffle::detail;

namespace {

template <class T> const T* ptr(const Tensor& t) { return t.defined() ? t.data<T>() : nullptr; }

struct ConvDw3x3Backward : Node {
  Tensor x, w;
  kernels::ConvDwShape sh;
  ConvDw3x3Backward() : Node("conv_dw3x3") {}
  std::vector<Tensor> backward(const Tensor& g_in) override {
    Tensor dy = g_in.contiguous();
    Tensor dx, dw, db;
    if (needs_grad(0)) {
      dx = Tensor::empty(input_shapes[0], dy.dtype(), dy.device());
      WAFFLE_DISPATCH("conv_dw3x3", dy, T, kc::conv_dw3x3_bwd_input<T>(dy.data<T>(), w.data<T>(), dx.data<T>(), sh),
                      kg::conv_dw3x3_bwd_input(dy.data<float>(), w.data<float>(), dx.data<float>(), sh, stream));
    }
    if (needs_grad(1) || needs_grad(2)) {
      // The kernel produces both sums in one pass; drop the one nobody asked for.
      dw = Tensor::empty(input_shapes[1], dy.dtype(), dy.device());
      if (needs_grad(2)) db = Tensor::empty(input_shapes[2], dy.dtype(), dy.device());
      WAFFLE_DISPATCH("conv_dw3x3", dy, T,
                      kc::conv_dw3x3_bwd_weight<T>(x.data<T>(), dy.data<T>(), dw.data<T>(), mut_ptr<T>(db), sh),
                      [&] {
                        Tensor ws = Tensor::empty({kg::conv_dw3x3_workspace_doubles(sh)}, DType::F64, dy.device());
                        kg::conv_dw3x3_bwd_weight(x.data<float>(), dy.data<float>(), dw.data<float>(),
                                                  mut_ptr<float>(db), sh, ws.data<double>(), stream);
                      }());
      if (!needs_grad(1)) dw = Tensor();
    }
    return {dx, dw, db};
  }
  void release() override { x = w = Tensor(); }
};

}  // namespace

Tensor conv_dw3x3(const Tensor& x_in, const Tensor& w_in, const Tensor& bias_in) {
  const char* op = "conv_dw3x3";
  check_float(op, "x", x_in);
  check_float(op, "w", w_in);
  check_same(op, x_in, "x", w_in, "w");
  WAFFLE_CHECK(x_in.ndim() == 4, op, ": x ", x_in.describe(), " needs [B, C, H, W]");
  const int64_t C = x_in.size(1);
  const bool w_ok = (w_in.ndim() == 4 && w_in.size(0) == C && w_in.size(1) == 1 && w_in.size(2) == 3 &&
                     w_in.size(3) == 3) ||
                    (w_in.ndim() == 3 && w_in.size(0) == C && w_in.size(1) == 3 && w_in.size(2) == 3);
  WAFFLE_CHECK(w_ok, op, ": w ", w_in.describe(), " must be [", C, ", 1, 3, 3] (depth-wise, one 3x3 kernel per ",
               "channel of x ", shape_str(x_in.shape()), ")");
  if (bias_in.defined()) {
    check_float(op, "bias", bias_in);
    check_same(op, x_in, "x", bias_in, "bias");
    WAFFLE_CHECK(bias_in.numel() == C, op, ": bias ", bias_in.describe(), " needs ", C, " elements (one per channel)");
  }
  Tensor x = x_in.contiguous(), w = w_in.contiguous();
  Tensor bias = bias_in.defined() ? bias_in.contiguous() : Tensor();
  kernels::ConvDwShape sh{x.size(0), C, x.size(2), x.size(3)};
  Tensor y = empty_like(x);
  WAFFLE_DISPATCH(op, x, T, kc::conv_dw3x3_fwd<T>(x.data<T>(), w.data<T>(), ptr<T>(bias), y.data<T>(), sh),
                  kg::conv_dw3x3_fwd(x.data<float>(), w.data<float>(), ptr<float>(bias), y.data<float>(), sh, stream));
  if (auto n = make_node<ConvDw3x3Backward>({&x_in, &w_in, &bias_in})) {
    if (n->needs_grad(1) || n->needs_grad(2)) n->x = x.detach();
    if (n->needs_grad(0)) n->w = w.detach();
    n->sh = sh;
    attach(y, n);
  }
  return y;
}

}  // namespace waffle::ops
