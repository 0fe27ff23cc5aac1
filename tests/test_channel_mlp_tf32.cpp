// channel_mlp on CUDA in TF32 (channels-first: the fused tensor-core kernel of
// kernels/cuda/channel_mlp.cu; channels-last: the cuBLASLt products of channel_mlp_last.cu)
// against a float64 CPU reference, element by element within a bound derived from TF32
// rounding, at small odd shapes (ragged tiles, N not a multiple of 4, B > 1, F != H, a partial
// k-slice) and at the model's shape. The bound, for y = x + w2 h + b2, h = relu(w1 x + b1):
// TF32 rounds each product operand (x, w1, h, w2) to nearest with unit roundoff u = 2^-11 and
// multiplies exactly; to first order a product sum_k a_k b_k is off by at most 2u sum_k |a_k b_k|,
// and h's error (relu is 1-Lipschitz) reaches y through |w2|. So
//   |y_i - y_ref_i| <= 2u (S2_i + S12_i),  S2 = |w2| h,  S12 = |w2| (|w1| |x|)   (entrywise | |)
// plus fp32 accumulation over at most 256 terms (<= 256 * 2^-23 = 2^-15 relative to the same
// sums, far below 2u = 2^-10) and second-order terms: we allow 4u (S2 + S12). The fp32 adds of
// b2 and the residual x are covered by 2^-22 (|b2_i| + |y_ref_i|) (each rounds by <= 2^-24).
// The bound is a worst case: a CPU simulation of these roundings (normal inputs, these scales)
// gives errors of 0.6-3 % of it, while a wrong index or tile gives errors of order |y|. The
// relative L2 error is statistical, not a bound: independent roundings mostly cancel, so it is
// of order u (the simulation: 2.4e-4 at every shape here), and must stay below 4u = 2^-9.
#include <gtest/gtest.h>

#include <algorithm>
#include <array>
#include <cmath>
#include <cstdio>
#include <string>

#include "engine/autograd.h"
#include "engine/ops.h"
#include "engine/precision.h"
#include "engine/random.h"
#include "kernels/device.h"
#include "kernels/fused.h"
#include "kernels/fused_last.h"
#include "tests/op_registry.h"
#include "tests/mix_kernel_settings.h"
#include "tests/test_util.h"

namespace waffle {
namespace {

constexpr double kU = 1.0 / 2048;  // TF32 unit roundoff, 2^-11

struct Tf32Run {
  bool fused = false;  // the channels-first fused kernel (not the cuBLAS composition) ran
  double rel_l2 = 0;   // against the float64 reference
};

Tf32Run check_tf32(int64_t B, int64_t F, int64_t H, int64_t N, uint64_t seed,
                ops::TokenLayout layout = ops::TokenLayout::ChannelsFirst) {
  const bool last = layout == ops::TokenLayout::ChannelsLast;
  SCOPED_TRACE(::testing::Message() << "B " << B << " F " << F << " H " << H << " N " << N
                                    << (last ? " channels-last" : " channels-first"));
  NoGradGuard ng;
  Generator g(seed);
  // Weights at the scale of a trained layer (1 / sqrt(fan-in)), so h and y are O(1).
  Tensor x = randn({B, F, N}, g), w1 = ops::scale(randn({H, F}, g), 1 / std::sqrt(double(F))),
         b1 = ops::scale(randn({H}, g), 0.1), w2 = ops::scale(randn({F, H}, g), 1 / std::sqrt(double(H))),
         b2 = ops::scale(randn({F}, g), 0.1);
  Tensor cx = x.to(Device::CUDA), cw1 = w1.to(Device::CUDA), cb1 = b1.to(Device::CUDA), cw2 = w2.to(Device::CUDA),
         cb2 = b2.to(Device::CUDA);
  // The result back in [B, F, N] whatever the layout it was computed in.
  auto run = [&](MatmulPrecision p) {
    MatmulPrecisionGuard pg(p);
    if (!last) return ops::channel_mlp(cx, cw1, cb1, cw2, cb2).to(Device::CPU);
    Tensor y = ops::channel_mlp(cx.transpose(1, 2).contiguous(), cw1, cb1, cw2, cb2, layout);
    return y.transpose(1, 2).contiguous().to(Device::CPU);
  };
  Tensor tf32 = run(MatmulPrecision::TF32), strict = run(MatmulPrecision::Strict);

  Tensor x64 = x.to(DType::F64), w164 = w1.to(DType::F64), b164 = b1.to(DType::F64), w264 = w2.to(DType::F64),
         b264 = b2.to(DType::F64);
  Tensor ref = ops::channel_mlp(x64, w164, b164, w264, b264);
  Tensor h = ops::relu(ops::conv1x1(x64, w164, b164));
  // S2 + S12 = |w2| (h + |w1| |x|): one product (h >= 0).
  Tensor sums = ops::conv1x1(ops::add(h, ops::conv1x1(test::abs_f64(x64), test::abs_f64(w164))), test::abs_f64(w264));

  Tensor got = tf32.to(DType::F64);
  const double *y = got.data<double>(), *r = ref.data<double>(), *s = sums.data<double>(), *bias = b264.data<double>();
  int64_t bad = 0;
  double worst = 0;  // max |error| / bound
  for (int64_t i = 0; i < got.numel(); ++i) {
    const int64_t f = (i / N) % F;
    const double bound = 4 * kU * s[i] + std::ldexp(1.0, -22) * (std::fabs(bias[f]) + std::fabs(r[i]));
    const double err = std::fabs(y[i] - r[i]);
    worst = std::max(worst, err / bound);
    if (!(err <= bound) && bad++ < 5)
      ADD_FAILURE() << "y[" << i << "] = " << y[i] << ", float64 " << r[i] << ", error " << err << " > bound " << bound;
  }
  EXPECT_EQ(bad, 0) << "elements outside the TF32 bound";
  const double rel = test::rel_l2(tf32, ref), rel_strict = test::rel_l2(strict, ref);
  EXPECT_LE(rel, 4 * kU);
  // Without this the test would pass on the strict path too: TF32 must actually have run.
  EXPECT_FALSE(test::bitwise_equal(tf32, strict)) << "TF32 result equals the strict fp32 one";
#ifdef WAFFLE_WITH_CUDA
  const kernels::MlpShape shape{B, F, H, N, true};
  const bool fused = !last && kernels::cuda::channel_mlp_fused(shape);
  const bool wgmma = last && kernels::cuda::channel_mlp_last_tf32_wgmma(shape);
#else
  const bool fused = false, wgmma = false;
#endif
  const char* path = last ? (wgmma ? "TF32 wgmma kernel, channels-last" : "cuBLASLt, channels-last")
                          : fused ? "fused kernel" : "cuBLAS composition";
  std::printf("  channel_mlp TF32 B %lld F %lld H %lld N %lld (%s): worst error / bound %.3g, relative L2 %.3g "
              "(strict fp32 %.3g)\n",
              static_cast<long long>(B), static_cast<long long>(F), static_cast<long long>(H),
              static_cast<long long>(N), path, worst, rel, rel_strict);
  return {fused, rel};
}

TEST(ChannelMlpTf32, SmallOddShapesWithinTheTf32Bound) {
  if (!test::have_cuda()) GTEST_SKIP() << "no CUDA device";
  check_tf32(2, 48, 48, 333, 1);
  check_tf32(3, 64, 112, 130, 2);
}

TEST(ChannelMlpTf32, ChannelsLastWithinTheTf32Bound) {
  if (!test::have_cuda()) GTEST_SKIP() << "no CUDA device";
  check_tf32(2, 48, 48, 333, 4, ops::TokenLayout::ChannelsLast);
  check_tf32(3, 64, 112, 130, 5, ops::TokenLayout::ChannelsLast);
  check_tf32(1, 256, 256, 58568, 6, ops::TokenLayout::ChannelsLast);
}

#ifdef WAFFLE_WITH_CUDA
// w1, b1, w2, b2 at the model's width on CUDA, the weights at the trained model's scale.
std::array<Tensor, 4> model_width_weights(Generator& g) {
  return {ops::scale(randn({256, 256}, g), 1.0 / 16).to(Device::CUDA), randn({256}, g).to(Device::CUDA),
          ops::scale(randn({256, 256}, g), 1.0 / 16).to(Device::CUDA), randn({256}, g).to(Device::CUDA)};
}

// The one-kernel TF32 wgmma form: within the same bound, with every product operand rounded to
// nearest (w1 and w2 in its weight pass, x stored biased for the products, which truncate):
// its relative L2 error at most u, where rounding to nearest gives ~u / 2 (the simulation
// above, 2.4e-4; cuBLASLt 2.4e-4 at the model's shape) and truncation ~1.3u (the kernel's first
// form: 6.5e-4, which put the trained model's labels below the 99.9 %) -- at the model's
// shape (458 tiles), a batch of two with a part tile, one point and two tiles a block on a
// 132-SM card (each warpgroup reloads its rows between tiles), with its x tile reloaded in
// halves under the products and whole at each tile's end; deterministic; and the kernel itself
// ran.
TEST(ChannelMlpTf32, WgmmaKernelWithinTheTf32Bound) {
  if (!test::have_cuda()) GTEST_SKIP() << "no CUDA device";
  if (!test::wgmma_expected()) GTEST_SKIP() << "not a compute capability 9.0 device with sm_90a code in the build";
  const kernels::cuda::ScopedWgmma on(kernels::cuda::WgmmaKernel::kChannelMixTf32, true);
  const test::Tf32MixSettings restore;
  const struct {
    int64_t B, N;
  } shapes[] = {{1, 58568}, {2, 333}, {1, 1}, {1, 128 * 132 * 2},
                {1, 128 * 132 * 6 + 77}};  // (six rounds and a part: each barrier past its second reuse)
  const auto last = ops::TokenLayout::ChannelsLast;
  for (const bool split : {true, false}) {
    kernels::cuda::set_channel_mlp_tf32_wgmma_split(split);
    std::printf("  (x reloaded %s)\n", split ? "in halves" : "whole");
    uint64_t seed = 7;
    for (const auto& sh : shapes) {
      EXPECT_LE(check_tf32(sh.B, 256, 256, sh.N, seed++, last).rel_l2, kU)
          << "B " << sh.B << " N " << sh.N << ": the products' operands are not rounded to nearest";
    }
  }
  kernels::cuda::set_channel_mlp_tf32_wgmma_split(true);
  NoGradGuard ng;
  MatmulPrecisionGuard pg(MatmulPrecision::TF32);
  Generator g(11);
  const Tensor x = randn({1, 4000, 256}, g).to(Device::CUDA);
  const auto [w1, b1, w2, b2] = model_width_weights(g);
  EXPECT_TRUE(test::bitwise_equal(ops::channel_mlp(x, w1, b1, w2, b2, last).to(Device::CPU),
                                  ops::channel_mlp(x, w1, b1, w2, b2, last).to(Device::CPU)))
      << "two runs differ";
  kernels::MlpShape s{1, 256, 256, 4000, true};
  Tensor y = Tensor::empty({1, 4000, 256}, DType::F32, Device::CUDA),
         scratch = Tensor::empty({kernels::cuda::kTf32ChannelMixScratch}, DType::F32, Device::CUDA);
  EXPECT_TRUE(kernels::cuda::channel_mlp_last_tf32_wgmma_fwd(x.data<float>(), w1.data<float>(), b1.data<float>(),
                                                             w2.data<float>(), b2.data<float>(), y.data<float>(),
                                                             scratch.data<float>(), s, kernels::cuda::current_stream()))
      << "the TF32 wgmma kernel did not serve the model's width";
}
// A setting of the TF32 wgmma kernel that keeps every row's bits, under each value of another
// (test::expect_setting_keeps_the_bits's shapes).
void expect_the_same_bits(bool (*changed)(bool), bool (*under)(bool), const char* what, uint64_t seed) {
  const kernels::cuda::ScopedWgmma on(kernels::cuda::WgmmaKernel::kChannelMixTf32, true);
  const test::Tf32MixSettings restore;
  NoGradGuard ng;
  MatmulPrecisionGuard pg(MatmulPrecision::TF32);
  Generator g(seed);
  const auto [w1, b1, w2, b2] = model_width_weights(g);
  test::expect_setting_keeps_the_bits(
      changed, under, what, [&](int64_t B, int64_t N) { return randn({B, N, 256}, g).to(Device::CUDA); },
      [&](const Tensor& x) { return ops::channel_mlp(x, w1, b1, w2, b2, ops::TokenLayout::ChannelsLast); });
}

// Balanced tiles (each block a run of 64-row halves, a warpgroup idle where its count is odd)
// compute each row as the tiles in turn do, with either reload.
TEST(ChannelMlpTf32, BalancedTilesAreTheTilesInTurnBitForBit) {
  if (!test::have_cuda()) GTEST_SKIP() << "no CUDA device";
  if (!test::wgmma_expected()) GTEST_SKIP() << "not a compute capability 9.0 device with sm_90a code in the build";
  expect_the_same_bits(kernels::cuda::set_channel_mlp_tf32_wgmma_balanced, kernels::cuda::set_channel_mlp_tf32_wgmma_split,
                       "balanced tiles", 17);
}

// The first tile box by box (its first products waiting for one box, not four) loads the same
// tile: the same bits, balanced or tiles in turn.
TEST(ChannelMlpTf32, FirstTileByBoxIsTheWholeTileBitForBit) {
  if (!test::have_cuda()) GTEST_SKIP() << "no CUDA device";
  if (!test::wgmma_expected()) GTEST_SKIP() << "not a compute capability 9.0 device with sm_90a code in the build";
  expect_the_same_bits(kernels::cuda::set_channel_mlp_first_tile_by_box, kernels::cuda::set_channel_mlp_tf32_wgmma_balanced,
                       "the first tile box by box", 19);
}

// The kernel's weights made once (ops::tf32_mlp_weights, as a folded model's ChannelMix keeps
// them) give the bits of the weights made in the call, plain and gathered, at the model's shape
// and at a part tile in a batch of two; and the kernel reads that copy, not w1 and w2 (another
// pair's copy changes the result; WAFFLE_TF32_WEIGHTS_ONCE=0 would remake it over that copy).
TEST(ChannelMlpTf32, WeightsMadeOnceAreTheCallsBitForBit) {
  if (!test::have_cuda()) GTEST_SKIP() << "no CUDA device";
  if (!test::wgmma_expected()) GTEST_SKIP() << "not a compute capability 9.0 device with sm_90a code in the build";
  const kernels::cuda::ScopedWgmma on(kernels::cuda::WgmmaKernel::kChannelMixTf32, true);
  NoGradGuard ng;
  MatmulPrecisionGuard pg(MatmulPrecision::TF32);
  const auto last = ops::TokenLayout::ChannelsLast;
  Generator g(29);
  const auto [w1, b1, w2, b2] = model_width_weights(g);
  const Tensor made = ops::tf32_mlp_weights(w1, w2), other = ops::tf32_mlp_weights(w2, w1);
  ASSERT_TRUE(made.defined()) << "tf32_mlp_weights did not serve where the TF32 kernel does";
  // The model's Conv1x1 weights, [256, 256, 1] (ChannelMix's fc1 and fc2): the same copy. (Until
  // session 23 they got none, and the network remade the copy every call.)
  const Tensor from_layers = ops::tf32_mlp_weights(w1.reshape({256, 256, 1}), w2.reshape({256, 256, 1}));
  ASSERT_TRUE(from_layers.defined()) << "tf32_mlp_weights did not serve the model's [256, 256, 1] weights";
  EXPECT_TRUE(test::bitwise_equal(from_layers.to(Device::CPU), made.to(Device::CPU)));
  for (const Shape& shape : {Shape{1, 58568, 256}, Shape{2, 333, 256}}) {
    SCOPED_TRACE(shape_str(shape));
    const Tensor x = randn(shape, g).to(Device::CUDA);
    const Tensor per_call = ops::channel_mlp(x, w1, b1, w2, b2, last).to(Device::CPU);
    EXPECT_TRUE(test::bitwise_equal(ops::channel_mlp(x, w1, b1, w2, b2, last, nullptr, made).to(Device::CPU), per_call));
    EXPECT_FALSE(test::bitwise_equal(ops::channel_mlp(x, w1, b1, w2, b2, last, nullptr, other).to(Device::CPU), per_call))
        << "the kernel did not read the copy it was given";
    const int64_t cells = 500;
    std::vector<int32_t> idx(shape[0] * shape[1]);
    for (auto& c : idx) c = static_cast<int32_t>(g.next_u64() % cells);
    const ops::GatheredResidual gathered{randn({shape[0], cells, 256}, g).to(Device::CUDA),
                                         ops::scatter_plan(Tensor::from_vector(idx, {shape[0], shape[1]}).to(Device::CUDA), cells)};
    EXPECT_TRUE(test::bitwise_equal(ops::channel_mlp(x, w1, b1, w2, b2, last, &gathered, made).to(Device::CPU),
                                    ops::channel_mlp(x, w1, b1, w2, b2, last, &gathered).to(Device::CPU)))
        << "gathered";
  }
}
#endif

TEST(ChannelMlpTf32, ModelShapeWithinTheTf32Bound) {
  if (!test::have_cuda()) GTEST_SKIP() << "no CUDA device";
  const bool fused = check_tf32(1, 256, 256, 58568, 3).fused;
  // Hopper's 227 KB of shared memory per block holds the kernel's 216 KB: the fused kernel
  // must serve the model's shape there (else the speed figures would be the fallback's).
  if (kernels::cuda::device_description().find("sm_9") != std::string::npos) {
    EXPECT_TRUE(fused) << "the fused TF32 kernel did not run at the model's shape on " << kernels::cuda::device_description();
  }
}

// tf32_mlp_weights serves only the TF32 kernel (CUDA f32 256 x 256): undefined on the CPU; its
// operands and channel_mlp's tf32_weights are checked, with errors that name them.
TEST(ChannelMlpTf32, KernelWeightsAreCheckedAndCpuHasNone) {
  Generator g(31);
  const Tensor w1 = randn({256, 256}, g), w2 = randn({256, 256}, g);
  EXPECT_FALSE(ops::tf32_mlp_weights(w1, w2).defined()) << "made the TF32 kernel's weights on the CPU";
  auto message = [](auto&& f) {
    try {
      f();
    } catch (const Error& e) {
      return std::string(e.what());
    }
    return std::string("no error");
  };
  EXPECT_NE(message([&] { ops::tf32_mlp_weights(w1, randn({256, 128}, g)); }).find("tf32_mlp_weights: w1 is"),
            std::string::npos);
  const Tensor x = randn({1, 10, 256}, g), b = randn({256}, g);
  const std::string m = message([&] {
    ops::channel_mlp(x, w1, b, w2, b, ops::TokenLayout::ChannelsFirst, nullptr, randn({1000}, g));
  });
  EXPECT_NE(m.find("channel_mlp: tf32_weights is"), std::string::npos) << m;
  EXPECT_NE(m.find("tf32_mlp_weights(w1, w2)"), std::string::npos) << m;
}

}  // namespace
}  // namespace waffle
