// Float64 central differences against backward, for every case of the op registry (CPU).
// Upstream gradients are random (all-ones would hide transposed indices).
#include <gtest/gtest.h>

#include <cmath>

#include "tests/op_check_util.h"

namespace waffle::test {
namespace {

class GradCheck : public ::testing::TestWithParam<std::string> {};

// sum_i <out_i(plus) - out_i(minus), u_i>: differencing the outputs before the dot product
// keeps the rounding of the large unaffected part out of the finite difference.
double objective_delta(const OpCase& c, std::vector<Tensor> plus, std::vector<Tensor> minus,
                       const std::vector<Tensor>& upstream) {
  NoGradGuard ng;
  auto a = c.fn(plus), b = c.fn(minus);
  double f = 0;
  for (size_t i = 0; i < a.size(); ++i) {
    if (!is_floating(a[i].dtype())) continue;
    Tensor d = ops::sub(a[i].to(DType::F64), b[i].to(DType::F64));
    f += ops::sum(ops::mul(d, upstream[i].to(DType::F64))).item();
  }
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
    auto analytic = run.grads[i].to_vector<double>();
    const int64_t n = base[i].numel();
    const int64_t samples = std::min<int64_t>(n, c.fd_samples);
    double worst = 0;
    for (int64_t s = 0; s < samples; ++s) {
      const int64_t k = samples == n ? s : static_cast<int64_t>(pick.next_u64() % n);
      auto perturbed = [&](double delta) {
        std::vector<Tensor> in = base;  // only the perturbed input is copied
        in[i] = base[i].clone();
        in[i].data<double>()[k] += delta;
        return in;
      };
      const double numeric = objective_delta(c, perturbed(eps), perturbed(-eps), run.upstream) / (2 * eps);
      const double err = std::abs(numeric - analytic[k]) / std::max(1.0, std::abs(numeric));
      worst = std::max(worst, err);
      EXPECT_LE(err, c.fd_tol) << c.name << " input " << i << " element " << k << ": numeric "
                               << numeric << " vs backward " << analytic[k];
    }
    RecordProperty("worst_rel_err_input" + std::to_string(i), std::to_string(worst));
  }
}

INSTANTIATE_TEST_SUITE_P(Ops, GradCheck, ::testing::ValuesIn(case_names()),
                         [](const auto& info) { return info.param; });

}  // namespace
}  // namespace waffle::test
