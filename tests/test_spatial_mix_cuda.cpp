// The CUDA channels-last spatial mix (kernels/cuda/spatial_mix_last.cu) on real cells.
#include <gtest/gtest.h>

#include <functional>

#include "engine/autograd.h"
#include "engine/ops.h"
#include "engine/random.h"
#include "io/point_cloud.h"
#include "kernels/device.h"
#include "kernels/fused_last.h"
#include "model/preprocess.h"
#include "tests/kitti00_cells.h"
#include "tests/op_registry.h"
#include "tests/test_util.h"

namespace waffle {
namespace {

// The channels-last spatial mix on the real cells of every projection of scan 00/000000
// (crowded cells of up to 693 points cut by many scatter chunks, tiles at the planes' edges)
// against the CPU op in fp32, and two CUDA runs bit for bit. The registry's spatial_mix_last
// cases cover the small and odd shapes on random cells.
TEST(SpatialMixCuda, MatchesTheCpuOnRealCells) {
  if (kernels::cuda::device_count() == 0) GTEST_SKIP() << "no CUDA device";
  NoGradGuard ng;
  const model::PreprocessConfig cfg = model::PreprocessConfig::semantickitti();
  const model::PreparedScan scan = test::kitti00_cells(cfg);
  const int64_t N = scan.size(), C = 256;
  const auto last = ops::TokenLayout::ChannelsLast;
  Generator g(21);
  Tensor x = randn({1, N, C}, g), weight = rand_uniform({1, N}, 0.0, 1.0, g), scale = randn({C}, g),
         shift = randn({C}, g);
  Tensor w1 = ops::scale(randn({C, 1, 3, 3}, g), 1.0 / 3), b1 = randn({C}, g);
  Tensor w2 = ops::scale(randn({C, 1, 3, 3}, g), 1.0 / 3), b2 = randn({C}, g);
  auto mix = [&](const Tensor& idx, int64_t H, int64_t W, Device d) {
    return ops::spatial_mix(x.to(d), ops::scatter_plan(idx.to(d), H * W), weight.to(d), scale.to(d), shift.to(d),
                            w1.to(d), b1.to(d), w2.to(d), b2.to(d), H, W, last)
        .to(Device::CPU);
  };
  for (size_t p = 0; p < cfg.projections.size(); ++p) {
    SCOPED_TRACE(testing::Message() << "projection " << p);
    const int64_t H = cfg.projections[p].grid0, W = cfg.projections[p].grid1;
    std::vector<int32_t> cells(scan.cells.begin() + int64_t(p) * N, scan.cells.begin() + int64_t(p + 1) * N);
    const Tensor idx = Tensor::from_vector(cells, {1, N});
    const Tensor cpu = mix(idx, H, W, Device::CPU), gpu = mix(idx, H, W, Device::CUDA);
    EXPECT_LE(test::rel_l2(gpu, cpu), 1e-5);  // fp32 sums of up to 693 terms, in other orders
    EXPECT_TRUE(test::bitwise_equal(gpu, mix(idx, H, W, Device::CUDA))) << "two CUDA runs differ";
  }
}

#ifdef WAFFLE_WITH_CUDA
// A plan keeps one set of the scatter's counters for all its layers (no memset a call): each
// call leaves them zero for the next. The same plan through five calls (fp32 and fp16, the
// crowded 250 x 12 planes' cells cut by up to 22 chunks) against a fresh plan each time, bit for
// bit, and its counters zero after.
TEST(SpatialMixCuda, APlansCountersServeItsLayers) {
  if (kernels::cuda::device_count() == 0) GTEST_SKIP() << "no CUDA device";
  NoGradGuard ng;
  const model::PreprocessConfig cfg = model::PreprocessConfig::semantickitti();
  const model::PreparedScan scan = test::kitti00_cells(cfg);
  const int64_t N = scan.size(), C = 256;
  Generator g(31);
  auto cu = [](const Tensor& t) { return t.to(Device::CUDA); };
  Tensor x = cu(randn({1, N, C}, g)), weight = cu(rand_uniform({1, N}, 0.0, 1.0, g)), scale = cu(randn({C}, g)),
         shift = cu(randn({C}, g));
  Tensor w1 = cu(ops::scale(randn({C, 1, 3, 3}, g), 1.0 / 3)), b1 = cu(randn({C}, g));
  Tensor w2 = cu(ops::scale(randn({C, 1, 3, 3}, g), 1.0 / 3)), b2 = cu(randn({C}, g));
  for (size_t p = 0; p < cfg.projections.size(); ++p) {
    const int64_t H = cfg.projections[p].grid0, W = cfg.projections[p].grid1;
    std::vector<int32_t> cells(scan.cells.begin() + int64_t(p) * N, scan.cells.begin() + int64_t(p + 1) * N);
    const Tensor idx = cu(Tensor::from_vector(cells, {1, N}));
    const ops::ScatterPlan kept = ops::scatter_plan(idx, H * W);
    for (const DType dt : {DType::F32, DType::F16}) {
      auto mix = [&](const ops::ScatterPlan& plan) {
        return ops::spatial_mix_grid(x.to(dt), plan, weight, scale, shift, w1, b1, w2, b2, H, W)
            .to(DType::F32)
            .to(Device::CPU);
      };
      for (int call = 0; call < 5; ++call) {
        SCOPED_TRACE(testing::Message() << "projection " << p << (dt == DType::F16 ? ", fp16" : ", fp32") << ", call " << call);
        EXPECT_TRUE(test::bitwise_equal(mix(kept), mix(ops::scatter_plan(idx, H * W))));
      }
    }
    const Tensor& counters = kept.grid_cache->scatter_counters;
    ASSERT_TRUE(counters.defined());
    EXPECT_EQ(counters.numel(), kernels::cuda::spatial_mix_last_counters({1, C, N, H, W}));
    EXPECT_EQ(counters.to(Device::CPU).to_vector<int32_t>(), std::vector<int32_t>(counters.numel(), 0));
  }
}

// The channels-last spatial mix with a kernel setting off and on (`set`), bit for bit, in fp32
// and fp16 storage, on every projection's real cells of scan 00/000000 (crowded cells cut by
// many scatter chunks, tiles at the planes' edges), at C = 256 and at C = 66 (a pair block's
// channels partly past C; rows of 264 / 132 bytes, not whole 128-byte lines).
// `set` returns the setting before; the one before the call is restored after it.
void expect_setting_keeps_the_bits(uint64_t seed, const std::function<bool(bool)>& set) {
  struct Restore {
    const std::function<bool(bool)>& set;
    bool before;
    ~Restore() { set(before); }
  } restore{set, set(false)};
  NoGradGuard ng;
  const model::PreprocessConfig cfg = model::PreprocessConfig::semantickitti();
  const model::PreparedScan scan = test::kitti00_cells(cfg);
  const int64_t N = scan.size();
  for (const int64_t C : {int64_t(256), int64_t(66)}) {
    Generator g(seed);
    Tensor x = randn({1, N, C}, g), weight = rand_uniform({1, N}, 0.0, 1.0, g), scale = randn({C}, g),
           shift = randn({C}, g);
    Tensor w1 = ops::scale(randn({C, 1, 3, 3}, g), 1.0 / 3), b1 = randn({C}, g);
    Tensor w2 = ops::scale(randn({C, 1, 3, 3}, g), 1.0 / 3), b2 = randn({C}, g);
    auto cu = [](const Tensor& t) { return t.to(Device::CUDA); };
    for (const DType dt : {DType::F32, DType::F16}) {
      for (size_t p = 0; p < cfg.projections.size(); ++p) {
        SCOPED_TRACE(testing::Message() << "C " << C << ", " << (dt == DType::F16 ? "fp16" : "fp32") << ", projection " << p);
        const int64_t H = cfg.projections[p].grid0, W = cfg.projections[p].grid1;
        std::vector<int32_t> cells(scan.cells.begin() + int64_t(p) * N, scan.cells.begin() + int64_t(p + 1) * N);
        const ops::ScatterPlan plan = ops::scatter_plan(cu(Tensor::from_vector(cells, {1, N})), H * W);
        auto mix = [&](bool on) {
          set(on);
          return ops::spatial_mix(cu(x).to(dt), plan, cu(weight), cu(scale), cu(shift), cu(w1), cu(b1), cu(w2), cu(b2),
                                  H, W, ops::TokenLayout::ChannelsLast)
              .to(DType::F32)
              .to(Device::CPU);
        };
        const Tensor off = mix(false), on = mix(true);
        EXPECT_TRUE(test::bitwise_equal(off, on)) << "relative L2 " << test::rel_l2(on.to(DType::F64), off.to(DType::F64));
      }
    }
  }
}

// The convolution pair two channels a lane (64 a block, the default) is the one-channel
// kernel's bit for bit: the same taps in the same order.
TEST(SpatialMixCuda, PairTwoChannelsALaneIsTheOneChannelKernelBitForBit) {
  if (kernels::cuda::device_count() == 0) GTEST_SKIP() << "no CUDA device";
  struct Restore {  // (the fp16 pair in fp32 arithmetic: its half2 form rounds its taps' sums)
    int before = kernels::cuda::set_spatial_mix_pair_channels(64);
    bool half_math = kernels::cuda::set_spatial_mix_pair_half_math(false);
    ~Restore() {
      kernels::cuda::set_spatial_mix_pair_channels(before);
      kernels::cuda::set_spatial_mix_pair_half_math(half_math);
    }
  } restore;
  expect_setting_keeps_the_bits(23, [](bool two) { return kernels::cuda::set_spatial_mix_pair_channels(two ? 64 : 32) == 64; });
}

// The scatter with its rows asked into L2 first (set_spatial_mix_scatter_prefetch) sums the
// same rows in the same order.
TEST(SpatialMixCuda, ScatterPrefetchIsTheScatterBitForBit) {
  if (kernels::cuda::device_count() == 0) GTEST_SKIP() << "no CUDA device";
  expect_setting_keeps_the_bits(29, kernels::cuda::set_spatial_mix_scatter_prefetch);
}

// The cut cells summed by the convolution pair from the scatter's parts
// (set_spatial_mix_cut_cells_in_pair) are the scatter finisher's sums, rounded as its grid rows.
TEST(SpatialMixCuda, CutCellsInThePairAreTheFinishersBitForBit) {
  if (kernels::cuda::device_count() == 0) GTEST_SKIP() << "no CUDA device";
  expect_setting_keeps_the_bits(37, kernels::cuda::set_spatial_mix_cut_cells_in_pair);
  // and with the one-channel pair (32 channels a block), which reads the parts as well
  struct Pair {
    int before = kernels::cuda::set_spatial_mix_pair_channels(32);
    ~Pair() { kernels::cuda::set_spatial_mix_pair_channels(before); }
  } one_channel;
  expect_setting_keeps_the_bits(41, kernels::cuda::set_spatial_mix_cut_cells_in_pair);
}
#endif

}  // namespace
}  // namespace waffle
