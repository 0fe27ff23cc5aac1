// Pre-processing of a whole scan (SPEC 2.1-2.6) and batching (SPEC 2.7), on plain arrays:
// kNN graph and nearest-kept-point map on the CPU or CUDA kernels (kernels/knn.h), the
// composed pipeline, and zero-padded batches.
//   neighbours [K + 1, N] (row 0 = self); upsample [n_original]; batch arrays [B, ..., Nmax].
#include <algorithm>
#include <chrono>
#include <cmath>
#include <utility>

#include "engine/error.h"
#include "kernels/device.h"
#include "kernels/knn.h"
#include "model/preprocess.h"

namespace waffle::model {
namespace {

// Runs a knn call on CUDA from host arrays: copies in, runs, copies the results back.
void knn_on_cuda(const float* points, int64_t n, const float* queries, int64_t m,
                 const kernels::KnnParams& p, int32_t* idx, const char* op) {
#ifdef WAFFLE_WITH_CUDA
  namespace kc = kernels::cuda;
  WAFFLE_CHECK(kc::device_count() > 0, op, ": no CUDA device; use the CPU");
  const kernels::Stream s = kc::current_stream();
  const int64_t cols = kernels::knn_columns(p);
  float* dp = static_cast<float*>(kc::malloc_async(size_t(3 * n) * sizeof(float), s));
  float* dq = queries == points
                  ? dp
                  : static_cast<float*>(kc::malloc_async(size_t(3 * m) * sizeof(float), s));
  int32_t* di = static_cast<int32_t*>(kc::malloc_async(size_t(cols * m) * sizeof(int32_t), s));
  try {
    kc::memcpy_h2d(dp, points, size_t(3 * n) * sizeof(float), s);
    if (dq != dp) kc::memcpy_h2d(dq, queries, size_t(3 * m) * sizeof(float), s);
    kc::knn(dp, dq, p, di, nullptr, s);
    kc::memcpy_d2h(idx, di, size_t(cols * m) * sizeof(int32_t), s);
  } catch (...) {
    kc::free_async(di, s);
    if (dq != dp) kc::free_async(dq, s);
    kc::free_async(dp, s);
    throw;
  }
  kc::free_async(di, s);
  if (dq != dp) kc::free_async(dq, s);
  kc::free_async(dp, s);
#else
  (void)points, (void)n, (void)queries, (void)m, (void)p, (void)idx;
  throw Error(str(op, ": waffle was built without CUDA; use the CPU or rebuild with "
                      "-DWAFFLE_CUDA=ON"));
#endif
}

}  // namespace

std::vector<float> scan_xyz(const float* points, int64_t n) {
  std::vector<float> xyz(size_t(3 * n));
#pragma omp parallel for schedule(static) if (n >= kParallelPoints)
  for (int64_t i = 0; i < n; ++i)
    for (int a = 0; a < 3; ++a) xyz[size_t(3 * i + a)] = points[4 * i + a];
  return xyz;
}

namespace {

template <class T>
std::vector<T> gather_rows(const std::vector<T>& src, int64_t width,
                           const std::vector<int64_t>& rows) {
  std::vector<T> out(rows.size() * size_t(width));
#pragma omp parallel for schedule(static) if (int64_t(rows.size()) >= kParallelPoints)
  for (size_t i = 0; i < rows.size(); ++i)
    for (int64_t c = 0; c < width; ++c)
      out[i * size_t(width) + size_t(c)] = src[size_t(rows[i] * width + c)];
  return out;
}

// Channel-major [C, n] -> columns `cols` -> [C, cols.size()].
std::vector<float> gather_columns(const std::vector<float>& src, int channels, int64_t n,
                                  const std::vector<int64_t>& cols) {
  const size_t m = cols.size();
  std::vector<float> out(size_t(channels) * m);
#pragma omp parallel for collapse(2) schedule(static) if (int64_t(m) >= kParallelPoints)
  for (int c = 0; c < channels; ++c)
    for (size_t i = 0; i < m; ++i) out[size_t(c) * m + i] = src[size_t(c * n + cols[i])];
  return out;
}

}  // namespace

std::vector<int32_t> knn_graph(const float* xyz, int64_t n, int k, Device device) {
  WAFFLE_CHECK(n >= 1, "knn_graph: empty cloud; nothing to pre-process");
  WAFFLE_CHECK(k >= 1, "knn_graph: k = ", k);
  std::vector<int32_t> out(size_t(k + 1) * size_t(n));
  const int keff = int(std::min<int64_t>(k, n - 1));
  // Row 0 is the point itself; rows past keff (tiny clouds only) repeat it too.
  for (int64_t i = 0; i < n; ++i)
    for (int r = 0; r <= k; ++r)
      if (r == 0 || r > keff) out[size_t(r) * size_t(n) + size_t(i)] = int32_t(i);
  if (keff == 0) return out;
  const kernels::KnnParams p = kernels::knn_graph_params(n, keff);
  if (device == Device::CUDA) {
    std::vector<int32_t> tmp(size_t(keff + 1) * size_t(n));
    knn_on_cuda(xyz, n, xyz, n, p, tmp.data(), "knn_graph (cuda)");
    std::copy(tmp.begin(), tmp.end(), out.begin());
  } else {
    kernels::cpu::knn(xyz, xyz, p, out.data(), nullptr);  // fills rows 0..keff
  }
  return out;
}

std::vector<int32_t> nearest_index(const float* xyz, int64_t n, const float* queries, int64_t m,
                                   Device device) {
  WAFFLE_CHECK(n >= 1, "nearest_index: no kept points to up-sample from");
  std::vector<int32_t> out(static_cast<size_t>(m));
  if (m == 0) return out;
  if (device == Device::CUDA) {
    kernels::KnnParams p;
    p.n_points = n;
    p.n_queries = m;
    p.k = 1;
    knn_on_cuda(xyz, n, queries, m, p, out.data(), "nearest_index (cuda)");
  } else {
    kernels::cpu::nearest(xyz, n, queries, m, out.data(), nullptr);
  }
  return out;
}

double nearest_distance_sum(const float* xyz, const float* queries, int64_t m,
                            const std::vector<int32_t>& index) {
  WAFFLE_CHECK(int64_t(index.size()) == m, "nearest_distance_sum: ", index.size(),
               " indices for ", m, " queries");
  double s = 0;
  for (int64_t i = 0; i < m; ++i) {
    const float* q = queries + 3 * i;
    const float* p = xyz + 3 * int64_t(index[size_t(i)]);
    const double dx = double(q[0]) - p[0], dy = double(q[1]) - p[1], dz = double(q[2]) - p[2];
    s += std::sqrt(dx * dx + dy * dy + dz * dz);
  }
  return s;
}

void check_finite_points(int64_t bad, int64_t n) {
  WAFFLE_CHECK(bad >= n, "preprocess: point ", bad, " has a NaN or Inf value; drop invalid returns first (the "
               "point readers do with drop_invalid)");
}

void check_some_kept(int64_t kept, const PreprocessConfig& cfg) {
  WAFFLE_CHECK(kept > 0, "preprocess: no point of the scan lies inside the crop box (", cfg.box_lo[0], ", ",
               cfg.box_lo[1], ", ", cfg.box_lo[2], ") - (", cfg.box_hi[0], ", ", cfg.box_hi[1], ", ",
               cfg.box_hi[2], "); check the scan's units and frame, or the config's fov_xyz");
}

PreparedScan prepare_voxelized(std::vector<float> xyz, std::vector<float> features,
                               std::vector<int64_t> original_index, const PreprocessConfig& cfg,
                               Device knn_device, bool neighbors) {
  cfg.validate();
  LapClock clock;
  const int64_t nv = int64_t(original_index.size());
  WAFFLE_CHECK(int64_t(xyz.size()) == 3 * nv && int64_t(features.size()) == 5 * nv,
               "prepare_voxelized: ", nv, " points but xyz has ", xyz.size(),
               " values (want 3 per point) and features ", features.size(), " (want 5)");
  const std::vector<int64_t> in = crop_to_box(xyz.data(), nv, 3, cfg.box_lo, cfg.box_hi);
  check_some_kept(int64_t(in.size()), cfg);
  PreparedScan s;
  s.k = cfg.k;
  s.projections = int(cfg.projections.size());
  s.kept.resize(in.size());
  for (size_t i = 0; i < in.size(); ++i) s.kept[i] = original_index[size_t(in[i])];
  s.xyz = gather_rows(xyz, 3, in);
  s.features = gather_columns(features, 5, nv, in);
  const int64_t n = s.size();
  s.cells = all_projection_cells(s.xyz.data(), n, 3, cfg);
  s.times.crop_cells = clock.lap();
  if (neighbors) {
    s.neighbors = knn_graph(s.xyz.data(), n, cfg.k, knn_device);
    s.times.knn = clock.lap();
  }
  return s;
}

PreparedScan preprocess_scan(const float* points, int64_t n, const PreprocessConfig& cfg,
                             const PreprocessOptions& opt) {
  cfg.validate();
  LapClock clock;
  WAFFLE_CHECK(n >= 1, "preprocess: the scan has no points");
  int64_t bad = n;  // the first point with a NaN or Inf value
#pragma omp parallel for schedule(static) reduction(min : bad) if (n >= kParallelPoints)
  for (int64_t i = 0; i < n; ++i)
    for (int a = 0; a < 4; ++a)
      if (!std::isfinite(points[4 * i + a])) bad = std::min(bad, i);
  check_finite_points(bad, n);
  std::vector<int64_t> vox =
      opt.random_voxel ? voxelize_random(points, n, 4, cfg.voxel_size, opt.seed)
                       : voxelize_on(points, n, 4, cfg.voxel_size, opt.knn_device);
  const int64_t nv = int64_t(vox.size());
  std::vector<float> xyz(size_t(3 * nv)), pts4(size_t(4 * nv));
#pragma omp parallel for schedule(static) if (nv >= kParallelPoints)
  for (int64_t i = 0; i < nv; ++i)
    for (int a = 0; a < 4; ++a) {
      const float v = points[4 * vox[size_t(i)] + a];
      pts4[size_t(4 * i + a)] = v;
      if (a < 3) xyz[size_t(3 * i + a)] = v;
    }
  std::vector<float> feat = point_features(pts4.data(), nv);
  const double t_voxels = clock.lap();
  double t_crop = 0;
  if (opt.max_points > 0) {
    // Training crop after the FOV crop: crop first, then keep the nearest max_points.
    const std::vector<int64_t> in = crop_to_box(xyz.data(), nv, 3, cfg.box_lo, cfg.box_hi);
    std::vector<float> cx = gather_rows(xyz, 3, in);
    const std::vector<int64_t> keep =
        training_crop(cx.data(), int64_t(in.size()), 3, opt.max_points, opt.seed ^ 0x9e3779b97f4a7c15ull);
    std::vector<int64_t> rows(keep.size());
    for (size_t i = 0; i < keep.size(); ++i) rows[i] = in[size_t(keep[i])];
    xyz = gather_rows(xyz, 3, rows);
    feat = gather_columns(feat, 5, nv, rows);
    std::vector<int64_t> idx(rows.size());
    for (size_t i = 0; i < rows.size(); ++i) idx[i] = vox[size_t(rows[i])];
    vox = std::move(idx);
    t_crop = clock.lap();
  }
  PreparedScan s = prepare_voxelized(std::move(xyz), std::move(feat), std::move(vox), cfg,
                                     opt.knn_device, opt.neighbors);
  clock.lap();
  s.times.voxels = t_voxels;
  s.times.crop_cells += t_crop;
  s.n_original = n;
  s.n_voxels = nv;
  if (opt.upsample) {
    s.upsample = nearest_index(s.xyz.data(), s.size(), scan_xyz(points, n).data(), n, opt.knn_device);
    s.times.upsample = clock.lap();
  }
  return s;
}

Batch collate(const std::vector<const PreparedScan*>& scans, int64_t n_pad) {
  WAFFLE_CHECK(!scans.empty(), "collate: no scans to batch");
  Batch b;
  b.batch = int64_t(scans.size());
  b.projections = scans[0]->projections;
  b.k = scans[0]->k;
  for (const PreparedScan* s : scans) {
    WAFFLE_CHECK(s != nullptr && s->size() > 0, "collate: an empty scan in the batch");
    WAFFLE_CHECK(s->projections == b.projections && s->k == b.k, "collate: scans disagree (",
                 s->projections, " projections, k = ", s->k, " vs ", b.projections, ", ", b.k,
                 "); pre-process them with the same config");
    b.n_max = std::max(b.n_max, s->size());
  }
  WAFFLE_CHECK(n_pad == 0 || n_pad >= b.n_max, "collate: n_pad = ", n_pad,
               " is smaller than the largest scan (", b.n_max, " points)");
  b.n_max = std::max(b.n_max, n_pad);
  const int64_t B = b.batch, N = b.n_max, P = b.projections, R = b.k + 1;
  b.features.assign(size_t(B * 5 * N), 0.0f);
  b.cells.assign(size_t(B * P * N), 0);
  b.occupied.assign(size_t(B * N), 0.0f);
  b.neighbors.assign(size_t(B * R * N), int32_t(N - 1));
  for (int64_t i = 0; i < B; ++i) {
    const PreparedScan& s = *scans[size_t(i)];
    const int64_t n = s.size();
    b.sizes.push_back(n);
    for (int64_t c = 0; c < 5; ++c)
      std::copy_n(s.features.begin() + c * n, n, b.features.begin() + (i * 5 + c) * N);
    for (int64_t p = 0; p < P; ++p)
      std::copy_n(s.cells.begin() + p * n, n, b.cells.begin() + (i * P + p) * N);
    std::fill_n(b.occupied.begin() + i * N, n, 1.0f);
    for (int64_t r = 0; r < R; ++r)
      std::copy_n(s.neighbors.begin() + r * n, n, b.neighbors.begin() + (i * R + r) * N);
  }
  return b;
}

}  // namespace waffle::model
