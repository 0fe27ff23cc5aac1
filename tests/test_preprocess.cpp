// Pre-processing (model/preprocess.h) against the numpy reference: every real scan listed in
// tests/fixtures/preprocess/reference.tsv (tools/reference/preprocess_ref.py) must give the
// same point, voxel and kept counts, the same FNV-1a hashes of the kept indices and of every
// projection's cells, and the same up-sampling distance sum (relative 1e-9). Then features,
// kNN rows, random voxelization, the training crop, batching and the Tensor wrappers.
#include <gtest/gtest.h>

#include <algorithm>
#include <array>
#include <cmath>
#include <tuple>
#include <cstdio>
#include <fstream>
#include <map>
#include <set>
#include <sstream>
#include <string>
#include <vector>

#include "engine/error.h"
#include "engine/random.h"
#include "io/point_cloud.h"
#include "kernels/device.h"
#include "model/preprocess.h"

namespace {

using waffle::model::PreparedScan;
using waffle::model::PreprocessConfig;

struct RefRow {
  std::string scan, format, dataset;
  int64_t points = 0, voxels = 0, kept = 0;
  std::string hash_kept, hash_cell[4];
  double up_dist_sum = 0;
};

std::vector<RefRow> reference_rows() {
  const std::string path =
      std::string(WAFFLE_SOURCE_DIR) + "/tests/fixtures/preprocess/reference.tsv";
  std::ifstream f(path);
  EXPECT_TRUE(f.good()) << "cannot open " << path;
  std::vector<RefRow> rows;
  std::string line;
  std::getline(f, line);  // header
  while (std::getline(f, line)) {
    if (line.empty()) continue;
    std::istringstream is(line);
    RefRow r;
    is >> r.scan >> r.format >> r.dataset >> r.points >> r.voxels >> r.kept >> r.hash_kept >>
        r.hash_cell[0] >> r.hash_cell[1] >> r.hash_cell[2] >> r.hash_cell[3] >> r.up_dist_sum;
    EXPECT_FALSE(is.fail()) << "bad line: " << line;
    rows.push_back(r);
  }
  return rows;
}

// FNV-1a 64 over the int32 little-endian bytes (notes/preprocess_numerics.md).
template <class T>
std::string fnv1a_int32(const T* v, size_t n) {
  uint64_t h = 0xcbf29ce484222325ull;
  for (size_t i = 0; i < n; ++i) {
    const uint32_t x = uint32_t(int32_t(v[i]));
    for (int b = 0; b < 4; ++b) {
      h ^= (x >> (8 * b)) & 0xffu;
      h *= 0x100000001b3ull;
    }
  }
  char buf[17];
  std::snprintf(buf, sizeof(buf), "%016llx", static_cast<unsigned long long>(h));
  return buf;
}

PreprocessConfig config_for(const std::string& dataset) {
  return dataset == "nuscenes" ? PreprocessConfig::nuscenes() : PreprocessConfig::semantickitti();
}

waffle::io::PointCloud read(const RefRow& r) {
  waffle::io::ReadOptions o;
  o.format = waffle::io::parse_point_format(r.format);
  return waffle::io::read_point_cloud(std::string(WAFFLE_SHARED_DATA) + "/" + r.scan, o);
}

TEST(Preprocess, MatchesReferenceOnEveryRealScan) {
  const std::vector<RefRow> rows = reference_rows();
  ASSERT_GE(rows.size(), 24u);
  for (const RefRow& r : rows) {
    SCOPED_TRACE(r.scan);
    const waffle::io::PointCloud c = read(r);
    const PreprocessConfig cfg = config_for(r.dataset);
    ASSERT_EQ(cfg.projections.size(), 4u);
    const PreparedScan s = waffle::model::preprocess_scan(c.data.data(), c.size(), cfg);
    EXPECT_EQ(c.size(), r.points);
    EXPECT_EQ(s.n_voxels, r.voxels);
    EXPECT_EQ(s.size(), r.kept);
    EXPECT_EQ(fnv1a_int32(s.kept.data(), s.kept.size()), r.hash_kept);
    for (int p = 0; p < 4; ++p)
      EXPECT_EQ(fnv1a_int32(s.cells.data() + size_t(p) * size_t(s.size()), size_t(s.size())),
                r.hash_cell[p])
          << "projection " << p << " (" << cfg.projections[size_t(p)].describe() << ")";
    const std::vector<float> orig = c.xyz();
    const double up = waffle::model::nearest_distance_sum(s.xyz.data(), orig.data(), c.size(),
                                                          s.upsample);
    EXPECT_NEAR(up, r.up_dist_sum, 1e-9 * r.up_dist_sum);
    // The scan's own points map to themselves (distance 0) when kept.
    for (int64_t i = 0; i < s.size(); i += 97)
      EXPECT_EQ(s.upsample[size_t(s.kept[size_t(i)])], i);
  }
}

TEST(Preprocess, FeaturesAndNeighbourRows) {
  const RefRow r = reference_rows()[7];  // semantickitti_tiny, 50 points
  ASSERT_NE(r.scan.find("tiny"), std::string::npos);
  const waffle::io::PointCloud c = read(r);
  const PreparedScan s = waffle::model::preprocess_scan(c.data.data(), c.size(),
                                                        PreprocessConfig::semantickitti());
  const int64_t n = s.size();
  ASSERT_EQ(s.features.size(), size_t(5 * n));
  for (int64_t i = 0; i < n; ++i) {
    const float* p = c.row(s.kept[size_t(i)]);
    EXPECT_EQ(s.features[size_t(i)], p[3]);  // intensity first
    for (int a = 0; a < 3; ++a) EXPECT_EQ(s.features[size_t((1 + a) * n + i)], p[a]);
    const double rad = std::sqrt(double(p[0]) * p[0] + double(p[1]) * p[1] + double(p[2]) * p[2]);
    EXPECT_NEAR(s.features[size_t(4 * n + i)], rad, 1e-6 * rad);
    for (int a = 0; a < 3; ++a) EXPECT_EQ(s.xyz[size_t(3 * i + a)], p[a]);
  }
  // Neighbour rows: self, then the 16 nearest others by brute force (distances compared).
  ASSERT_EQ(s.neighbors.size(), size_t(17 * n));
  for (int64_t i = 0; i < n; ++i) {
    EXPECT_EQ(s.neighbors[size_t(i)], i);
    std::vector<double> all, got;
    for (int64_t j = 0; j < n; ++j)
      if (j != i) {
        double d = 0;
        for (int a = 0; a < 3; ++a) d += std::pow(double(s.xyz[size_t(3 * i + a)]) - s.xyz[size_t(3 * j + a)], 2);
        all.push_back(d);
      }
    std::sort(all.begin(), all.end());
    std::set<int32_t> seen;
    for (int k = 1; k <= 16; ++k) {
      const int32_t j = s.neighbors[size_t(k * n + i)];
      EXPECT_NE(j, i);
      EXPECT_TRUE(seen.insert(j).second) << "neighbour repeated";
      double d = 0;
      for (int a = 0; a < 3; ++a) d += std::pow(double(s.xyz[size_t(3 * i + a)]) - s.xyz[size_t(3 * j + a)], 2);
      got.push_back(d);
    }
    for (int k = 0; k < 16; ++k) EXPECT_NEAR(got[size_t(k)], all[size_t(k)], 1e-5 * all[size_t(k)] + 1e-9);
  }
}

TEST(Preprocess, TinyCloudRepeatsSelf) {
  const float xyz[9] = {0, 0, 0, 1, 0, 0, 0, 2, 0};
  const auto g = waffle::model::knn_graph(xyz, 3, 4);
  ASSERT_EQ(g.size(), 15u);
  for (int i = 0; i < 3; ++i) {
    EXPECT_EQ(g[size_t(i)], i);
    for (int r = 3; r <= 4; ++r) EXPECT_EQ(g[size_t(r * 3 + i)], i);  // padding rows
  }
  EXPECT_EQ(g[size_t(1 * 3 + 0)], 1);  // point 0's nearest other is point 1
  EXPECT_EQ(g[size_t(2 * 3 + 0)], 2);
}

TEST(Preprocess, RandomVoxelizationKeepsTheSameVoxels) {
  const RefRow r = reference_rows()[0];
  const waffle::io::PointCloud c = read(r);
  const auto det = waffle::model::voxelize(c.data.data(), c.size(), 4, 0.1);
  const auto a = waffle::model::voxelize_random(c.data.data(), c.size(), 4, 0.1, uint64_t(7));
  const auto b = waffle::model::voxelize_random(c.data.data(), c.size(), 4, 0.1, uint64_t(7));
  waffle::Generator gen(8);
  const auto other = waffle::model::voxelize_random(c.data.data(), c.size(), 4, 0.1, gen);
  ASSERT_EQ(a.size(), det.size());
  EXPECT_EQ(a, b) << "same seed, same result";
  EXPECT_NE(a, other) << "another seed picks other points";
  EXPECT_NE(a, det);
  // Voxel j is the same voxel in all three (same min, same quantization).
  float mn[3] = {c.row(0)[0], c.row(0)[1], c.row(0)[2]};
  for (int64_t i = 0; i < c.size(); ++i)
    for (int k = 0; k < 3; ++k) mn[k] = std::min(mn[k], c.row(i)[k]);
  auto key = [&](int64_t i) {
    std::array<int64_t, 3> q;
    for (int k = 0; k < 3; ++k) q[size_t(k)] = int64_t((c.row(i)[k] - mn[k]) / 0.1f);
    return q;
  };
  size_t differ = 0;
  for (size_t j = 0; j < det.size(); ++j) {
    ASSERT_EQ(key(a[j]), key(det[j]));
    ASSERT_EQ(key(other[j]), key(det[j]));
    differ += a[j] != det[j];
  }
  EXPECT_GT(differ, det.size() / 10) << "random choice within voxels";
  EXPECT_EQ(det.size(), size_t(r.voxels));
}

// The first point of each voxel in key order, by a std::map: the voxel choice's definition.
std::vector<int64_t> first_per_voxel(const std::vector<float>& pts, float voxel) {
  const int64_t n = int64_t(pts.size() / 4);
  float mn[3] = {pts[0], pts[1], pts[2]};
  for (int64_t i = 0; i < n; ++i)
    for (int k = 0; k < 3; ++k) mn[k] = std::min(mn[k], pts[size_t(4 * i + k)]);
  std::map<std::array<int64_t, 3>, int64_t> first;
  for (int64_t i = 0; i < n; ++i) {
    std::array<int64_t, 3> q;
    for (int k = 0; k < 3; ++k) q[size_t(k)] = int64_t((pts[size_t(4 * i + k)] - mn[k]) / voxel);
    first.emplace(q, i);  // keeps the first
  }
  std::vector<int64_t> out;
  for (auto& [q, i] : first) out.push_back(i);
  return out;
}

// Both sorts of the voxel choice: the radix sort of packed keys (scans under 2^21 voxels wide)
// and the comparison sort (a point moved 400 km out makes the scan 4e6 voxels wide).
TEST(Preprocess, VoxelChoiceIsTheFirstPointPerVoxelInKeyOrder) {
  const waffle::io::PointCloud c = read(reference_rows()[0]);
  std::vector<float> pts = c.data;
  EXPECT_EQ(waffle::model::voxelize(pts.data(), c.size(), 4, 0.1), first_per_voxel(pts, 0.1f));
  pts[4 * 1000] = 4e5f;
  const auto wide = waffle::model::voxelize(pts.data(), c.size(), 4, 0.1);
  EXPECT_EQ(wide, first_per_voxel(pts, 0.1f));
  EXPECT_EQ(wide.back(), 1000) << "the far point is the last voxel in key order";
}

TEST(Preprocess, TrainingCropKeepsTheNearestPoints) {
  const RefRow r = reference_rows()[0];
  const waffle::io::PointCloud c = read(r);
  const PreparedScan s = waffle::model::preprocess_scan(c.data.data(), c.size(),
                                                        PreprocessConfig::semantickitti());
  int64_t center = -2;
  const auto keep = waffle::model::training_crop(s.xyz.data(), s.size(), 3, 20000, 3, &center);
  ASSERT_EQ(keep.size(), 20000u);
  ASSERT_GE(center, 0);
  auto d2 = [&](int64_t i) {
    double d = 0;
    for (int a = 0; a < 3; ++a) d += std::pow(double(s.xyz[size_t(3 * i + a)]) - s.xyz[size_t(3 * center + a)], 2);
    return d;
  };
  std::vector<char> in(size_t(s.size()), 0);
  double worst_in = 0;
  for (size_t i = 0; i < keep.size(); ++i) {
    in[size_t(keep[i])] = 1;
    worst_in = std::max(worst_in, d2(keep[i]));
    if (i > 0) {
      EXPECT_LE(d2(keep[i - 1]), d2(keep[i]) * (1 + 1e-6) + 1e-9);  // nearest first
    }
  }
  EXPECT_EQ(keep[0], center);
  double best_out = 1e30;
  for (int64_t i = 0; i < s.size(); ++i)
    if (!in[size_t(i)]) best_out = std::min(best_out, d2(i));
  EXPECT_LE(worst_in, best_out * (1 + 1e-6));
  // Small clouds are kept whole; the pipeline option crops after the FOV crop.
  EXPECT_EQ(waffle::model::training_crop(s.xyz.data(), 10, 3, 20000, 1).size(), 10u);
  waffle::model::PreprocessOptions o;
  o.max_points = 20000;
  o.random_voxel = true;
  o.seed = 11;
  o.upsample = false;
  const PreparedScan t = waffle::model::preprocess_scan(c.data.data(), c.size(),
                                                        PreprocessConfig::semantickitti(), o);
  EXPECT_EQ(t.size(), 20000);
  EXPECT_TRUE(t.upsample.empty());
  EXPECT_EQ(t.neighbors.size(), size_t(17 * 20000));
}

TEST(Preprocess, RangeCellsFollowTheImageNotTheGrid) {
  // Points away from cell borders (checked in double from SPEC 2.4): ahead, behind-left, right.
  const float xyz[9] = {10, 0.37f, 0.41f, -5, 5.3f, 1, 3, -4, -2.2f};
  for (auto [h, w, up, down] : {std::tuple{32, 1024, 10.0, -30.0}, std::tuple{64, 2048, 3.0, -25.0}}) {
    const auto proj = waffle::model::Projection::range(64, 2048, h, w, up, down);
    int32_t cells[3];
    waffle::model::projection_cells(xyz, 3, 3, proj, {-50, -50, -3}, {50, 50, 2}, cells);
    for (int i = 0; i < 3; ++i) {
      const double x = xyz[3 * i], y = xyz[3 * i + 1], z = xyz[3 * i + 2];
      const double depth = std::sqrt(x * x + y * y + z * z);
      const double fov = (std::fabs(up) + std::fabs(down)) * M_PI / 180;
      const int u = int(std::floor(0.5 * (-std::atan2(y, x) / M_PI + 1) * w));
      const int v = int(std::floor((1 - (std::asin(z / depth) + std::fabs(down) * M_PI / 180) / fov) * h));
      EXPECT_EQ(cells[i], std::clamp(v, 0, h - 1) * w + std::clamp(u, 0, w - 1)) << i;
    }
  }
}

TEST(Preprocess, CollatePadsPerSpec) {
  const auto rows = reference_rows();
  const waffle::io::PointCloud a = read(rows[7]);   // kitti tiny: 47 kept
  const waffle::io::PointCloud b = read(rows[22]);  // nuscenes tiny: 33 kept
  ASSERT_NE(rows[22].scan.find("nuscenes_tiny"), std::string::npos);
  const PreprocessConfig cfg = PreprocessConfig::semantickitti();
  const PreparedScan sa = waffle::model::preprocess_scan(a.data.data(), a.size(), cfg);
  const PreparedScan sb = waffle::model::preprocess_scan(b.data.data(), b.size(), cfg);
  ASSERT_GT(sa.size(), sb.size());
  const waffle::model::Batch bt = waffle::model::collate({&sa, &sb});
  const int64_t N = sa.size(), P = 4, R = 17;
  ASSERT_EQ(bt.n_max, N);
  EXPECT_EQ(bt.sizes, (std::vector<int64_t>{sa.size(), sb.size()}));
  const PreparedScan* ss[2] = {&sa, &sb};
  for (int64_t i = 0; i < 2; ++i) {
    const PreparedScan& s = *ss[i];
    const int64_t n = s.size();
    for (int64_t j = 0; j < N; ++j) {
      const bool real = j < n;
      EXPECT_EQ(bt.occupied[size_t(i * N + j)], real ? 1.0f : 0.0f);
      for (int c = 0; c < 5; ++c)
        EXPECT_EQ(bt.features[size_t((i * 5 + c) * N + j)], real ? s.features[size_t(c * n + j)] : 0.0f);
      for (int p = 0; p < P; ++p)
        EXPECT_EQ(bt.cells[size_t((i * P + p) * N + j)], real ? s.cells[size_t(p * n + j)] : 0);
      for (int r = 0; r < R; ++r)
        EXPECT_EQ(bt.neighbors[size_t((i * R + r) * N + j)], real ? s.neighbors[size_t(r * n + j)] : int32_t(N - 1));
    }
  }
  EXPECT_EQ(waffle::model::collate({&sb}, 100).n_max, 100);
  EXPECT_THROW(waffle::model::collate({&sa}, 10), waffle::Error);
  // Tensors: same values, dtypes and shapes.
  const auto t = waffle::model::batch_to_tensors(bt);
  EXPECT_EQ(t.features.shape(), (waffle::Shape{2, 5, N}));
  EXPECT_EQ(t.cells.dtype(), waffle::DType::I32);
  EXPECT_EQ(t.neighbors.shape(), (waffle::Shape{2, 17, N}));
  EXPECT_EQ(t.occupied.to_vector<float>(), bt.occupied);
  EXPECT_EQ(t.neighbors.to_vector<int32_t>(), bt.neighbors);
  // Up-sampled predictions: every original point gets its nearest kept point's value.
  std::vector<int32_t> pred(size_t(sa.size()));
  for (size_t i = 0; i < pred.size(); ++i) pred[i] = int32_t(i * 7 % 19);
  const auto full = waffle::model::upsample_predictions(pred, sa);
  ASSERT_EQ(full.size(), size_t(a.size()));
  for (size_t i = 0; i < full.size(); ++i) EXPECT_EQ(full[i], pred[size_t(sa.upsample[i])]);
}

TEST(Preprocess, KnnGraphTensorAndCudaPath) {
  const RefRow r = reference_rows()[12];  // nuScenes data0
  const waffle::io::PointCloud c = read(r);
  const PreprocessConfig cfg = PreprocessConfig::nuscenes();
  const PreparedScan s = waffle::model::preprocess_scan(c.data.data(), c.size(), cfg);
  const auto x = waffle::Tensor::from_host(s.xyz.data(), {s.size(), 3}, waffle::DType::F32);
  EXPECT_EQ(waffle::model::knn_graph_tensor(x, 16).to_vector<int32_t>(), s.neighbors);
  if (waffle::kernels::cuda::device_count() == 0) {
    GTEST_SKIP() << "no CUDA device";
  }
  // CUDA kNN and up-sampling: same distances as the CPU (indices may differ only on ties).
  waffle::model::PreprocessOptions o;
  o.knn_device = waffle::Device::CUDA;
  const PreparedScan g = waffle::model::preprocess_scan(c.data.data(), c.size(), cfg, o);
  ASSERT_EQ(g.kept, s.kept);
  ASSERT_EQ(g.cells, s.cells);
  const int64_t n = s.size();
  auto d2 = [&](int64_t i, int64_t j) {
    const float dx = s.xyz[size_t(3 * i)] - s.xyz[size_t(3 * j)], dy = s.xyz[size_t(3 * i + 1)] - s.xyz[size_t(3 * j + 1)],
                dz = s.xyz[size_t(3 * i + 2)] - s.xyz[size_t(3 * j + 2)];
    return double(dx) * dx + double(dy) * dy + double(dz) * dz;
  };
  for (int64_t i = 0; i < n; ++i)
    for (int k = 0; k < 17; ++k)
      ASSERT_NEAR(d2(i, g.neighbors[size_t(k * n + i)]), d2(i, s.neighbors[size_t(k * n + i)]), 1e-6);
  const std::vector<float> orig = c.xyz();
  EXPECT_NEAR(waffle::model::nearest_distance_sum(g.xyz.data(), orig.data(), c.size(), g.upsample),
              r.up_dist_sum, 1e-9 * r.up_dist_sum);
  const auto gt = waffle::model::knn_graph_tensor(x.to(waffle::Device::CUDA), 16);
  EXPECT_TRUE(gt.is_cuda());
  EXPECT_EQ(gt.to(waffle::Device::CPU).to_vector<int32_t>(), g.neighbors);
}

TEST(Preprocess, ConfigValidation) {
  PreprocessConfig c = PreprocessConfig::semantickitti();
  EXPECT_NO_THROW(c.validate());
  c.box_lo[2] = 5;
  EXPECT_THROW(c.validate(), waffle::Error);
  c = PreprocessConfig::semantickitti();
  c.projections.push_back(waffle::model::Projection::range(16, 1024, 32, 1024));  // image > grid
  EXPECT_THROW(c.validate(), waffle::Error);
  c = PreprocessConfig::semantickitti();
  c.projections[0].axis = 3;
  EXPECT_THROW(c.validate(), waffle::Error);
  c = PreprocessConfig::nuscenes(false);
  EXPECT_EQ(c.projections.size(), 3u);
  EXPECT_EQ(c.box_hi[2], 5);
  // A scan entirely outside the box is refused with a message naming the box.
  const float far_pts[8] = {500, 0, 0, 0, 501, 0, 0, 0};
  try {
    waffle::model::preprocess_scan(far_pts, 2, PreprocessConfig::semantickitti());
    FAIL();
  } catch (const waffle::Error& e) {
    EXPECT_NE(std::string(e.what()).find("crop box"), std::string::npos) << e.what();
  }
}

}  // namespace
