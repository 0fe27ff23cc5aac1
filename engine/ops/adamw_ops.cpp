// adamw_update over kernels/adamw: one AdamW step on one parameter tensor, or on a model's every
// slot through a table of spans in one launch, in place on param, m and v (torch.optim.AdamW,
// amsgrad=False). Not differentiable and records nothing.
#include "engine/ops/op_util.h"
#include "kernels/adamw.h"

namespace waffle::ops {
using namespace waffle::detail;

namespace {

void check_slot(const char* op, const Tensor& param, const Tensor& grad, const Tensor& m, const Tensor& v) {
  check_float(op, "param", param);
  check_float(op, "grad", grad);
  check_float(op, "m", m);
  check_float(op, "v", v);
  check_same(op, param, "param", grad, "grad");
  check_same(op, param, "param", m, "m");
  check_same(op, param, "param", v, "v");
  check_shape(op, "grad", grad, param.shape());
  check_shape(op, "m", m, param.shape());
  check_shape(op, "v", v, param.shape());
  WAFFLE_CHECK(param.is_contiguous() && m.is_contiguous() && v.is_contiguous(), op,
               ": param, m and v are updated in place and must be contiguous (got ", param.describe(), ", ",
               m.describe(), ", ", v.describe(), ")");
}

kernels::AdamWScalars checked_scalars(const char* op, const AdamWParams& hp) {
  WAFFLE_CHECK(hp.step >= 1, op, ": step is ", hp.step, "; it counts from 1 (the first update is step 1)");
  WAFFLE_CHECK(hp.lr >= 0 && hp.eps > 0 && hp.weight_decay >= 0, op, ": lr ", hp.lr, ", eps ", hp.eps,
               ", weight_decay ", hp.weight_decay, "; expected lr >= 0, eps > 0, weight_decay >= 0");
  WAFFLE_CHECK(hp.beta1 >= 0 && hp.beta1 < 1 && hp.beta2 >= 0 && hp.beta2 < 1, op, ": betas (", hp.beta1, ", ",
               hp.beta2, ") must lie in [0, 1)");
  return kernels::adamw_scalars(hp.lr, hp.beta1, hp.beta2, hp.eps, hp.weight_decay, hp.step);
}

template <class T>
std::vector<kernels::AdamWSpan<T>> span_table(const std::vector<AdamWSlot>& slots, std::vector<Tensor>& grads) {
  std::vector<kernels::AdamWSpan<T>> t;
  for (size_t i = 0; i < slots.size(); ++i)
    t.push_back({slots[i].param->data<T>(), grads[i].data<T>(), slots[i].m->data<T>(), slots[i].v->data<T>(),
                 slots[i].param->numel()});
  return kernels::adamw_split_spans(t);
}

}  // namespace

void adamw_update(Tensor& param, const Tensor& grad_in, Tensor& m, Tensor& v, const AdamWParams& hp) {
  const char* op = "adamw";
  check_slot(op, param, grad_in, m, v);
  const auto s = checked_scalars(op, hp);
  Tensor g = grad_in.detach().contiguous();
  const int64_t n = param.numel();
  WAFFLE_DISPATCH(op, param, T,
                  kernels::cpu::adamw_update<T>(param.data<T>(), g.data<T>(), m.data<T>(), v.data<T>(), n, s),
                  kernels::cuda::adamw_update(param.data<float>(), g.data<float>(), m.data<float>(),
                                              v.data<float>(), n, s, stream));
}

void adamw_update(const std::vector<AdamWSlot>& slots, const AdamWParams& hp) {
  const char* op = "adamw";
  if (slots.empty()) return;
  const auto s = checked_scalars(op, hp);
  const Tensor& first = *slots[0].param;
  std::vector<Tensor> grads;  // contiguous, kept until the launch has read them
  for (const AdamWSlot& sl : slots) {
    check_slot(op, *sl.param, sl.grad, *sl.m, *sl.v);
    check_same(op, first, "the first param", *sl.param, "param");
    grads.push_back(sl.grad.detach().contiguous());
  }
  WAFFLE_DISPATCH(op, first, T,
                  [&] {
                    const auto spans = span_table<T>(slots, grads);
                    kernels::cpu::adamw_update_spans<T>(spans.data(), int64_t(spans.size()), s);
                  }(),
                  [&] {
                    const auto spans = span_table<float>(slots, grads);
                    const size_t bytes = sizeof(spans[0]) * spans.size();
                    Tensor table = Tensor::empty({int64_t(bytes)}, DType::U8, first.device());
                    kernels::cuda::memcpy_h2d(table.data_ptr(), spans.data(), bytes, stream);
                    kernels::cuda::adamw_update_spans(static_cast<const kernels::AdamWSpan<float>*>(table.data_ptr()),
                                                      int64_t(spans.size()), s, stream);
                  }());
}

}  // namespace waffle::ops
