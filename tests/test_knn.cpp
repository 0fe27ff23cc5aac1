// kNN kernels (kernels/knn.h) against brute force on the real scans of shared/data: the CPU
// KD-tree, the CPU run of the CUDA grid algorithm, and CUDA itself when a GPU is present.
// Distances must equal brute force bit for bit (same float formula); indices may differ only
// among equal distances. Full scans are checked on ~2000 random queries, small ones entirely.
#include <gtest/gtest.h>

#include <algorithm>
#include <cmath>
#include <filesystem>
#include <functional>
#include <map>
#include <random>
#include <string>
#include <utility>
#include <vector>

#include "engine/error.h"
#include "io/point_cloud.h"
#include "kernels/device.h"
#include "kernels/knn.h"
#include "model/preprocess.h"

#if defined(__clang__)
#pragma clang fp contract(off)
#elif defined(__GNUC__)
#pragma GCC optimize("fp-contract=off")
#endif

namespace {

using waffle::kernels::KnnParams;
namespace fs = std::filesystem;
const std::string kData = WAFFLE_SHARED_DATA;

float bf_dist2(const float* a, const float* b) {
  const float dx = a[0] - b[0], dy = a[1] - b[1], dz = a[2] - b[2];
  return (dx * dx + dy * dy) + dz * dz;
}

struct Scan {
  std::string name;
  std::vector<float> orig;  // [M, 3] every point of the file
  std::vector<float> xyz;   // [N, 3] after voxelization + crop (or raw)
};

std::vector<float> xyz_of(const waffle::io::PointCloud& c) { return c.xyz(); }

// Voxelized and cropped like the pipeline (dataset box), or raw when box is false.
Scan load(const std::string& rel, bool nuscenes, bool prep = true) {
  Scan s;
  s.name = rel;
  const waffle::io::PointCloud c = waffle::io::read_point_cloud(kData + "/" + rel);
  s.orig = xyz_of(c);
  if (!prep) {
    s.xyz = s.orig;
    return s;
  }
  const auto cfg = nuscenes ? waffle::model::PreprocessConfig::nuscenes()
                            : waffle::model::PreprocessConfig::semantickitti();
  const auto vox = waffle::model::voxelize(c.data.data(), c.size(), 4, cfg.voxel_size);
  std::vector<float> v;
  for (int64_t i : vox)
    for (int a = 0; a < 3; ++a) v.push_back(c.data[size_t(4 * i + a)]);
  const auto in = waffle::model::crop_to_box(v.data(), int64_t(vox.size()), 3, cfg.box_lo, cfg.box_hi);
  for (int64_t i : in)
    for (int a = 0; a < 3; ++a) s.xyz.push_back(v[size_t(3 * i + a)]);
  return s;
}

std::vector<Scan>& scans() {
  static std::vector<Scan> all = [] {
    std::vector<Scan> v;
    for (const char* f : {"000000", "000001", "000002", "000003", "000004", "000005"})
      v.push_back(load(std::string("semantickitti/sequences/00/velodyne/") + f + ".bin", false));
    v.push_back(load("semantickitti/sequences/07/velodyne/000964.bin", false));
    v.push_back(load("semantickitti_tiny/sequences/00/velodyne/000000.bin", false));
    for (int i = 0; i < 10; ++i)
      v.push_back(load("nuscenes_lidarseg/data/data" + std::to_string(i) + "/points.bin", true));
    v.push_back(load("nuscenes_mmdet3d_demo/samples/LIDAR_TOP/"
                     "n015-2018-07-24-11-22-45+0800__LIDAR_TOP__1532402927647951.pcd.bin", true));
    v.push_back(load("nuscenes_tiny/samples/LIDAR_TOP/"
                     "n015-2018-08-02-17-16-37+0800__LIDAR_TOP__1533201470948018.pcd.bin", true));
    v.push_back(load("kitti_object/training/velodyne_reduced/000008.bin", false));
    return v;
  }();
  return all;
}

// Sorted k smallest distances from q to pts (skipping index self).
std::vector<float> brute(const std::vector<float>& pts, const float* q, int64_t self, int k) {
  const int64_t n = int64_t(pts.size() / 3);
  thread_local std::vector<float> d;  // reused: a fresh 0.5 MB vector per query costs page faults
  d.clear();
  for (int64_t j = 0; j < n; ++j)
    if (j != self) d.push_back(bf_dist2(q, &pts[size_t(3 * j)]));
  std::partial_sort(d.begin(), d.begin() + k, d.end());
  return std::vector<float>(d.begin(), d.begin() + k);
}

std::vector<int64_t> sample(int64_t n, int64_t want, uint64_t seed) {
  std::vector<int64_t> q(static_cast<size_t>(n));
  for (int64_t i = 0; i < n; ++i) q[size_t(i)] = i;
  if (n <= want) return q;
  std::mt19937_64 rng(seed);
  std::shuffle(q.begin(), q.end(), rng);
  q.resize(size_t(want));
  return q;
}

// Brute-force answers for a list of queries (taken from `queries`), computed once per scan,
// query set and k, and shared by every backend under test.
const std::vector<std::vector<float>>& brute_cached(const Scan& s, const std::vector<float>& queries,
                                                    const std::vector<int64_t>& qs, bool self,
                                                    int k) {
  static std::map<std::string, std::vector<std::vector<float>>> cache;
  const std::string key = s.name + (self ? "/self/" : "/orig/") + std::to_string(k) + "/" +
                          std::to_string(qs.size()) + "/" + std::to_string(s.xyz.size());
  auto it = cache.find(key);
  if (it != cache.end()) return it->second;
  std::vector<std::vector<float>> r(qs.size());
#pragma omp parallel for schedule(dynamic, 16)
  for (int64_t t = 0; t < int64_t(qs.size()); ++t)
    r[size_t(t)] = brute(s.xyz, &queries[size_t(3 * qs[size_t(t)])], self ? qs[size_t(t)] : -1, k);
  return cache[key] = std::move(r);
}

using KnnFn = std::function<void(const float*, const float*, const KnnParams&, int32_t*, float*)>;

// Checks the kNN graph (exclude_self, self_first, neighbour_major) of one scan.
void check_graph(const Scan& s, int k, const KnnFn& fn, const char* what) {
  const int64_t n = int64_t(s.xyz.size() / 3);
  KnnParams p;
  p.n_points = p.n_queries = n;
  p.k = std::min<int64_t>(k, n - 1);
  p.exclude_self = p.self_first = p.neighbour_major = true;
  const int cols = waffle::kernels::knn_columns(p);
  std::vector<int32_t> idx(size_t(cols * n), -7);
  std::vector<float> d2(size_t(cols * n), -1);
  fn(s.xyz.data(), s.xyz.data(), p, idx.data(), d2.data());
  const std::vector<int64_t> qs = sample(n, 2000, 1234);
  const std::vector<std::vector<float>>& refs = brute_cached(s, s.xyz, qs, true, p.k);
  for (size_t t = 0; t < qs.size(); ++t) {
    const int64_t qi = qs[t];
    ASSERT_EQ(idx[size_t(qi)], qi) << what << " " << s.name << ": row 0 must be self";
    const std::vector<float>& ref = refs[t];
    for (int j = 0; j < p.k; ++j) {
      const int32_t id = idx[size_t((j + 1) * n + qi)];
      ASSERT_TRUE(id >= 0 && id < n && id != qi) << what << " " << s.name << " query " << qi;
      const float got = bf_dist2(&s.xyz[size_t(3 * qi)], &s.xyz[size_t(3 * id)]);
      ASSERT_EQ(got, d2[size_t((j + 1) * n + qi)]) << what << " " << s.name << ": dist2 output";
      ASSERT_EQ(got, ref[size_t(j)]) << what << " " << s.name << " query " << qi << " rank " << j;
    }
  }
}

// Nearest kept point of every original point (queries outside the crop included).
void check_nearest(const Scan& s, const KnnFn& fn, const char* what) {
  const int64_t n = int64_t(s.xyz.size() / 3), m = int64_t(s.orig.size() / 3);
  KnnParams p;
  p.n_points = n;
  p.n_queries = m;
  p.k = 1;
  std::vector<int32_t> idx(size_t(m), -7);
  std::vector<float> d2(size_t(m), -1);
  fn(s.xyz.data(), s.orig.data(), p, idx.data(), d2.data());
  const std::vector<int64_t> qs = sample(m, 1000, 99);
  const std::vector<std::vector<float>>& refs = brute_cached(s, s.orig, qs, false, 1);
  for (size_t t = 0; t < qs.size(); ++t) {
    const int64_t qi = qs[t];
    const float ref = refs[t][0];
    const int32_t id = idx[size_t(qi)];
    ASSERT_TRUE(id >= 0 && id < n) << what << " " << s.name;
    ASSERT_EQ(bf_dist2(&s.orig[size_t(3 * qi)], &s.xyz[size_t(3 * id)]), ref)
        << what << " " << s.name << " query " << qi;
    ASSERT_EQ(d2[size_t(qi)], ref) << what << " " << s.name;
  }
}

const KnnFn kCpu = [](const float* a, const float* b, const KnnParams& p, int32_t* i, float* d) {
  waffle::kernels::cpu::knn(a, b, p, i, d);
};
const KnnFn kGrid = [](const float* a, const float* b, const KnnParams& p, int32_t* i, float* d) {
  waffle::kernels::cpu::knn_grid(a, b, p, i, d);
};

#ifdef WAFFLE_WITH_CUDA
// Runs the CUDA kernel from host arrays.
const KnnFn kCuda = [](const float* a, const float* b, const KnnParams& p, int32_t* i, float* d) {
  namespace kc = waffle::kernels::cuda;
  const auto s = kc::current_stream();
  const int64_t cols = waffle::kernels::knn_columns(p);
  void* da = kc::malloc_async(size_t(3 * p.n_points) * 4, s);
  void* db = kc::malloc_async(size_t(3 * p.n_queries) * 4 + 4, s);
  void* di = kc::malloc_async(size_t(cols * p.n_queries) * 4 + 4, s);
  void* dd = kc::malloc_async(size_t(cols * p.n_queries) * 4 + 4, s);
  kc::memcpy_h2d(da, a, size_t(3 * p.n_points) * 4, s);
  const float* qb = static_cast<const float*>(da);
  if (b != a) {
    kc::memcpy_h2d(db, b, size_t(3 * p.n_queries) * 4, s);
    qb = static_cast<const float*>(db);
  }
  kc::knn(static_cast<const float*>(da), qb, p, static_cast<int32_t*>(di), static_cast<float*>(dd), s);
  kc::memcpy_d2h(i, di, size_t(cols * p.n_queries) * 4, s);
  kc::memcpy_d2h(d, dd, size_t(cols * p.n_queries) * 4, s);
  for (void* x : {da, db, di, dd}) kc::free_async(x, s);
};
// The same with the points' box given from the host (no readback; the pipeline's form).
const KnnFn kCudaBounded = [](const float* a, const float* b, const KnnParams& p, int32_t* i, float* d) {
  float box[6];
  waffle::kernels::points_bounds(a, p.n_points, box);
  KnnParams q = p;
  q.bounds = box;
  kCuda(a, b, q, i, d);
};
#endif

TEST(Knn, CpuKdTreeMatchesBruteForceOnRealScans) {
  for (const Scan& s : scans()) {
    check_graph(s, 16, kCpu, "cpu");
    check_nearest(s, kCpu, "cpu nearest");
  }
}

TEST(Knn, CpuGridMatchesBruteForceOnRealScans) {
  for (const Scan& s : scans()) {
    check_graph(s, 16, kGrid, "grid");
    check_nearest(s, kGrid, "grid nearest");
  }
}

TEST(Knn, CudaMatchesBruteForceOnRealScans) {
  if (waffle::kernels::cuda::device_count() == 0) {
    GTEST_SKIP() << "no CUDA device";
  }
#ifdef WAFFLE_WITH_CUDA
  for (const Scan& s : scans()) {
    check_graph(s, 16, kCuda, "cuda");
    check_nearest(s, kCuda, "cuda nearest");
    check_graph(s, 16, kCudaBounded, "cuda, host box");
    check_nearest(s, kCudaBounded, "cuda nearest, host box");
  }
  // Other k (template sizes) and the query-major layout on one scan.
  const Scan& s = scans()[0];
  for (int k : {1, 5, 32, 64}) check_graph(s, k, kCuda, "cuda k");
#endif
}

// Every shape of the search the benchmarks sweep (threads a query, points a cell), on a full
// scan and on the raw RELLIS scan's 53k duplicates at the origin.
TEST(Knn, CudaSearchShapesMatchBruteForce) {
  if (waffle::kernels::cuda::device_count() == 0) {
    GTEST_SKIP() << "no CUDA device";
  }
#ifdef WAFFLE_WITH_CUDA
  namespace kc = waffle::kernels::cuda;
  const Scan raw = load("rellis3d/example/000104.bin", false, false);
  for (auto [lanes, cell] : {std::pair{1, 4.0}, {4, 4.0}, {16, 4.0}, {8, 0.25}, {8, 16.0}}) {
    const kc::KnnTuning before = kc::set_knn_tuning({lanes, cell});
    struct Restore {
      kc::KnnTuning t;
      ~Restore() { kc::set_knn_tuning(t); }
    } restore{before};
    const std::string what = "cuda lanes " + std::to_string(lanes) + " cell points " + std::to_string(cell);
    check_graph(scans()[0], 16, kCuda, what.c_str());
    check_nearest(scans()[0], kCuda, what.c_str());
    check_graph(raw, 16, kCuda, (what + ", raw").c_str());
  }
#endif
}

// Raw (not voxelized) scans: the RELLIS Ouster scan has 53k empty returns at the origin, a
// worst case of duplicates for exclude_self; KITTI object scans are plain full scans.
TEST(Knn, CpuHandlesDuplicatesAndRawScans) {
  for (const char* rel : {"rellis3d/example/000104.bin", "kitti_object/training/velodyne/000000.bin"}) {
    const Scan s = load(rel, false, false);
    check_graph(s, 16, kCpu, "cpu raw");
  }
}

TEST(Knn, QueryMajorLayoutAndOtherK) {
  const Scan& s = scans()[7];  // semantickitti_tiny: 50 points, checked entirely
  ASSERT_EQ(s.name.find("tiny") != std::string::npos, true);
  const int64_t n = int64_t(s.xyz.size() / 3);
  for (const KnnFn* fn : {&kCpu, &kGrid})
    for (int k : {1, 3, 16, int(n - 1)}) {
      check_graph(s, k, *fn, "k");
      KnnParams p;
      p.n_points = p.n_queries = n;
      p.k = k;  // queries are the points but self is not excluded: self comes at distance 0
      std::vector<int32_t> idx(size_t(k * n));
      std::vector<float> d2(size_t(k * n));
      (*fn)(s.xyz.data(), s.xyz.data(), p, idx.data(), d2.data());
      for (int64_t q = 0; q < n; ++q) {
        const std::vector<float> ref = brute(s.xyz, &s.xyz[size_t(3 * q)], -1, k);
        for (int j = 0; j < k; ++j) ASSERT_EQ(d2[size_t(q * k + j)], ref[size_t(j)]);
        EXPECT_EQ(d2[size_t(q * k)], 0.0f);
      }
    }
}

TEST(Knn, ExactDuplicatesNeverReturnSelf) {
  // Eight copies of each of 20 points: every point's nearest others are its 7 copies.
  std::vector<float> pts;
  std::mt19937 rng(5);
  std::uniform_real_distribution<float> u(-10, 10);
  for (int i = 0; i < 20; ++i) {
    const float x = u(rng), y = u(rng), z = u(rng);
    for (int c = 0; c < 8; ++c) pts.insert(pts.end(), {x, y, z});
  }
  const int64_t n = int64_t(pts.size() / 3);
  for (const KnnFn* fn : {&kCpu, &kGrid}) {
    KnnParams p;
    p.n_points = p.n_queries = n;
    p.k = 7;
    p.exclude_self = true;
    std::vector<int32_t> idx(size_t(7 * n));
    std::vector<float> d2(size_t(7 * n));
    (*fn)(pts.data(), pts.data(), p, idx.data(), d2.data());
    for (int64_t q = 0; q < n; ++q)
      for (int j = 0; j < 7; ++j) {
        EXPECT_NE(idx[size_t(q * 7 + j)], q);
        EXPECT_EQ(idx[size_t(q * 7 + j)] / 8, q / 8);
        EXPECT_EQ(d2[size_t(q * 7 + j)], 0.0f);
      }
  }
}

TEST(Knn, BadParamsThrow) {
  const float pts[6] = {0, 0, 0, 1, 1, 1};
  int32_t idx[8];
  KnnParams p;
  p.n_points = 2;
  p.n_queries = 2;
  p.k = 2;
  p.exclude_self = true;  // only one other point
  EXPECT_THROW(waffle::kernels::cpu::knn(pts, pts, p, idx, nullptr), waffle::Error);
  p.k = 1;
  p.exclude_self = false;
  p.self_first = true;  // needs exclude_self
  EXPECT_THROW(waffle::kernels::cpu::knn(pts, pts, p, idx, nullptr), waffle::Error);
  p.self_first = false;
  p.n_points = 0;
  EXPECT_THROW(waffle::kernels::cpu::knn(pts, pts, p, idx, nullptr), waffle::Error);
  try {
    waffle::kernels::cpu::nearest(pts, 0, pts, 1, idx, nullptr);
    FAIL() << "expected an error";
  } catch (const waffle::Error& e) {
    EXPECT_NE(std::string(e.what()).find("nearest"), std::string::npos) << e.what();
  }
}

}  // namespace
