// linear_sum against a float64 loop: the CPU form (composed of conv1x1, add and transposes) and
// the CUDA form without gradients (one cuBLAS product a term summed into y), f32 strict and
// TF32, an f16 channels-last term, every pair of layouts; its clear errors. (Its gradients and
// the CUDA-vs-CPU check of the composed form: the op registry, tests/cases/gemm_cases.cpp.)
#include <gtest/gtest.h>

#include <cmath>
#include <vector>

#include "engine/autograd.h"
#include "engine/ops.h"
#include "engine/precision.h"
#include "tests/op_registry.h"
#include "tests/test_util.h"

namespace waffle::test {
namespace {

using ops::LinearTerm;
using ops::TokenLayout;

bool last(TokenLayout l) { return l == TokenLayout::ChannelsLast; }

// x's element (b, c, n) in its layout, in double.
double at(const std::vector<double>& x, TokenLayout l, int64_t C, int64_t N, int64_t b, int64_t c, int64_t n) {
  return last(l) ? x[(b * N + n) * C + c] : x[(b * C + c) * N + n];
}

struct Reference {
  std::vector<double> y, mag;  // sum_i w_i x_i + bias and sum |w_i x_i| + |bias|, in out's layout
};

// In double from the terms' values as given (f16 ones as stored; wround: w as the product sees it).
Reference reference(const std::vector<LinearTerm>& terms, const Tensor& bias, TokenLayout out,
                    const std::vector<Tensor>& wround) {
  const Tensor& x0 = terms[0].x;
  const int64_t B = x0.size(0), N = x0.size(last(terms[0].layout) ? 1 : 2), F = terms[0].w.size(0);
  Reference r;
  r.y.assign(B * F * N, 0.0);
  r.mag.assign(B * F * N, 0.0);
  const std::vector<double> bv = bias.defined() ? bias.to(Device::CPU).to(DType::F64).to_vector<double>()
                                                : std::vector<double>(F, 0.0);
  auto pos = [&](int64_t b, int64_t f, int64_t n) { return last(out) ? (b * N + n) * F + f : (b * F + f) * N + n; };
  for (int64_t b = 0; b < B; ++b)
    for (int64_t f = 0; f < F; ++f)
      for (int64_t n = 0; n < N; ++n) r.y[pos(b, f, n)] = bv[f], r.mag[pos(b, f, n)] = std::fabs(bv[f]);
  for (size_t i = 0; i < terms.size(); ++i) {
    const LinearTerm& t = terms[i];
    const int64_t C = t.w.size(1);
    const auto x = t.x.to(Device::CPU).to(DType::F64).to_vector<double>();
    const auto w = wround[i].to(Device::CPU).to(DType::F64).to_vector<double>();
    for (int64_t b = 0; b < B; ++b)
      for (int64_t f = 0; f < F; ++f)
        for (int64_t n = 0; n < N; ++n)
          for (int64_t c = 0; c < C; ++c) {
            const double p = w[f * C + c] * at(x, t.layout, C, N, b, c, n);
            r.y[pos(b, f, n)] += p;
            r.mag[pos(b, f, n)] += std::fabs(p);
          }
  }
  return r;
}

// Every element within unit * mag (the products' roundings) of the reference.
void expect_within(const Tensor& got, const Reference& r, double unit, const char* what) {
  const auto y = got.to(Device::CPU).to(DType::F64).to_vector<double>();
  ASSERT_EQ(y.size(), r.y.size()) << what;
  int64_t bad = 0;
  double worst = 0;
  for (size_t i = 0; i < y.size(); ++i) {
    const double err = std::fabs(y[i] - r.y[i]), bound = unit * r.mag[i] + 1e-30;
    worst = std::max(worst, err / bound);
    if (!(err <= bound) && ++bad <= 3) ADD_FAILURE() << what << ": y[" << i << "] = " << y[i] << ", float64 " << r.y[i];
  }
  EXPECT_EQ(bad, 0) << what;
  std::printf("  linear_sum %s: worst error / bound %.3g\n", what, worst);
}

struct Case {
  std::vector<LinearTerm> terms;
  Tensor bias;
};

// A channels-first and a channels-last term, B = 2, K = 256 + 5 (the embedding's widths).
Case make_case(TokenLayout second, uint64_t seed) {
  const int64_t B = 2, N = 333, F = 40;
  Case c;
  c.terms.push_back({randn_cpu({B, 256, N}, seed), ops::scale(randn_cpu({F, 256}, seed + 1), 0.0625)});
  Tensor x2 = last(second) ? randn_cpu({B, N, 5}, seed + 2) : randn_cpu({B, 5, N}, seed + 2);
  c.terms.push_back({x2, randn_cpu({F, 5, 1}, seed + 3), second});
  c.bias = randn_cpu({F}, seed + 4);
  return c;
}

std::vector<Tensor> weights_of(const std::vector<LinearTerm>& terms) {
  std::vector<Tensor> w;
  for (const auto& t : terms) w.push_back(t.w.reshape({t.w.size(0), t.w.size(1)}));
  return w;
}

TEST(LinearSum, CpuIsTheSumOfTheProducts) {
  NoGradGuard ng;
  for (TokenLayout in : {TokenLayout::ChannelsFirst, TokenLayout::ChannelsLast})
    for (TokenLayout out : {TokenLayout::ChannelsFirst, TokenLayout::ChannelsLast}) {
      Case c = make_case(in, 3);
      for (auto& t : c.terms) t.x = t.x.to(DType::F64), t.w = t.w.to(DType::F64);
      c.bias = c.bias.to(DType::F64);
      const Tensor y = ops::linear_sum(c.terms, c.bias, out);
      EXPECT_EQ(y.shape(), last(out) ? Shape({2, 333, 40}) : Shape({2, 40, 333}));
      expect_within(y, reference(c.terms, c.bias, out, weights_of(c.terms)), 1e-14, "cpu f64");
    }
}

TEST(LinearSum, CudaProductsWithinTheirRounding) {
  if (!have_cuda()) GTEST_SKIP() << "no CUDA device";
  NoGradGuard ng;
  const double u = std::ldexp(1.0, -24), K = 261;
  for (TokenLayout in : {TokenLayout::ChannelsFirst, TokenLayout::ChannelsLast})
    for (TokenLayout out : {TokenLayout::ChannelsFirst, TokenLayout::ChannelsLast}) {
      SCOPED_TRACE(std::string(last(in) ? "channels-last" : "channels-first") + " term into " +
                   (last(out) ? "channels-last" : "channels-first"));
      const Case c = make_case(in, 7);
      std::vector<LinearTerm> cu;
      for (const auto& t : c.terms) cu.push_back({t.x.to(Device::CUDA), t.w.to(Device::CUDA), t.layout});
      const Reference ref = reference(c.terms, c.bias, out, weights_of(c.terms));
      {
        MatmulPrecisionGuard strict(MatmulPrecision::Strict);
        expect_within(ops::linear_sum(cu, c.bias.to(Device::CUDA), out), ref, (K + 2) * u, "cuda strict f32");
      }
      MatmulPrecisionGuard tf32(MatmulPrecision::TF32);  // both operands rounded to 10-bit mantissas
      expect_within(ops::linear_sum(cu, c.bias.to(Device::CUDA), out), ref, 2 * std::ldexp(1.0, -11) + (K + 2) * u,
                    "cuda tf32");
    }
}

// The classifier's form: channels-last f16 tokens (w rounded to fp16 for their product) and
// channels-first f32 local features, no bias.
TEST(LinearSum, CudaF16TokensTerm) {
  if (!have_cuda()) GTEST_SKIP() << "no CUDA device";
  NoGradGuard ng;
  MatmulPrecisionGuard strict(MatmulPrecision::Strict);
  const int64_t N = 1000, F = 256, classes = 19;
  const Tensor tokens = randn_cpu({1, N, F}, 21).to(DType::F16), local = randn_cpu({1, F, N}, 22);
  const Tensor w = ops::scale(randn_cpu({classes, F, 1}, 23), 0.0625);
  const std::vector<LinearTerm> terms = {{tokens, w, TokenLayout::ChannelsLast}, {local, w}};
  const Tensor wf = w.reshape({classes, F});
  const Reference ref = reference(terms, Tensor(), TokenLayout::ChannelsFirst, {wf.to(DType::F16).to(DType::F32), wf});
  const Tensor got = ops::linear_sum({{tokens.to(Device::CUDA), w.to(Device::CUDA), TokenLayout::ChannelsLast},
                                      {local.to(Device::CUDA), w.to(Device::CUDA)}},
                                     Tensor(), TokenLayout::ChannelsFirst);
  EXPECT_EQ(got.shape(), Shape({1, classes, N}));
  expect_within(got, ref, (2 * F + 2) * std::ldexp(1.0, -24), "cuda f16 tokens");
}

TEST(LinearSum, ClearErrors) {
  NoGradGuard ng;
  const Tensor x = randn_cpu({1, 4, 10}, 1), w = randn_cpu({3, 4}, 2);
  EXPECT_NE(error_of([&] { ops::linear_sum({}, Tensor(), TokenLayout::ChannelsFirst); }).find("no terms"),
            std::string::npos);
  EXPECT_NE(error_of([&] {
              ops::linear_sum({{x, w}, {randn_cpu({1, 4, 11}, 3), w}}, Tensor(), TokenLayout::ChannelsFirst);
            }).find("does not match term 0"),
            std::string::npos);
  EXPECT_NE(error_of([&] { ops::linear_sum({{x, randn_cpu({3, 5}, 4)}}, Tensor(), TokenLayout::ChannelsFirst); })
                .find("expected [F, 4]"),
            std::string::npos);
  EXPECT_NE(error_of([&] { ops::linear_sum({{x, w}}, randn_cpu({4}, 5), TokenLayout::ChannelsFirst); })
                .find("needs 3 elements"),
            std::string::npos);
}

}  // namespace
}  // namespace waffle::test
