// edge_conv_max's CUDA paths against a float64 CPU reference: the op in TF32 (--precision tf32,
// cuBLAS chunks on tensor cores) and the cuBLAS-chunk kernel itself in both precisions on ragged
// chunks. The elementwise error bound is computed from the data: TF32 keeps 10 explicit mantissa
// bits (unit roundoff u = 2^-11; fp32: u = 2^-24), so each product w2 * h carries at most
// (2u + u^2) |w2| |h|, the fp32
// accumulation over F terms at most F 2^-23 of sum |w2| |h| (2^-23: tensor-core accumulation
// may truncate), and the hidden values' own fp32 error enters through |w2|. h >= 0 (a ReLU), so
// sum_f |w2| |h| maximized over k is edge_conv_max itself with |w2|: the bound's main term.
#include <gtest/gtest.h>

#include <cmath>

#include "engine/autograd.h"
#include "engine/ops.h"
#include "engine/precision.h"
#include "engine/random.h"
#include "kernels/fused.h"
#include "kernels/device.h"
#include "tests/op_registry.h"
#include "tests/test_util.h"

namespace waffle {
namespace {

using test::randn_cpu;
using test::random_index;

struct EdgeInputs {
  Tensor x, nbr, w1, b1, w2;  // on the CPU
};

EdgeInputs edge_inputs(int64_t B, int64_t C, int64_t N, int64_t K, int64_t F, int64_t G) {
  return {randn_cpu({B, C, N}, 11), random_index({B, N * K}, N, 12), randn_cpu({F, C}, 13), randn_cpu({F}, 14),
          ops::scale(randn_cpu({G, F}, 15), 1.0 / std::sqrt(double(F)))};
}

// got (any device) against float64, elementwise within the bound for products rounded at u.
void expect_within_bound(const EdgeInputs& in, const Tensor& got, double u, const char* what) {
  NoGradGuard ng;
  const int64_t C = in.x.size(1), N = in.x.size(2), F = in.w1.size(0), G = in.w2.size(0);
  auto f64 = [](const Tensor& t) { return t.to(DType::F64); };
  const std::vector<double> want = ops::edge_conv_max(f64(in.x), in.nbr, f64(in.w1), f64(in.b1), f64(in.w2)).to_vector<double>();
  const std::vector<double> mag =
      ops::edge_conv_max(f64(in.x), in.nbr, f64(in.w1), f64(in.b1), test::abs_f64(in.w2)).to_vector<double>();
  const std::vector<float> y = got.to(Device::CPU).to_vector<float>();
  // The hidden values' fp32 error: (C + 1) 2^-24 (sum_c |w1| |rel| + |b1|), |rel| <= 2 max |x|.
  const std::vector<float> xs = in.x.to_vector<float>(), w1v = in.w1.to_vector<float>(), b1v = in.b1.to_vector<float>(),
                           w2v = in.w2.to_vector<float>();
  double xmax = 0;
  for (float v : xs) xmax = std::max(xmax, double(std::fabs(v)));
  std::vector<double> hidden_err(G, 0.0);
  for (int64_t g = 0; g < G; ++g)
    for (int64_t f = 0; f < F; ++f) {
      double s = std::fabs(b1v[f]);
      for (int64_t c = 0; c < C; ++c) s += std::fabs(w1v[f * C + c]) * 2 * xmax;
      hidden_err[g] += std::fabs(w2v[g * F + f]) * (C + 1) * std::ldexp(1.0, -24) * s;
    }
  const double per_term = 2 * u + u * u + F * std::ldexp(1.0, -23);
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
  std::printf("edge_conv_max %s [%lld x %lld], F %lld: relative L2 %.3g, worst error / bound %.3f\n", what,
              (long long)G, (long long)N, (long long)F, std::sqrt(err2 / ref2), worst);
  EXPECT_EQ(over, 0) << what << ": elements past the bound (worst at " << worst << " x the bound)";
}

void check_tf32(int64_t B, int64_t C, int64_t N, int64_t K, int64_t F, int64_t G) {
  NoGradGuard ng;
  const EdgeInputs in = edge_inputs(B, C, N, K, F, G);
  auto run = [&] {
    return ops::edge_conv_max(in.x.to(Device::CUDA), in.nbr.to(Device::CUDA), in.w1.to(Device::CUDA),
                              in.b1.to(Device::CUDA), in.w2.to(Device::CUDA));
  };
  Tensor got;
  {
    MatmulPrecisionGuard tf32(MatmulPrecision::TF32);
    got = run();
  }
  // Without this the bound below would pass on the strict kernel too: TF32 must have run.
  EXPECT_FALSE(test::bitwise_equal(got, run())) << "the TF32 result equals the strict fp32 one";
  expect_within_bound(in, got, std::ldexp(1.0, -11), "TF32 op");
  // the order TF32's 2^-11 rounding gives
  EXPECT_LT(test::rel_l2(got.to(Device::CPU), ops::edge_conv_max(in.x, in.nbr, in.w1, in.b1, in.w2)), 2e-3);
}

#ifdef WAFFLE_WITH_CUDA  // CPU-only builds have no kernels::cuda symbols (device_count() is 0 there)
// The cuBLAS-chunk kernel called directly, chunks of chunk_cols columns (a ragged last one).
Tensor run_gemm_path(const EdgeInputs& in, int64_t chunk_cols, bool tf32) {
  kernels::EdgeConvShape s;
  s.B = in.x.size(0), s.C = in.x.size(1), s.N = in.x.size(2), s.K = in.nbr.size(1) / s.N, s.F = in.w1.size(0),
  s.G = in.w2.size(0);
  Tensor x = in.x.to(Device::CUDA), nbr = in.nbr.to(Device::CUDA), w1 = in.w1.to(Device::CUDA),
         b1 = in.b1.to(Device::CUDA), w2 = in.w2.to(Device::CUDA);
  Tensor y = Tensor::empty({s.B, s.G, s.N}, DType::F32, Device::CUDA);
  Tensor scratch = Tensor::empty({kernels::cuda::edge_conv_gemm_scratch_floats(s, chunk_cols)}, DType::F32, Device::CUDA);
  kernels::cuda::edge_conv_max_gemm_fwd(x.data<float>(), nbr.data<int32_t>(), w1.data<float>(), b1.data<float>(),
                                        w2.data<float>(), y.data<float>(), scratch.data<float>(), chunk_cols, tf32, s,
                                        nullptr, kernels::cuda::current_stream());
  return y;
}
#endif

TEST(EdgeConvGemm, BothPrecisionsWithinTheirBoundsOnRaggedChunks) {
  if (kernels::cuda::device_count() == 0) GTEST_SKIP() << "no CUDA device";
#ifdef WAFFLE_WITH_CUDA
  NoGradGuard ng;
  struct Case { int64_t B, C, N, K, F, G, chunk_cols; };
  for (const Case c : {Case{2, 5, 203, 16, 40, 200, 100}, Case{1, 3, 97, 7, 64, 64, 50}, Case{1, 5, 300, 16, 96, 80, 16384}}) {
    const EdgeInputs in = edge_inputs(c.B, c.C, c.N, c.K, c.F, c.G);
    SCOPED_TRACE(testing::Message() << "N " << c.N << ", K " << c.K << ", chunk " << c.chunk_cols << " columns");
    expect_within_bound(in, run_gemm_path(in, c.chunk_cols, false), std::ldexp(1.0, -24), "cuBLAS chunks, strict");
    expect_within_bound(in, run_gemm_path(in, c.chunk_cols, true), std::ldexp(1.0, -11), "cuBLAS chunks, TF32");
    // Deterministic: a second run gives the same bits.
    EXPECT_TRUE(test::bitwise_equal(run_gemm_path(in, c.chunk_cols, false), run_gemm_path(in, c.chunk_cols, false)));
  }
#endif
}

TEST(EdgeConvGemm, BadNeighbourIndexNamesItsPositionInTf32) {
  if (kernels::cuda::device_count() == 0) GTEST_SKIP() << "no CUDA device";
  NoGradGuard ng;
  MatmulPrecisionGuard tf32(MatmulPrecision::TF32);
  Tensor x = randn_cpu({1, 5, 10}, 1), w1 = randn_cpu({8, 5}, 2), b1 = randn_cpu({8}, 3), w2 = randn_cpu({4, 8}, 4);
  Tensor bad = random_index({1, 10 * 3}, 10, 5);
  bad.data<int32_t>()[7] = 10;
  const std::string msg = test::error_of([&] {
    ops::edge_conv_max(x.to(Device::CUDA), bad.to(Device::CUDA), w1.to(Device::CUDA), b1.to(Device::CUDA),
                       w2.to(Device::CUDA));
  });
  EXPECT_NE(msg.find("edge_conv_max: idx[0, 7] = 10 is outside [0, 10)"), std::string::npos) << msg;
}

TEST(EdgeConvTf32, MatchesFloat64WithinTheTf32BoundOnOddShapes) {
  if (kernels::cuda::device_count() == 0) GTEST_SKIP() << "no CUDA device";
  check_tf32(2, 5, 203, 16, 40, 200);  // F and G off the 32 / 128 tile, a ragged last tile
  check_tf32(1, 3, 97, 7, 64, 64);     // K that does not divide the 128 columns
  check_tf32(2, 8, 999, 16, 80, 256);  // a batch of two, C = 8, G = 256
}

TEST(EdgeConvTf32, MatchesFloat64WithinTheTf32BoundAtTheModelShape) {
  if (kernels::cuda::device_count() == 0) GTEST_SKIP() << "no CUDA device";
  check_tf32(1, 5, 58568, 16, 256, 256);
}

#ifdef WAFFLE_WITH_CUDA
// The TF32 wgmma kernel (edge_conv_tf32_wgmma.cu, F = G = 256, C <= 5; off by default), switched
// on: within the same TF32 bound, deterministic, NaN outputs where the CPU op has them, and a bad
// neighbour named as in the other paths.
TEST(EdgeConvTf32, WgmmaKernelWithinTheTf32Bound) {
  if (kernels::cuda::device_count() == 0) GTEST_SKIP() << "no CUDA device";
  const kernels::cuda::ScopedWgmma on(kernels::cuda::WgmmaKernel::kEmbeddingTf32, true);
  kernels::EdgeConvShape model;
  model.C = 5, model.K = 16, model.F = model.G = 256, model.N = 58568;
  if (test::wgmma_expected()) {
    EXPECT_TRUE(kernels::cuda::edge_conv_tf32_wgmma(model)) << "the TF32 wgmma kernel does not serve the model";
  }
  std::printf("  (F = 256 in TF32 through %s)\n",
              kernels::cuda::edge_conv_tf32_wgmma(model) ? "the wgmma kernel" : "cuBLAS's chunks");
  check_tf32(2, 5, 515, 16, 256, 256);  // a batch of two, a part tile
  check_tf32(1, 3, 301, 16, 256, 256);  // C < 5: the empty slots
  check_tf32(1, 5, 58568, 16, 256, 256);
  NoGradGuard ng;
  MatmulPrecisionGuard tf32(MatmulPrecision::TF32);
  EdgeInputs in = edge_inputs(1, 5, 2000, 16, 256, 256);
  auto run = [&](const Tensor& x) {
    return ops::edge_conv_max(x.to(Device::CUDA), in.nbr.to(Device::CUDA), in.w1.to(Device::CUDA),
                              in.b1.to(Device::CUDA), in.w2.to(Device::CUDA)).to(Device::CPU);
  };
  EXPECT_TRUE(test::bitwise_equal(run(in.x), run(in.x)));
  Tensor xn = in.x.clone();
  xn.data<float>()[1 * 2000 + 5] = std::nanf("");  // point 5's channel 1
  const auto got = run(xn).to_vector<float>();
  const auto cpu = ops::edge_conv_max(xn, in.nbr, in.w1, in.b1, in.w2).to_vector<float>();
  int64_t nans = 0, differ = 0;
  for (size_t i = 0; i < cpu.size(); ++i) nans += std::isnan(cpu[i]), differ += std::isnan(got[i]) != std::isnan(cpu[i]);
  EXPECT_GT(nans, 256);
  EXPECT_EQ(differ, 0) << "outputs NaN in one of the TF32 kernel and the CPU op only";
  Tensor bad = in.nbr.clone();
  bad.data<int32_t>()[37] = 2000;
  const std::string msg = test::error_of([&] {
    ops::edge_conv_max(in.x.to(Device::CUDA), bad.to(Device::CUDA), in.w1.to(Device::CUDA), in.b1.to(Device::CUDA),
                       in.w2.to(Device::CUDA));
  });
  EXPECT_NE(msg.find("idx[0, 37] = 2000 is outside [0, 2000)"), std::string::npos) << msg;
}
#endif

}  // namespace
}  // namespace waffle
