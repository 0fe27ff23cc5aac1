// edge_conv_max on TF32 tensor cores (--precision tf32) against a float64 CPU reference, with
// an elementwise error bound computed from the data: TF32 keeps 10 explicit mantissa bits
// (unit roundoff u = 2^-11), so each product w2 * h carries at most (2u + u^2) |w2| |h|, the fp32
// accumulation over F terms at most F 2^-23 of sum |w2| |h| (2^-23: tensor-core accumulation
// may truncate), and the hidden values' own fp32 error enters through |w2|. h >= 0 (a ReLU), so
// sum_f |w2| |h| maximized over k is edge_conv_max itself with |w2|: the bound's main term.
#include <gtest/gtest.h>

#include <cmath>

#include "engine/autograd.h"
#include "engine/ops.h"
#include "engine/precision.h"
#include "engine/random.h"
#include "kernels/device.h"
#include "tests/op_registry.h"
#include "tests/test_util.h"

namespace waffle {
namespace {

using test::randn_cpu;
using test::random_index;

Tensor abs_of(const Tensor& t) {
  std::vector<double> v = t.to(DType::F64).to_vector<double>();
  for (double& e : v) e = std::fabs(e);
  return Tensor::from_vector(v, t.shape());
}

void check_tf32(int64_t B, int64_t C, int64_t N, int64_t K, int64_t F, int64_t G) {
  NoGradGuard ng;
  Tensor x = randn_cpu({B, C, N}, 11), nbr = random_index({B, N * K}, N, 12);
  Tensor w1 = randn_cpu({F, C}, 13), b1 = randn_cpu({F}, 14), w2 = ops::scale(randn_cpu({G, F}, 15), 1.0 / std::sqrt(double(F)));
  Tensor got, strict;
  {
    MatmulPrecisionGuard tf32(MatmulPrecision::TF32);
    got = ops::edge_conv_max(x.to(Device::CUDA), nbr.to(Device::CUDA), w1.to(Device::CUDA), b1.to(Device::CUDA),
                             w2.to(Device::CUDA));
  }
  strict = ops::edge_conv_max(x.to(Device::CUDA), nbr.to(Device::CUDA), w1.to(Device::CUDA), b1.to(Device::CUDA),
                              w2.to(Device::CUDA));
  // Without this the bound below would pass on the strict kernel too: TF32 must have run.
  EXPECT_FALSE(test::bitwise_equal(got, strict)) << "the TF32 result equals the strict fp32 one";
  auto f64 = [](const Tensor& t) { return t.to(DType::F64); };
  const std::vector<double> want = ops::edge_conv_max(f64(x), nbr, f64(w1), f64(b1), f64(w2)).to_vector<double>();
  const std::vector<double> mag = ops::edge_conv_max(f64(x), nbr, f64(w1), f64(b1), abs_of(w2)).to_vector<double>();
  const std::vector<float> y = got.to(Device::CPU).to_vector<float>();
  // The hidden values' fp32 error: (C + 1) 2^-24 (sum_c |w1| |rel| + |b1|), |rel| <= 2 max |x|.
  const std::vector<float> xs = x.to_vector<float>(), w1v = w1.to_vector<float>(), b1v = b1.to_vector<float>(),
                           w2v = w2.to_vector<float>();
  double xmax = 0;
  for (float v : xs) xmax = std::max(xmax, double(std::fabs(v)));
  std::vector<double> hidden_err(G, 0.0);
  for (int64_t g = 0; g < G; ++g)
    for (int64_t f = 0; f < F; ++f) {
      double s = std::fabs(b1v[f]);
      for (int64_t c = 0; c < C; ++c) s += std::fabs(w1v[f * C + c]) * 2 * xmax;
      hidden_err[g] += std::fabs(w2v[g * F + f]) * (C + 1) * std::ldexp(1.0, -24) * s;
    }
  const double u = std::ldexp(1.0, -11), per_term = 2 * u + u * u + F * std::ldexp(1.0, -23);
  ASSERT_EQ(y.size(), want.size());
  double err2 = 0, ref2 = 0, worst = 0;
  int64_t over = 0;
  for (size_t i = 0; i < y.size(); ++i) {
    const int64_t g = int64_t(i / N) % G;
    const double e = std::fabs(double(y[i]) - want[i]);
    const double bound = per_term * mag[i] + hidden_err[g] + 1e-7 * std::fabs(want[i]);
    over += e > bound;
    worst = std::max(worst, e / bound);
    err2 += e * e;
    ref2 += want[i] * want[i];
  }
  std::printf("edge_conv_max TF32 [%lld x %lld x %lld], K %lld, F %lld: relative L2 %.3g, worst error / bound %.3f\n",
              (long long)B, (long long)G, (long long)N, (long long)K, (long long)F, std::sqrt(err2 / ref2), worst);
  EXPECT_EQ(over, 0) << "elements past the TF32 bound (worst at " << worst << " x the bound)";
  EXPECT_LT(std::sqrt(err2 / ref2), 2e-3);  // the order TF32's 2^-11 rounding gives
}

TEST(EdgeConvTf32, MatchesFloat64WithinTheTf32BoundOnOddShapes) {
  if (kernels::cuda::device_count() == 0) GTEST_SKIP() << "no CUDA device";
  check_tf32(2, 5, 203, 16, 40, 200);  // F and G off the 32 / 128 tile, a ragged last tile
  check_tf32(1, 3, 97, 7, 64, 64);     // K that does not divide the 128 columns
}

TEST(EdgeConvTf32, MatchesFloat64WithinTheTf32BoundAtTheModelShape) {
  if (kernels::cuda::device_count() == 0) GTEST_SKIP() << "no CUDA device";
  check_tf32(1, 5, 58568, 16, 256, 256);
}

}  // namespace
}  // namespace waffle
