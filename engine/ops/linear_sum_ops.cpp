// linear_sum (see engine/ops.h): the CUDA form sums one cuBLAS product a term into y
// (kernels/gemm.h, linear_term_fwd); the CPU form, and any form that needs gradients, composes
// conv1x1, add and transposes.
#include "engine/ops/op_util.h"
#include "kernels/gemm.h"

namespace waffle::ops {
using namespace waffle::detail;

namespace {

constexpr const char* kOp = "linear_sum";

struct Checked {
  int64_t B = 0, N = 0, F = 0;
};

Checked check_terms(const std::vector<LinearTerm>& terms, const Tensor& bias) {
  WAFFLE_CHECK(!terms.empty(), kOp, ": no terms");
  Checked c;
  for (size_t i = 0; i < terms.size(); ++i) {
    const LinearTerm& t = terms[i];
    WAFFLE_CHECK(t.x.defined() && t.w.defined(), kOp, ": term ", i, " has an undefined x or w");
    WAFFLE_CHECK(t.x.ndim() == 3, kOp, ": x", i, " is ", t.x.describe(), "; expected [B, C, N] or [B, N, C]");
    if (t.x.dtype() == DType::F16)
      WAFFLE_CHECK(t.x.is_cuda() && is_last(t.layout), kOp, ": x", i, " is ", t.x.describe(),
                   "; f16 tokens are for the CUDA channels-last trunk");
    else
      check_float(kOp, "x", t.x);
    const Tensor& ref = terms[0].x;
    WAFFLE_CHECK(t.x.device() == ref.device(), kOp, ": x", i, " is on ", device_name(t.x.device()), ", x0 on ",
                 device_name(ref.device()));
    const int64_t B = t.x.size(0), N = t.x.size(is_last(t.layout) ? 1 : 2), C = t.x.size(is_last(t.layout) ? 2 : 1);
    WAFFLE_CHECK(t.w.dtype() == (t.x.dtype() == DType::F16 ? DType::F32 : t.x.dtype()) && t.w.device() == t.x.device(),
                 kOp, ": w", i, " is ", t.w.describe(), "; expected f32 (the tokens' float type) on ",
                 device_name(t.x.device()));
    WAFFLE_CHECK(t.w.ndim() >= 2 && t.w.size(1) == C && t.w.numel() == t.w.size(0) * C, kOp, ": w", i, " is ",
                 t.w.describe(), "; expected [F, ", C, "] for x", i, " ", t.x.describe());
    if (i == 0) c = {B, N, t.w.size(0)};
    WAFFLE_CHECK(B == c.B && N == c.N && t.w.size(0) == c.F, kOp, ": term ", i, " (x ", t.x.describe(),
                 ", w ", t.w.describe(), ") does not match term 0's B = ", c.B, ", N = ", c.N, ", F = ", c.F);
  }
  if (bias.defined()) {
    WAFFLE_CHECK(bias.numel() == c.F && bias.device() == terms[0].x.device() && bias.dtype() == terms[0].w.dtype(),
                 kOp, ": bias ", bias.describe(), " needs ", c.F, " elements of w0's dtype on its device");
  }
  return c;
}

Tensor composed(const std::vector<LinearTerm>& terms, const Tensor& bias, TokenLayout out_layout) {
  Tensor y;
  for (size_t i = 0; i < terms.size(); ++i) {
    Tensor x = swap_layout(terms[i].x, terms[i].layout);  // [B, C, N]
    if (x.dtype() == DType::F16) x = x.to(DType::F32);
    const Tensor w = terms[i].w.reshape({terms[i].w.size(0), terms[i].w.size(1)});
    const Tensor p = conv1x1(x.contiguous(), w, i == 0 ? bias : Tensor());
    y = i == 0 ? p : add(y, p);
  }
  return is_last(out_layout) ? y.transpose(1, 2).contiguous() : y;
}

bool small_term(int64_t C) {
#ifdef WAFFLE_WITH_CUDA
  return kernels::cuda::bias_small_product_fits(C);
#else
  (void)C;
  return false;
#endif
}

}  // namespace

Tensor linear_sum(const std::vector<LinearTerm>& terms, const Tensor& bias, TokenLayout out_layout) {
  const Checked c = check_terms(terms, bias);
  bool grad = bias.defined() && any_requires_grad({&bias});
  for (const LinearTerm& t : terms) grad = grad || any_requires_grad({&t.x, &t.w});
  if (!terms[0].x.is_cuda() || grad) return composed(terms, bias, out_layout);
  const bool last = is_last(out_layout);
  Tensor y = Tensor::empty(last ? Shape{c.B, c.N, c.F} : Shape{c.B, c.F, c.N}, DType::F32, Device::CUDA);
  op_profile::Scope scope("", kOp, Device::CUDA);
  [[maybe_unused]] auto stream = detail::stream();
  // A channels-first f32 term of few channels goes with the bias in one pass (the embedding's
  // raw features); the others sum onto it through cuBLAS.
  size_t with_bias = terms.size();
  if (bias.defined()) {
    const Tensor b = bias.contiguous();
    for (size_t i = 0; i < terms.size() && with_bias == terms.size(); ++i)
      if (terms[i].x.dtype() == DType::F32 && !is_last(terms[i].layout) && small_term(terms[i].w.size(1))) with_bias = i;
    if (with_bias < terms.size()) {
      const Tensor x = terms[with_bias].x.contiguous(), w = terms[with_bias].w.contiguous();
      WAFFLE_CUDA_ONLY(kernels::cuda::bias_small_product(b.data<float>(), x.data<float>(), w.data<float>(),
                                                         y.data<float>(), c.B, c.N, w.size(1), c.F, last, stream));
    } else {
      WAFFLE_CUDA_ONLY(kernels::cuda::bias_fill(b.data<float>(), y.data<float>(), c.B, c.N, c.F, last, stream));
    }
  }
  for (size_t i = 0; i < terms.size(); ++i) {
    if (i == with_bias) continue;
    const LinearTerm& t = terms[i];
    const bool f16 = t.x.dtype() == DType::F16;
    const Tensor x = t.x.contiguous();
    const Tensor w = f16 ? t.w.contiguous().to(DType::F16) : t.w.contiguous();
    kernels::LinearTermShape s;
    s.B = c.B, s.N = c.N, s.F = c.F, s.C = t.w.size(1);
    s.x_last = is_last(t.layout), s.x_f16 = f16, s.y_last = last;
    s.accumulate = bias.defined() || i > 0;  // onto the bias (and its term) or an earlier term
    s.tf32 = use_tf32();
    WAFFLE_CUDA_ONLY(kernels::cuda::linear_term_fwd(x.data_ptr(), w.data_ptr(), y.data<float>(), s, stream));
  }
  return y;
}

}  // namespace waffle::ops
