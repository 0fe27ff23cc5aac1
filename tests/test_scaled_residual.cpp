// ops::scaled_residual (a block's LayerScale, DropPath and residual add in one pass) against the
// three ops it replaces: the same roundings, so the same bits, on the CPU and on CUDA, with and
// without dropped samples; its gradients against theirs; its refusals. (Finite differences and
// CUDA against CPU: the registry's scaled_residual cases.)
#include <gtest/gtest.h>

#include <algorithm>

#include "engine/autograd.h"
#include "engine/ops.h"
#include "engine/random.h"
#include "tests/op_registry.h"
#include "tests/test_util.h"

namespace waffle {
namespace {

// The unfused block end with the factors drop_path draws from a generator seeded `seed`.
Tensor unfused(const Tensor& x, const Tensor& h, const Tensor& w, double p, uint64_t seed) {
  Generator g(seed);
  return ops::add(x, ops::drop_path(ops::channel_scale(h, w), p, p > 0, g));
}
Tensor fused(const Tensor& x, const Tensor& h, const Tensor& w, double p, uint64_t seed) {
  Generator g(seed);
  return ops::scaled_residual(x, h, w, ops::drop_path_factors(x.size(0), p, p > 0, g));
}

void check_against_unfused(Device d) {
  Generator g(3);
  // Batch 8 of the training crop's width; with p = 0.5 some samples are dropped and some kept.
  {
    Generator f(7);
    const std::vector<double> keep = ops::drop_path_factors(8, 0.5, true, f);
    const auto dropped = std::count(keep.begin(), keep.end(), 0.0);
    ASSERT_GT(dropped, 0);
    ASSERT_LT(dropped, 8);
  }
  Tensor x = randn({8, 256, 2000}, g).to(d), h = randn({8, 256, 2000}, g).to(d), w = randn({256, 1, 1}, g).to(d);
  for (double p : {0.0, 0.5}) {
    SCOPED_TRACE(testing::Message() << "p = " << p);
    Tensor a = x.detach().set_requires_grad(), b = h.detach().set_requires_grad(), c = w.detach().set_requires_grad();
    Tensor a2 = x.detach().set_requires_grad(), b2 = h.detach().set_requires_grad(), c2 = w.detach().set_requires_grad();
    const Tensor yf = fused(a, b, c, p, 7), yu = unfused(a2, b2, c2, p, 7);
    EXPECT_TRUE(test::bitwise_equal(yf.to(Device::CPU), yu.to(Device::CPU)));
    const Tensor up = randn({8, 256, 2000}, g).to(d);
    yf.backward(up);
    yu.backward(up);
    EXPECT_TRUE(test::bitwise_equal(a.grad().to(Device::CPU), a2.grad().to(Device::CPU)));
    // dh: w (keep g) unfused, keep (w g) fused: a rounding apart at most.
    EXPECT_LE(test::rel_l2(b.grad().to(Device::CPU), b2.grad().to(Device::CPU)), 1e-7);
    // dw: keep times the sum of h g, against the sum of h (keep g): double sums of fp32 products.
    EXPECT_LE(test::rel_l2(c.grad().to(Device::CPU), c2.grad().to(Device::CPU)), 1e-6);
  }
}

TEST(ScaledResidual, IsTheThreeOpsBitForBitOnTheCpu) { check_against_unfused(Device::CPU); }

TEST(ScaledResidual, IsTheThreeOpsBitForBitOnCuda) {
  if (!test::have_cuda()) GTEST_SKIP() << "no CUDA device";
  check_against_unfused(Device::CUDA);
}

TEST(ScaledResidual, RefusesMismatchedOperands) {
  Generator g(4);
  const Tensor x = randn({2, 3, 5}, g), w = randn({3}, g);
  auto msg = [](auto fn) { return test::error_of(fn); };
  EXPECT_NE(msg([&] { ops::scaled_residual(x, randn({2, 3, 4}, g), w, {}); }).find("must be one shape"),
            std::string::npos);
  EXPECT_NE(msg([&] { ops::scaled_residual(x, x, randn({4}, g), {}); }).find("one a channel"), std::string::npos);
  EXPECT_NE(msg([&] { ops::scaled_residual(x, x, w, {1.0, 0.0, 2.0}); }).find("3 sample factors for a batch of 2"),
            std::string::npos);
}

}  // namespace
}  // namespace waffle
