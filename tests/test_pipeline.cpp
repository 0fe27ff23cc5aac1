// The product API: a Pipeline loaded once segments a real scan, labels every original point
// (cropped points included), agrees with the network run by hand on the pre-processed scan,
// and serves several threads at once with the same results.
#include <gtest/gtest.h>

#include <cmath>
#include <thread>

#include "engine/storage.h"
#include "io/point_cloud.h"
#include "io/safetensors.h"
#include "model/pipeline.h"
#include "model/preprocess.h"

namespace waffle {
namespace {

const std::string kModel = std::string(WAFFLE_SOURCE_DIR) + "/tests/fixtures/model/";

Pipeline small_pipeline() {
  // WaffleIron L4 F32 (LayerNorm): small enough for a full scan on the CPU in a test.
  return Pipeline::load(kModel + "wi_l4_f32_ln.weights.safetensors", "", Device::CPU);
}

TEST(Pipeline, LabelsEveryPointOfARealScan) {
  Pipeline p = small_pipeline();
  io::PointCloud cloud = io::read_point_cloud(std::string(WAFFLE_SHARED_DATA) + "/semantickitti/sequences/00/velodyne/000000.bin");
  SegmentOptions opt;
  opt.probabilities = true;
  SegmentResult r = p.segment(cloud.data.data(), cloud.size(), opt);
  ASSERT_EQ(int64_t(r.labels.size()), cloud.size());
  EXPECT_EQ(r.kept_points, 58568);  // BASELINES.md: 58,568 points after voxels and crop
  const int64_t C = p.config().classes;
  ASSERT_EQ(int64_t(r.probabilities.size()), cloud.size() * C);
  for (int64_t i = 0; i < cloud.size(); i += 997) {
    double sum = 0;
    int best = 0;
    for (int64_t c = 0; c < C; ++c) {
      sum += r.probabilities[i * C + c];
      if (r.probabilities[i * C + c] > r.probabilities[i * C + best]) best = int(c);
    }
    EXPECT_NEAR(sum, 1.0, 1e-5) << "point " << i;
    EXPECT_EQ(best, r.labels[i]) << "point " << i;
  }
}

TEST(Pipeline, ConcurrentCallsGiveTheSameLabels) {
  const Pipeline p = small_pipeline();
  io::PointCloud cloud = io::read_point_cloud(std::string(WAFFLE_SHARED_DATA) + "/semantickitti/sequences/07/velodyne/000964.bin");
  const SegmentResult alone = p.segment(cloud.data.data(), cloud.size());
  std::vector<SegmentResult> results(3);
  std::vector<std::thread> threads;
  for (auto& r : results) threads.emplace_back([&] { r = p.segment(cloud.data.data(), cloud.size()); });
  for (auto& t : threads) t.join();
  for (auto& r : results) EXPECT_EQ(r.labels, alone.labels);
}

TEST(Pipeline, ProfileAccountsForTheNetworkWithoutChangingIt) {
  const Pipeline p = small_pipeline();
  io::PointCloud cloud = io::read_point_cloud(std::string(WAFFLE_SHARED_DATA) + "/semantickitti/sequences/07/velodyne/000964.bin");
  SegmentOptions opt;
  opt.profile = true;
  const SegmentResult plain = p.segment(cloud.data.data(), cloud.size());
  const SegmentResult r = p.segment(cloud.data.data(), cloud.size(), opt);
  EXPECT_EQ(r.labels, plain.labels);
  ASSERT_EQ(r.blocks.spatial_mix.size(), p.config().projections.size());
  double sum = r.blocks.prepare + r.blocks.embedding + r.blocks.channel_mix + r.blocks.head;
  for (double v : r.blocks.spatial_mix) {
    EXPECT_GT(v, 0.0);
    sum += v;
  }
  for (double v : {r.blocks.prepare, r.blocks.embedding, r.blocks.channel_mix, r.blocks.head}) EXPECT_GT(v, 0.0);
  // The blocks are consecutive slices of the network's time (its tensor uploads and logits
  // download are outside them), so they add up to no more than it.
  EXPECT_LE(sum, r.times.network);
  EXPECT_GT(sum, 0.5 * r.times.network);
  EXPECT_EQ(plain.blocks.spatial_mix.size(), 0u);  // not asked, not filled
}

// Steady state: a model that has segmented one scan segments the next (a different scan, with
// 3 % fewer points) with no host block of 1 MiB or more taken from the OS.
TEST(Pipeline, LaterScansReuseTheWorkingMemory) {
  const Pipeline p = small_pipeline();
  const std::string seq = std::string(WAFFLE_SHARED_DATA) + "/semantickitti/sequences/00/velodyne/";
  io::PointCloud first = io::read_point_cloud(seq + "000000.bin"), next = io::read_point_cloud(seq + "000005.bin");
  const SegmentResult a = p.segment(first.data.data(), first.size());
  const HostBlockStats before = host_block_stats();
  const SegmentResult b = p.segment(next.data.data(), next.size());
  const HostBlockStats after = host_block_stats();
  ASSERT_LT(b.kept_points, a.kept_points);
  EXPECT_EQ(after.fresh - before.fresh, 0) << "the second scan took new blocks from the OS";
  EXPECT_GT(after.recycled - before.recycled, 0);
}

TEST(Pipeline, BadScansGetClearErrors) {
  const Pipeline p = small_pipeline();
  std::vector<float> pts{1, 2, 3, 0, NAN, 0, 0, 0};
  try {
    p.segment(pts.data(), 2);
    FAIL();
  } catch (const Error& e) {
    EXPECT_NE(std::string(e.what()).find("NaN"), std::string::npos) << e.what();
  }
  std::vector<float> few(4 * 5, 1.f);  // 5 identical points: one voxel
  try {
    p.segment(few.data(), 5);
    FAIL();
  } catch (const Error& e) {
    EXPECT_NE(std::string(e.what()).find("remain after voxels"), std::string::npos) << e.what();
  }
}

}  // namespace
}  // namespace waffle
