// The CUDA channels-last spatial mix's two forms of its convolution pair (kernels/fused_last.h:
// tiles in shared memory, the op's; a sliding window, the benchmark variant) give the same bits
// on the real cells of every projection of scan 00/000000, in fp32 and fp16 storage: the same
// taps in the same order, only the work split differs. (Each form against the CPU: the
// registry's spatial_mix_last cases.) And the fp16 spatial mix with its gather folded into the
// channel mix after it against the two ops.
#include <gtest/gtest.h>

#include <cmath>

#include "engine/autograd.h"
#include "engine/ops.h"
#include "engine/random.h"
#include "io/point_cloud.h"
#include "kernels/device.h"
#include "kernels/fused_last.h"
#include "kernels/index.h"
#include "model/preprocess.h"
#include "tests/op_registry.h"
#include "tests/test_util.h"

namespace waffle {
namespace {

// Scan 00/000000 pre-processed with cfg (its cells; no kNN graph or up-sampling map).
model::PreparedScan kitti00(const model::PreprocessConfig& cfg) {
  const io::PointCloud c =
      io::read_kitti_bin(std::string(WAFFLE_SHARED_DATA) + "/semantickitti/sequences/00/velodyne/000000.bin");
  model::PreprocessOptions po;
  po.upsample = false;
  po.neighbors = false;
  return model::preprocess_scan(c.data.data(), c.size(), cfg, po);
}

TEST(SpatialMixCuda, TiledPairEqualsTheSlidingWindowOnRealCells) {
  if (kernels::cuda::device_count() == 0) GTEST_SKIP() << "no CUDA device";
#ifdef WAFFLE_WITH_CUDA
  NoGradGuard ng;
  const model::PreprocessConfig cfg = model::PreprocessConfig::semantickitti();
  const model::PreparedScan scan = kitti00(cfg);
  const int64_t N = scan.size(), C = 256;
  Generator g(21);
  const Device dev = Device::CUDA;
  Tensor weight = rand_uniform({1, N}, 0.0, 1.0, g).to(dev), scale = randn({C}, g).to(dev), shift = randn({C}, g).to(dev);
  Tensor w1 = randn({C * 9}, g).to(dev), b1 = randn({C}, g).to(dev), w2 = randn({C * 9}, g).to(dev),
         b2 = randn({C}, g).to(dev);
  for (size_t p = 0; p < cfg.projections.size(); ++p) {
    const int64_t H = cfg.projections[p].grid0, W = cfg.projections[p].grid1;
    std::vector<int32_t> cells(scan.cells.begin() + int64_t(p) * N, scan.cells.begin() + int64_t(p + 1) * N);
    Tensor idx = Tensor::from_vector(cells, {1, N}, dev);
    ops::ScatterPlan plan = ops::scatter_plan(idx, H * W);
    const kernels::ScatterPlanView v{plan.order.data<int32_t>(), plan.offsets.data<int32_t>(), 1, N, H * W};
    const kernels::SpatialMixShape sh{1, C, N, H, W};
    for (bool half : {false, true}) {
      SCOPED_TRACE(testing::Message() << "projection " << p << (half ? ", fp16" : ", fp32"));
      const DType dt = half ? DType::F16 : DType::F32;
      Tensor x = randn({1, N, C}, g).to(dev).to(dt);
      Tensor part = Tensor::empty({kernels::cuda::spatial_mix_last_part_floats(sh)}, DType::F32, dev);
      auto run = [&](unsigned pair) {
        Tensor y = Tensor::empty({1, N, C}, dt, dev), grid = Tensor::empty({H * W * C}, dt, dev),
               filtered = Tensor::empty({H * W * C}, dt, dev);
        const unsigned stages = kernels::cuda::kScatterStage | pair | kernels::cuda::kGatherStage;
        if (half)
          kernels::cuda::spatial_mix_last_fwd_f16(x.data_ptr(), idx.data<int32_t>(), v, weight.data<float>(),
                                                  scale.data<float>(), shift.data<float>(), w1.data<float>(),
                                                  b1.data<float>(), w2.data<float>(), b2.data<float>(), y.data_ptr(),
                                                  grid.data_ptr(), filtered.data_ptr(), part.data<float>(), sh,
                                                  kernels::cuda::current_stream(), stages);
        else
          kernels::cuda::spatial_mix_last_fwd(x.data<float>(), idx.data<int32_t>(), v, weight.data<float>(),
                                              scale.data<float>(), shift.data<float>(), w1.data<float>(),
                                              b1.data<float>(), w2.data<float>(), b2.data<float>(), y.data<float>(),
                                              grid.data<float>(), filtered.data<float>(), part.data<float>(), sh,
                                              kernels::cuda::current_stream(), stages);
        return y.to(DType::F32).to(Device::CPU);
      };
      const Tensor tiled = run(kernels::cuda::kPairStage), sliding = run(kernels::cuda::kPairSlidingStage);
      EXPECT_TRUE(test::bitwise_equal(tiled, sliding)) << "relative L2 " << test::rel_l2(tiled, sliding);
    }
  }
#endif
}

// ops::spatial_channel_mix (the fp16 trunk's spatial mix with its gather folded into the
// channel-mix kernel) against the two ops it replaces: the same bits, on the real cells of every
// projection of scan 00/000000, and on a batch of two with a point count that is no whole number
// of the kernel's 128-point blocks. C = 48 (no one-kernel channel mix) takes the two ops.
TEST(SpatialMixCuda, SpatialChannelMixIsTheTwoOpsBitForBit) {
  if (kernels::cuda::device_count() == 0) GTEST_SKIP() << "no CUDA device";
  NoGradGuard ng;
  const model::PreprocessConfig cfg = model::PreprocessConfig::semantickitti();
  const model::PreparedScan scan = kitti00(cfg);
  const Device dev = Device::CUDA;
  const auto last = ops::TokenLayout::ChannelsLast;
  Generator g(22);
  auto check = [&](const Tensor& idx, int64_t H, int64_t W, int64_t C, bool folds) {
    const int64_t B = idx.size(0), N = idx.size(1);
    auto half = [&](const Tensor& t) { return t.to(dev).to(DType::F16); };
    Tensor x = half(randn({B, N, C}, g)), weight = rand_uniform({B, N}, 0.0, 1.0, g).to(dev);
    Tensor scale = randn({C}, g).to(dev), shift = randn({C}, g).to(dev);
    Tensor dw1 = ops::scale(randn({C, 1, 3, 3}, g), 1.0 / 3).to(dev), db1 = randn({C}, g).to(dev);
    Tensor dw2 = ops::scale(randn({C, 1, 3, 3}, g), 1.0 / 3).to(dev), db2 = randn({C}, g).to(dev);
    Tensor w1 = half(ops::scale(randn({C, C}, g), 1 / std::sqrt(double(C)))), b1 = half(ops::scale(randn({C}, g), 0.1));
    Tensor w2 = half(ops::scale(randn({C, C}, g), 1 / std::sqrt(double(C)))), b2 = half(ops::scale(randn({C}, g), 0.1));
    ASSERT_EQ(ops::spatial_channel_mix_folds(x, w1, b1, w2, b2, last), folds);
    const ops::ScatterPlan plan = ops::scatter_plan(idx.to(dev), H * W);
    const Tensor one = ops::spatial_channel_mix(x, plan, weight, scale, shift, dw1, db1, dw2, db2, H, W, w1, b1, w2,
                                                b2, last);
    const Tensor two = ops::channel_mlp(ops::spatial_mix(x, plan, weight, scale, shift, dw1, db1, dw2, db2, H, W, last),
                                        w1, b1, w2, b2, last);
    const Tensor a = one.to(DType::F32).to(Device::CPU), b = two.to(DType::F32).to(Device::CPU);
    EXPECT_TRUE(test::bitwise_equal(a, b)) << "relative L2 " << test::rel_l2(a, b);
  };
  const int64_t N = scan.size();
  for (size_t p = 0; p < cfg.projections.size(); ++p) {
    SCOPED_TRACE(testing::Message() << "projection " << p);
    std::vector<int32_t> cells(scan.cells.begin() + int64_t(p) * N, scan.cells.begin() + int64_t(p + 1) * N);
    check(Tensor::from_vector(cells, {1, N}), cfg.projections[p].grid0, cfg.projections[p].grid1, 256, true);
  }
  std::vector<int32_t> cells(2 * 333);
  for (auto& v : cells) v = static_cast<int32_t>(g.next_u64() % (17 * 23));
  const Tensor idx = Tensor::from_vector(cells, {2, 333});
  {
    SCOPED_TRACE("a batch of two, 17 x 23 cells");
    check(idx, 17, 23, 256, true);
  }
  {
    SCOPED_TRACE("C = 48");
    check(idx, 17, 23, 48, false);
  }
}

}  // namespace
}  // namespace waffle
