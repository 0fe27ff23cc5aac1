// adamw_update over kernels/adamw: one AdamW step on one parameter tensor, in place on param,
// m and v (torch.optim.AdamW, amsgrad=False). Not differentiable and records nothing.
// A trainer that keeps all parameters in one flat buffer calls it once per step on that buffer.
#include "engine/ops/op_util.h"
#include "kernels/adamw.h"

namespace waffle::ops {
using namespace waffle::detail;

void adamw_update(Tensor& param, const Tensor& grad_in, Tensor& m, Tensor& v, const AdamWParams& hp) {
  const char* op = "adamw";
  check_float(op, "param", param);
  check_float(op, "grad", grad_in);
  check_float(op, "m", m);
  check_float(op, "v", v);
  check_same(op, param, "param", grad_in, "grad");
  check_same(op, param, "param", m, "m");
  check_same(op, param, "param", v, "v");
  check_shape(op, "grad", grad_in, param.shape());
  check_shape(op, "m", m, param.shape());
  check_shape(op, "v", v, param.shape());
  WAFFLE_CHECK(param.is_contiguous() && m.is_contiguous() && v.is_contiguous(), op,
               ": param, m and v are updated in place and must be contiguous (got ", param.describe(), ", ",
               m.describe(), ", ", v.describe(), ")");
  WAFFLE_CHECK(hp.step >= 1, op, ": step is ", hp.step, "; it counts from 1 (the first update is step 1)");
  WAFFLE_CHECK(hp.lr >= 0 && hp.eps > 0 && hp.weight_decay >= 0, op, ": lr ", hp.lr, ", eps ", hp.eps,
               ", weight_decay ", hp.weight_decay, "; expected lr >= 0, eps > 0, weight_decay >= 0");
  WAFFLE_CHECK(hp.beta1 >= 0 && hp.beta1 < 1 && hp.beta2 >= 0 && hp.beta2 < 1, op, ": betas (", hp.beta1, ", ",
               hp.beta2, ") must lie in [0, 1)");
  const auto s = kernels::adamw_scalars(hp.lr, hp.beta1, hp.beta2, hp.eps, hp.weight_decay, hp.step);
  Tensor g = grad_in.detach().contiguous();
  const int64_t n = param.numel();
  WAFFLE_DISPATCH(op, param, T,
                  kernels::cpu::adamw_update<T>(param.data<T>(), g.data<T>(), m.data<T>(), v.data<T>(), n, s),
                  kernels::cuda::adamw_update(param.data<float>(), g.data<float>(), m.data<float>(),
                                              v.data<float>(), n, s, stream));
}

}  // namespace waffle::ops
