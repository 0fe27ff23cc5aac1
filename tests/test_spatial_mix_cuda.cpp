// The CUDA channels-last spatial mix (kernels/cuda/spatial_mix_last.cu) on real cells.
#include <gtest/gtest.h>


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

// The channels-last spatial mix on the real cells of every projection of scan 00/000000
// (crowded cells of up to 693 points cut by many scatter chunks, tiles at the planes' edges)
// against the CPU op in fp32, and two CUDA runs bit for bit. The registry's spatial_mix_last
// cases cover the small and odd shapes on random cells.
TEST(SpatialMixCuda, MatchesTheCpuOnRealCells) {
  if (kernels::cuda::device_count() == 0) GTEST_SKIP() << "no CUDA device";
  NoGradGuard ng;
  const model::PreprocessConfig cfg = model::PreprocessConfig::semantickitti();
  const model::PreparedScan scan = kitti00(cfg);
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
// The gather folded into the pair (kPairGatherVariant) against the two passes: the same values
// rounded the same way, so y bit for bit, on every projection's real cells (crowded cells shared
// by a block's warps, tiles at the planes' edges), fp32 and fp16, at the model's width and at
// small and odd ones. (Until a GPU run keeps one of the two.)
TEST(SpatialMixCuda, PairWithTheGatherFoldedInIsTheTwoPassesBitForBit) {
  if (kernels::cuda::device_count() == 0) GTEST_SKIP() << "no CUDA device";
  namespace kc = kernels::cuda;
  NoGradGuard ng;
  const model::PreprocessConfig cfg = model::PreprocessConfig::semantickitti(true);
  const model::PreparedScan scan = kitti00(cfg);
  const int64_t N = scan.size();
  const Device dev = Device::CUDA;
  Generator g(29);
  for (auto [C, f16] : {std::pair<int64_t, bool>{256, false}, {256, true}, {40, true}, {12, false}})
    for (size_t p = 0; p < cfg.projections.size(); ++p) {
      SCOPED_TRACE(testing::Message() << "projection " << p << ", C " << C << (f16 ? ", fp16" : ", fp32"));
      const int64_t H = cfg.projections[p].grid0, W = cfg.projections[p].grid1;
      std::vector<int32_t> cells(scan.cells.begin() + int64_t(p) * N, scan.cells.begin() + int64_t(p + 1) * N);
      const Tensor idx = Tensor::from_vector(cells, {1, N}, dev);
      const ops::ScatterPlan plan = ops::scatter_plan(idx, H * W);
      const DType dt = f16 ? DType::F16 : DType::F32;
      const Tensor x = randn({1, N, C}, g).to(dt).to(dev), weight = rand_uniform({1, N}, 0.0, 1.0, g).to(dev);
      const Tensor scale = randn({C}, g).to(dev), shift = randn({C}, g).to(dev);
      const Tensor w1 = randn({C * 9}, g).to(dev), b1 = randn({C}, g).to(dev), w2 = randn({C * 9}, g).to(dev),
                   b2 = randn({C}, g).to(dev);
      const kernels::SpatialMixShape sh{1, C, N, H, W};
      Tensor part = Tensor::empty({kc::spatial_mix_last_part_floats(sh)}, DType::F32, dev);
      const kernels::ScatterPlanView v{plan.order.data<int32_t>(), plan.offsets.data<int32_t>(), 1, N, H * W};
      auto run = [&](unsigned variant) {
        Tensor y = Tensor::empty({1, N, C}, dt, dev), grid = Tensor::empty({H * W * C}, dt, dev),
               filtered = Tensor::empty({H * W * C}, dt, dev);
        const unsigned stages = kc::kAllSpatialStages | variant;
        if (f16)
          kc::spatial_mix_last_fwd_f16(x.data_ptr(), idx.data<int32_t>(), v, weight.data<float>(), scale.data<float>(),
                                       shift.data<float>(), w1.data<float>(), b1.data<float>(), w2.data<float>(),
                                       b2.data<float>(), y.data_ptr(), grid.data_ptr(), filtered.data_ptr(),
                                       part.data<float>(), sh, kc::current_stream(), stages);
        else
          kc::spatial_mix_last_fwd(x.data<float>(), idx.data<int32_t>(), v, weight.data<float>(), scale.data<float>(),
                                   shift.data<float>(), w1.data<float>(), b1.data<float>(), w2.data<float>(),
                                   b2.data<float>(), y.data<float>(), grid.data<float>(), filtered.data<float>(),
                                   part.data<float>(), sh, kc::current_stream(), stages);
        return y.to(DType::F32).to(Device::CPU);
      };
      const Tensor two = run(0), folded = run(kc::kPairGatherVariant);
      EXPECT_TRUE(test::bitwise_equal(folded, two));
      EXPECT_FALSE(test::bitwise_equal(two, x.to(DType::F32).to(Device::CPU))) << "the mix added nothing";
    }
}
#endif

}  // namespace
}  // namespace waffle
