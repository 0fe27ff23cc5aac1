// Independent checks of the indexing ops (kernels/index): forward against naive loops written
// here, the scatter plan's layout, first-argmax ties of max_k on both devices, plan reuse, and
// the errors for out-of-range indices and wrong shapes. (Gradients and CUDA-vs-CPU at every
// shape are covered by the op registry: tests/cases/index_cases.cpp.)
#include <gtest/gtest.h>

#include <cmath>
#include <limits>

#include "engine/autograd.h"
#include "engine/deferred_checks.h"
#include "engine/ops.h"
#include "engine/random.h"
#include "tests/op_registry.h"

namespace waffle::test {
namespace {

Tensor random_index(const Shape& s, int64_t range, uint64_t seed) {
  Generator g(seed);
  std::vector<int32_t> v(shape_numel(s));
  for (auto& x : v) x = static_cast<int32_t>(g.next_u64() % range);
  return Tensor::from_vector(v, s);
}

template <class T>
void expect_near_all(const std::vector<T>& got, const std::vector<double>& want, double tol) {
  ASSERT_EQ(got.size(), want.size());
  for (size_t i = 0; i < got.size(); ++i)
    ASSERT_NEAR(double(got[i]), want[i], tol * std::max(1.0, std::abs(want[i]))) << "element " << i;
}

TEST(Index, GatherMatchesNaiveLoop) {
  Generator g(1);
  const int64_t B = 2, C = 3, M = 9, N = 5, K = 4;
  Tensor x = randn({B, C, M}, g, DType::F64);
  Tensor idx = random_index({B, N, K}, M, 2);
  Tensor y = ops::gather(x, idx);
  ASSERT_EQ(y.shape(), (Shape{B, C, N, K}));
  auto xv = x.to_vector<double>();
  auto iv = idx.to_vector<int32_t>();
  std::vector<double> want(B * C * N * K);
  for (int64_t b = 0; b < B; ++b)
    for (int64_t c = 0; c < C; ++c)
      for (int64_t p = 0; p < N * K; ++p) want[(b * C + c) * N * K + p] = xv[(b * C + c) * M + iv[b * N * K + p]];
  expect_near_all(y.to_vector<double>(), want, 0.0);
  // f32 too, and the plan overload on [B, P] indices.
  Tensor idx2 = idx.reshape({B, N * K});
  Tensor y32 = ops::gather(x.to(DType::F32), idx2);
  std::vector<double> want32(want.size());
  for (size_t i = 0; i < want.size(); ++i) want32[i] = float(want[i]);
  expect_near_all(y32.to_vector<float>(), want32, 0.0);
  expect_near_all(ops::gather(x, ops::scatter_plan(idx2, M)).reshape({B, C, N, K}).to_vector<double>(), want, 0.0);
}

TEST(Index, ScatterAddMatchesNaiveLoop) {
  Generator g(3);
  const int64_t B = 2, C = 4, N = 37, cells = 50;  // 37 points in [0, 20): repeats; 20..49 empty
  Tensor x = randn({B, C, N}, g, DType::F64);
  Tensor w = rand_uniform({B, N}, 0.1, 2.0, g, DType::F64);
  Tensor idx = random_index({B, N}, 20, 4);
  auto xv = x.to_vector<double>(), wv = w.to_vector<double>();
  auto iv = idx.to_vector<int32_t>();
  for (bool weighted : {true, false}) {
    std::vector<double> want(B * C * cells, 0.0);
    for (int64_t b = 0; b < B; ++b)
      for (int64_t c = 0; c < C; ++c)
        for (int64_t n = 0; n < N; ++n)
          want[(b * C + c) * cells + iv[b * N + n]] += (weighted ? wv[b * N + n] : 1.0) * xv[(b * C + c) * N + n];
    Tensor y = ops::scatter_add(x, idx, weighted ? w : Tensor(), cells);
    ASSERT_EQ(y.shape(), (Shape{B, C, cells}));
    expect_near_all(y.to_vector<double>(), want, 1e-12);
    expect_near_all(ops::scatter_add(x.to(DType::F32), idx, weighted ? w.to(DType::F32) : Tensor(), cells)
                        .to_vector<float>(),
                    want, 1e-5);
    expect_near_all(ops::scatter_add(x, ops::scatter_plan(idx, cells), weighted ? w : Tensor()).to_vector<double>(),
                    want, 1e-12);
  }
}

TEST(Index, ScatterPlanIsAStableCsrByCell) {
  const int64_t B = 2, N = 6, cells = 4;
  Tensor idx = Tensor::from_vector(std::vector<int32_t>{2, 0, 2, 3, 0, 2, /**/ 1, 1, 1, 0, 3, 3}, {B, N});
  ops::ScatterPlan plan = ops::scatter_plan(idx, cells);
  auto order = plan.order.to_vector<int32_t>(), offsets = plan.offsets.to_vector<int32_t>();
  auto iv = idx.to_vector<int32_t>();
  ASSERT_EQ(order.size(), size_t(B * N));
  ASSERT_EQ(offsets.size(), size_t(B * cells + 1));
  // Build the expected CSR by brute force: for each (b, cell), the ascending n that map to it.
  std::vector<int32_t> want_order, want_offsets;
  for (int64_t b = 0; b < B; ++b)
    for (int64_t c = 0; c < cells; ++c) {
      want_offsets.push_back(static_cast<int32_t>(want_order.size()));
      for (int64_t n = 0; n < N; ++n)
        if (iv[b * N + n] == c) want_order.push_back(static_cast<int32_t>(n));
    }
  want_offsets.push_back(static_cast<int32_t>(want_order.size()));
  EXPECT_EQ(order, want_order);
  EXPECT_EQ(offsets, want_offsets);
  if (have_cuda()) {
    ops::ScatterPlan gp = ops::scatter_plan(idx.to(Device::CUDA), cells);
    EXPECT_EQ(gp.order.to(Device::CPU).to_vector<int32_t>(), want_order);
    EXPECT_EQ(gp.offsets.to(Device::CPU).to_vector<int32_t>(), want_offsets);
  }
}

// Ties (and NaNs) with a known first argmax, checked on each device against the rule itself.
// K = 5 takes the CUDA scalar path, K = 8 the float4 path (ties across the 4-element boundary).
void check_max_k_ties(Device d, int64_t K, const std::vector<float>& xv, const std::vector<int>& want_arg) {
  const int64_t rows = static_cast<int64_t>(want_arg.size());
  Tensor x = Tensor::from_vector(xv, {1, rows, 1, K}).to(d).set_requires_grad();
  Tensor y = ops::max_k(x);
  std::vector<float> g(rows);
  for (int64_t r = 0; r < rows; ++r) g[r] = 0.5f + float(r);
  y.backward(Tensor::from_vector(g, {1, rows, 1}).to(d));
  auto yv = y.to(Device::CPU).to_vector<float>();
  auto dx = x.grad().to(Device::CPU).to_vector<float>();
  for (int64_t r = 0; r < rows; ++r) {
    const float want = xv[r * K + want_arg[r]];
    if (std::isnan(want)) EXPECT_TRUE(std::isnan(yv[r])) << "row " << r;
    else EXPECT_EQ(yv[r], want) << "row " << r;
    for (int64_t k = 0; k < K; ++k)
      EXPECT_EQ(dx[r * K + k], k == want_arg[r] ? g[r] : 0.f) << device_name(d) << " K " << K << " row " << r << " k " << k;
  }
}
void check_max_k_ties(Device d) {
  const float nan = std::numeric_limits<float>::quiet_NaN();
  check_max_k_ties(d, 5,
                   {1, 3, 3, 2, 3,  -1, -1, -1, -1, -1,  0, 2, nan, 2, nan,
                    7, 1, 7, 0, 0,  -4, -2, -3, -2, -9,  5, 5, 5, 5, 6},
                   {1, 0, 2, 0, 1, 4});
  check_max_k_ties(d, 8,
                   {0, 1, 2, 9, 9, 1, 2, 3,  4, 4, 4, 4, 4, 4, 4, 4,  1, 2, 3, 4, 5, 6, 7, 7,
                    1, 2, 3, 4, nan, 6, nan, 0,  -1, -2, -3, -4, -1, -0.5f, -0.5f, -7},
                   {3, 0, 6, 4, 5});
}
TEST(Index, MaxKGradientGoesToFirstArgmaxCpu) { check_max_k_ties(Device::CPU); }
TEST(Index, MaxKGradientGoesToFirstArgmaxCuda) {
  if (!have_cuda()) GTEST_SKIP() << "no CUDA device";
  check_max_k_ties(Device::CUDA);
}

// Labels from logits [B=2, C=4, N=3], written per point (the values are chosen so that
// ties and a NaN decide): the first largest channel, a NaN winning.
void check_argmax_channels(Device d) {
  const float nan = std::numeric_limits<float>::quiet_NaN();
  // point:                          0     1    2
  const std::vector<float> x = {/* b0 c0 */ 1, -1, 0,  /* c1 */ 3, -1, 2,  /* c2 */ 3, -1, nan, /* c3 */ 2, -1, 9,
                                /* b1 c0 */ -5, 7, 0, /* c1 */ -6, 1, 0,  /* c2 */ -4, 7, 0,  /* c3 */ -4, 8, 0};
  const std::vector<int32_t> want = {1, 0, 2, 2, 3, 0};
  Tensor y = ops::argmax_channels(Tensor::from_vector(x, {2, 4, 3}).to(d));
  EXPECT_EQ(y.shape(), (Shape{2, 3}));
  EXPECT_EQ(y.to(Device::CPU).to_vector<int32_t>(), want) << device_name(d);
}
TEST(Index, ArgmaxChannelsTakesTheFirstLargestCpu) { check_argmax_channels(Device::CPU); }
TEST(Index, ArgmaxChannelsTakesTheFirstLargestCuda) {
  if (!have_cuda()) GTEST_SKIP() << "no CUDA device";
  check_argmax_channels(Device::CUDA);
}

TEST(Index, MaxKMatchesNaiveLoop) {
  Generator g(5);
  const int64_t rows = 2 * 3 * 7;
  for (int64_t K : {1, 3, 16}) {
    Tensor x = randn({2, 3, 7, K}, g, DType::F64);
    auto xv = x.to_vector<double>();
    std::vector<double> want(rows);
    for (int64_t r = 0; r < rows; ++r) {
      want[r] = xv[r * K];
      for (int64_t k = 1; k < K; ++k) want[r] = std::max(want[r], xv[r * K + k]);
    }
    expect_near_all(ops::max_k(x).to_vector<double>(), want, 0.0);
  }
}

TEST(Index, PlanReuseMatchesPerCallOps) {
  Generator g(6);
  Tensor x = randn({2, 3, 13}, g).set_requires_grad();
  Tensor grid = randn({2, 3, 10}, g).set_requires_grad();
  Tensor w = rand_uniform({2, 13}, 0.5, 2.0, g);
  Tensor idx = random_index({2, 13}, 10, 7);
  Tensor u = randn({2, 3, 10}, g), v = randn({2, 3, 13}, g);
  auto run = [&](bool with_plan) {
    x.zero_grad();
    grid.zero_grad();
    ops::ScatterPlan plan = with_plan ? ops::scatter_plan(idx, 10) : ops::ScatterPlan();
    Tensor s = with_plan ? ops::scatter_add(x, plan, w) : ops::scatter_add(x, idx, w, 10);
    Tensor r = with_plan ? ops::gather(grid, plan) : ops::gather(grid, idx);
    ops::add(ops::sum(ops::mul(s, u)), ops::sum(ops::mul(r, v))).backward();
    return std::vector<Tensor>{s.detach(), r.detach(), x.grad(), grid.grad()};
  };
  auto a = run(false), b = run(true);
  for (size_t i = 0; i < a.size(); ++i) EXPECT_TRUE(bitwise_equal(a[i], b[i])) << "tensor " << i;
}

void expect_error_mentions(const std::function<void()>& f, const std::vector<std::string>& parts) {
  try {
    f();
    ADD_FAILURE() << "no error thrown";
  } catch (const Error& e) {
    for (const auto& p : parts) EXPECT_NE(std::string(e.what()).find(p), std::string::npos) << e.what();
  }
}

void check_bad_indices(Device d) {
  Generator g(8);
  Tensor x = randn({2, 3, 6}, g, DType::F32, d);
  Tensor bad = Tensor::from_vector(std::vector<int32_t>{0, 1, 2, 3, 6, 5, 4, 3}, {2, 4}).to(d);  // [1, 0] = 6
  Tensor neg = Tensor::from_vector(std::vector<int32_t>{0, 1, -1, 3, 5, 5}, {2, 3}).to(d);     // [0, 2] = -1
  expect_error_mentions([&] { ops::gather(x, bad); }, {"gather", "idx[1, 0] = 6", "[0, 6)"});
  expect_error_mentions([&] { ops::gather(x, neg); }, {"gather", "idx[0, 2] = -1"});
  Tensor xs = randn({2, 3, 4}, g, DType::F32, d);
  expect_error_mentions([&] { ops::scatter_add(xs, bad, Tensor(), 6); }, {"scatter_add", "idx[1, 0] = 6"});
  expect_error_mentions([&] { ops::scatter_plan(neg, 6); }, {"scatter_plan", "idx[0, 2] = -1"});
}
TEST(Index, OutOfRangeIndicesThrowCpu) { check_bad_indices(Device::CPU); }
TEST(Index, OutOfRangeIndicesThrowCuda) {
  if (!have_cuda()) GTEST_SKIP() << "no CUDA device";
  check_bad_indices(Device::CUDA);
}

// Inside a DeferIndexChecks scope: on CUDA a gather's bad index is reported by check(), with
// the same message, and its valid neighbours' values are unaffected; a scatter plan's still
// throws at once (later kernels would read its cells). On the CPU every check is immediate.
void check_deferred_bad_indices(Device d) {
  Generator g(10);
  Tensor x = randn({2, 3, 6}, g, DType::F32, d);
  Tensor bad = Tensor::from_vector(std::vector<int32_t>{0, 1, 2, 3, 6, 5, 4, 3}, {2, 4}).to(d);  // [1, 0] = 6
  Tensor neg = Tensor::from_vector(std::vector<int32_t>{0, 1, -1, 3, 5, 5}, {2, 3}).to(d);     // [0, 2] = -1
  Tensor good = Tensor::from_vector(std::vector<int32_t>{0, 1, 2, 3, 1, 5, 4, 3}, {2, 4}).to(d);
  {
    DeferIndexChecks deferred;
    if (d == Device::CUDA) {
      Tensor y = ops::gather(x, bad), ok = ops::gather(x, good);
      const std::vector<float> yv = y.to_vector<float>(), okv = ok.to_vector<float>();
      for (size_t i = 0; i < yv.size(); ++i) {
        const bool the_bad_one = i >= 12 && i % 4 == 0;  // batch 1, point 0
        EXPECT_TRUE(the_bad_one || yv[i] == okv[i]) << "element " << i;
      }
      expect_error_mentions([&] { deferred.check(); }, {"gather", "idx[1, 0] = 6", "[0, 6)"});
      EXPECT_NO_THROW(deferred.check()) << "a check runs once";
    } else {
      expect_error_mentions([&] { ops::gather(x, bad); }, {"gather", "idx[1, 0] = 6"});
    }
    expect_error_mentions([&] { ops::scatter_plan(neg, 6); }, {"scatter_plan", "idx[0, 2] = -1"});
    if (d == Device::CUDA) ops::gather(x, bad);  // left unchecked: the scope's end drops it without throwing
  }
  expect_error_mentions([&] { ops::gather(x, bad); }, {"gather", "idx[1, 0] = 6"});  // the scope is closed
}
TEST(Index, DeferredChecksCpu) { check_deferred_bad_indices(Device::CPU); }
TEST(Index, DeferredChecksCuda) {
  if (!have_cuda()) GTEST_SKIP() << "no CUDA device";
  check_deferred_bad_indices(Device::CUDA);
}

TEST(Index, WrongShapesThrow) {
  Generator g(9);
  Tensor x = randn({2, 3, 5}, g);
  Tensor idx = random_index({2, 5}, 4, 10);
  expect_error_mentions([&] { ops::gather(randn({2, 3, 5, 2}, g), idx); }, {"gather", "[B, C, M]"});
  expect_error_mentions([&] { ops::gather(x, random_index({3, 5}, 4, 1)); }, {"gather", "B = 2"});
  expect_error_mentions([&] { ops::gather(x, idx.to(DType::I64)); }, {"gather", "i32"});
  expect_error_mentions([&] { ops::scatter_add(x, random_index({2, 4}, 4, 1), Tensor(), 4); }, {"scatter_add", "idx"});
  expect_error_mentions([&] { ops::scatter_add(x, idx, randn({2, 4}, g), 4); }, {"scatter_add", "weight"});
  expect_error_mentions([&] { ops::scatter_add(x, idx, Tensor(), 0); }, {"scatter_add", "cells"});
  expect_error_mentions([&] { ops::max_k(x); }, {"max_k", "[B, C, N, K]"});
  expect_error_mentions([&] { ops::gather(randn({2, 3, 4}, g), ops::scatter_plan(idx, 5)); }, {"gather", "plan"});
}

}  // namespace
}  // namespace waffle::test
