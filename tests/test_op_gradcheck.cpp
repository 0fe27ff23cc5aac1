// Float64 central differences against backward, for every case of the op registry (CPU).
// Upstream gradients are random (all-ones would hide transposed indices).
#include <gtest/gtest.h>

#include <cmath>

#include "tests/op_check_util.h"

namespace waffle::test {
namespace {

class GradCheck : public ::testing::TestWithParam<std::string> {};

// Outputs of the case in float64, with element k of input i shifted by delta (in place, then
// restored: no copy of a large input is made).
std::vector<Tensor> shifted_outputs(const OpCase& c, std::vector<Tensor>& in, size_t i, int64_t k, double delta) {
  NoGradGuard ng;
  double* p = in[i].data<double>() + k;
  const double saved = *p;
  *p = saved + delta;
  std::vector<Tensor> out = c.fn(in);
  // clone before restoring: an output may be a view of the input (reshape, narrow)
  for (auto& o : out) o = is_floating(o.dtype()) ? o.to(DType::F64).clone() : Tensor();
  *p = saved;
  return out;
}

// sum_i <out_i(+eps) - out_i(-eps), u_i>: differencing the outputs before the dot product
// keeps the rounding of the large unaffected part out of the finite difference.
double objective_delta(const std::vector<Tensor>& a, const std::vector<Tensor>& b,
                       const std::vector<Tensor>& upstream) {
  NoGradGuard ng;
  double f = 0;
  for (size_t i = 0; i < a.size(); ++i)
    if (a[i].defined()) f += ops::sum(ops::mul(ops::sub(a[i], b[i]), upstream[i].to(DType::F64))).item();
  return f;
}

TEST_P(GradCheck, FiniteDifferencesMatchBackward) {
  const OpCase& c = find_case(GetParam());
  bool any_grad = false;
  for (auto& s : c.inputs) any_grad = any_grad || s.grad;
  if (!any_grad) GTEST_SKIP() << c.op << " has no differentiable input (checked against its reference elsewhere)";
  auto base = make_inputs(c, DType::F64, 1234);
  CaseRun run = run_case(c, base, Device::CPU, 99);
  const double eps = c.fd_eps;
  Generator pick(7);
  for (size_t i = 0; i < base.size(); ++i) {
    if (!c.inputs[i].grad) continue;
    ASSERT_TRUE(run.grads[i].defined()) << c.name << ": no gradient reached input " << i;
    const Tensor analytic = run.grads[i].contiguous();
    const int64_t n = base[i].numel();
    const int64_t samples = std::min<int64_t>(n, c.fd_samples);
    double worst = 0;
    for (int64_t s = 0; s < samples; ++s) {
      const int64_t k = samples == n ? s : static_cast<int64_t>(pick.next_u64() % n);
      const double numeric = objective_delta(shifted_outputs(c, base, i, k, eps), shifted_outputs(c, base, i, k, -eps),
                                             run.upstream) / (2 * eps);
      const double backward = analytic.data<double>()[k];
      const double err = std::abs(numeric - backward) / std::max(1.0, std::abs(numeric));
      worst = std::max(worst, err);
      EXPECT_LE(err, c.fd_tol) << c.name << " input " << i << " element " << k << ": numeric "
                               << numeric << " vs backward " << backward;
    }
    RecordProperty("worst_rel_err_input" + std::to_string(i), std::to_string(worst));
  }
}

INSTANTIATE_TEST_SUITE_P(Ops, GradCheck, ::testing::ValuesIn(case_names()),
                         [](const auto& info) { return info.param; });

}  // namespace
}  // namespace waffle::test
