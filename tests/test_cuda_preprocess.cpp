// The scan pre-processed on the GPU (model::preprocess_scan_cuda) against the host's
// preprocess_scan on every real scan: the same voxels, kept points, rows, features, box and
// plane cells bit for bit, and range-image cells that differ only where a point lies within a
// rounding of a cell's edge (the GPU computes yaw and pitch in double, the host with libm's
// float atan2f / asinf: kernels/scan_prep.h). Bad scans get the host's errors.
#include <gtest/gtest.h>

#include <algorithm>
#include <cmath>
#include <cstdio>

#include "io/point_cloud.h"
#include "kernels/device.h"
#include "kernels/knn.h"
#include "model/preprocess.h"
#include "tests/test_util.h"

namespace waffle {
namespace {

const std::string kData = std::string(WAFFLE_SHARED_DATA) + "/";

bool have_cuda() { return kernels::cuda::device_count() > 0; }

model::PreprocessOptions host_options() {
  model::PreprocessOptions po;
  po.upsample = false;
  po.neighbors = false;
  return po;
}

// A range cell the GPU put elsewhere than the host is allowed only next door, across an edge
// that the point's exact (double) image coordinate lies within 1e-3 cells of: the float
// computation's rounding (a few ulps of yaw and pitch, ~1e-4 cells at a 1024-wide image).
bool near_range_edge(const float* p, const kernels::ProjectionRule& r, int32_t host_cell, int32_t gpu_cell) {
  const double x = p[0], y = p[1], z = p[2];
  const double depth = std::sqrt(x * x + y * y + z * z);
  const double u = 0.5 * (-std::atan2(y, x) / M_PI + 1.0) * r.width;
  const double v = (1.0 - ((depth > 0 ? std::asin(z / depth) : 0.0) + r.adown) / r.fov) * r.height;
  const int uh = host_cell % r.width, vh = host_cell / r.width, ug = gpu_cell % r.width, vg = gpu_cell / r.width;
  auto edge_ok = [](int a, int b, double exact) {
    return a == b || (std::abs(a - b) == 1 && std::fabs(exact - std::max(a, b)) < 1e-3);
  };
  return edge_ok(uh, ug, u) && edge_ok(vh, vg, v);
}

void expect_device_scan_is_the_hosts(const float* pts, int64_t n, const model::PreprocessConfig& cfg,
                                     const std::string& what, int64_t* range_moved = nullptr) {
  const model::PreparedScan h = model::preprocess_scan(pts, n, cfg, host_options());
  const model::DeviceScan d = model::preprocess_scan_cuda(pts, n, cfg);
  EXPECT_EQ(d.n_original, n) << what;
  EXPECT_EQ(d.n_voxels, h.n_voxels) << what;
  ASSERT_EQ(d.size(), h.size()) << what;
  const std::vector<int32_t> kept = d.kept.to_vector<int32_t>();
  EXPECT_TRUE(std::equal(kept.begin(), kept.end(), h.kept.begin(), h.kept.end())) << what << ": kept points";
  EXPECT_EQ(d.xyz.to_vector<float>(), h.xyz) << what << ": xyz";
  EXPECT_EQ(d.features.to_vector<float>(), h.features) << what << ": features";
  EXPECT_EQ(d.queries.to_vector<float>(), model::scan_xyz(pts, n)) << what << ": queries";
  float box[6];
  kernels::points_bounds(h.xyz.data(), h.size(), box);
  for (int a = 0; a < 6; ++a) EXPECT_EQ(d.box[a], box[a]) << what << ": box " << a;
  const std::vector<int32_t> cells = d.cells.to_vector<int32_t>();
  ASSERT_EQ(cells.size(), h.cells.size()) << what;
  const int64_t N = h.size();
  int64_t moved = 0;
  for (size_t p = 0; p < cfg.projections.size(); ++p) {
    const kernels::ProjectionRule rule = model::projection_rule(cfg.projections[p], cfg.box_lo, cfg.box_hi);
    for (int64_t i = 0; i < N; ++i) {
      const int32_t hc = h.cells[size_t(p * N + i)], gc = cells[size_t(p * N + i)];
      if (hc == gc) continue;
      ASSERT_FALSE(rule.plane) << what << ": projection " << p << ", point " << i << ": cell " << gc << " against "
                               << hc;
      ASSERT_TRUE(near_range_edge(h.xyz.data() + 3 * i, rule, hc, gc))
          << what << ": range cell of point " << i << " is " << gc << " against the host's " << hc;
      ++moved;
    }
  }
  if (range_moved) *range_moved += moved;
}

TEST(CudaPreprocess, DeviceScanIsTheHostsOnEveryRealScan) {
  if (!have_cuda()) GTEST_SKIP() << "no CUDA device";
  int64_t moved = 0, points = 0;
  for (auto [cfg, name] : {std::pair{model::PreprocessConfig::semantickitti(true), "kitti"},
                           {model::PreprocessConfig::nuscenes(true), "nuscenes"}})
    for (const std::string& rel : test::real_scans()) {
      const io::PointCloud c = io::read_point_cloud(kData + rel);
      expect_device_scan_is_the_hosts(c.data.data(), c.size(), cfg, rel + " (" + name + " config)", &moved);
      points += c.size();
    }
  std::printf("range-image cells moved across an edge: %lld of %lld points\n", (long long)moved, (long long)points);
}

// Every point kept (voxel size 0) and a voxel too fine for the GPU's packed keys (the host's
// general sort): both come out as the host's.
TEST(CudaPreprocess, VoxelFallbacksAreTheHosts) {
  if (!have_cuda()) GTEST_SKIP() << "no CUDA device";
  const io::PointCloud c = io::read_point_cloud(kData + "semantickitti/sequences/00/velodyne/000000.bin");
  model::PreprocessConfig cfg = model::PreprocessConfig::semantickitti(true);
  cfg.voxel_size = 0;
  expect_device_scan_is_the_hosts(c.data.data(), c.size(), cfg, "voxel 0");
  cfg.voxel_size = 1e-6;
  expect_device_scan_is_the_hosts(c.data.data(), 5000, cfg, "voxel 1e-6");
}

TEST(CudaPreprocess, BadScansGetTheHostsErrors) {
  if (!have_cuda()) GTEST_SKIP() << "no CUDA device";
  const io::PointCloud c = io::read_point_cloud(kData + "semantickitti/sequences/00/velodyne/000001.bin");
  const model::PreprocessConfig cfg = model::PreprocessConfig::semantickitti(true);
  std::vector<float> pts = c.data;
  pts[4 * 1234 + 3] = NAN;  // an intensity
  pts[4 * 5678 + 1] = INFINITY;
  const int64_t n = c.size();
  const std::string gpu = test::error_of([&] { model::preprocess_scan_cuda(pts.data(), n, cfg); });
  EXPECT_NE(gpu.find("point 1234 has a NaN or Inf value"), std::string::npos) << gpu;
  EXPECT_EQ(gpu, test::error_of([&] { model::preprocess_scan(pts.data(), n, cfg); }));
  pts = c.data;
  for (int64_t i = 0; i < n; ++i) pts[size_t(4 * i)] += 1000;  // every point 1 km ahead
  const std::string far = test::error_of([&] { model::preprocess_scan_cuda(pts.data(), n, cfg); });
  EXPECT_NE(far.find("no point of the scan lies inside the crop box"), std::string::npos) << far;
  EXPECT_EQ(far, test::error_of([&] { model::preprocess_scan(pts.data(), n, cfg); }));
}

}  // namespace
}  // namespace waffle
