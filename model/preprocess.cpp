// Pre-processing stages of SPEC section 2 on plain arrays: config, point features,
// voxelization, FOV crop, projection cells, training crop. The float rules are those of
// notes/preprocess_numerics.md, so every integer output matches the numpy reference bit for
// bit (which forbids fused multiply-add: see the pragma).
//   points [N, 4] rows; xyz rows of `stride` floats; features [5, N]; cells [P, N].
#include "model/preprocess.h"

#include <algorithm>
#include <cmath>
#include <numeric>
#include <random>
#include <tuple>
#include <utility>

#include "engine/error.h"
#include "engine/random.h"

#if defined(__clang__)
#pragma clang fp contract(off)
#elif defined(__GNUC__)
#pragma GCC optimize("fp-contract=off")
#endif

namespace waffle::model {

Projection Projection::plane(int axis, int grid0, int grid1) {
  Projection p;
  p.kind = ProjectionKind::Plane;
  p.axis = axis;
  p.grid0 = grid0;
  p.grid1 = grid1;
  return p;
}

Projection Projection::range(int grid0, int grid1, int height, int width, double fov_up_deg,
                             double fov_down_deg) {
  Projection p;
  p.kind = ProjectionKind::Range;
  p.axis = -1;
  p.grid0 = grid0;
  p.grid1 = grid1;
  p.height = height;
  p.width = width;
  p.fov_up_deg = fov_up_deg;
  p.fov_down_deg = fov_down_deg;
  return p;
}

std::string Projection::describe() const {
  if (kind == ProjectionKind::Plane)
    return str("plane along ", "xyz"[axis < 0 || axis > 2 ? 0 : axis], " ", grid0, "x", grid1);
  return str("range ", height, "x", width, " (", fov_up_deg, "/", fov_down_deg, " deg) on ", grid0,
             "x", grid1);
}

PreprocessConfig PreprocessConfig::semantickitti(bool with_range) {
  PreprocessConfig c;
  c.voxel_size = 0.1;
  c.box_lo = {-50, -50, -3};
  c.box_hi = {50, 50, 2};
  c.projections = {Projection::plane(2, 250, 250), Projection::plane(1, 250, 12),
                   Projection::plane(0, 250, 12)};
  if (with_range) c.projections.push_back(Projection::range(64, 1024));
  c.k = 16;
  return c;
}

PreprocessConfig PreprocessConfig::nuscenes(bool with_range) {
  PreprocessConfig c;
  c.voxel_size = 0.1;
  c.box_lo = {-50, -50, -5};
  c.box_hi = {50, 50, 5};
  c.projections = {Projection::plane(2, 166, 166), Projection::plane(1, 166, 16),
                   Projection::plane(0, 166, 16)};
  if (with_range) c.projections.push_back(Projection::range(64, 1024));
  c.k = 16;
  return c;
}

void PreprocessConfig::validate() const {
  WAFFLE_CHECK(voxel_size >= 0 && std::isfinite(voxel_size), "preprocess config: voxel_size = ",
               voxel_size, "; use a size >= 0 in metres (0 = no down-sampling)");
  for (int a = 0; a < 3; ++a)
    WAFFLE_CHECK(box_lo[a] < box_hi[a], "preprocess config: box axis ", a, " has min ",
                 box_lo[a], " >= max ", box_hi[a], "; fov_xyz needs min < max");
  WAFFLE_CHECK(!projections.empty(), "preprocess config: no projections; give dim_proj");
  WAFFLE_CHECK(k >= 1, "preprocess config: k = ", k, "; use k >= 1 neighbours");
  for (size_t i = 0; i < projections.size(); ++i) {
    const Projection& p = projections[i];
    WAFFLE_CHECK(p.grid0 >= 1 && p.grid1 >= 1 && p.cells() < (int64_t(1) << 31),
                 "preprocess config: projection ", i, " has grid ", p.grid0, "x", p.grid1);
    if (p.kind == ProjectionKind::Plane) {
      WAFFLE_CHECK(p.axis >= 0 && p.axis <= 2, "preprocess config: projection ", i, " axis ",
                   p.axis, "; use 0 (x), 1 (y) or 2 (z)");
    } else {
      WAFFLE_CHECK(p.height >= 1 && p.width >= 1 && int64_t(p.height) * p.width <= p.cells(),
                   "preprocess config: range image ", p.height, "x", p.width,
                   " does not fit its grid ", p.grid0, "x", p.grid1);
      WAFFLE_CHECK(std::fabs(p.fov_up_deg) + std::fabs(p.fov_down_deg) > 0,
                   "preprocess config: range projection ", i, " has an empty field of view");
    }
  }
}

std::vector<float> point_features(const float* points, int64_t n) {
  std::vector<float> f(size_t(5 * n));
#pragma omp parallel for schedule(static) if (n >= kParallelPoints)
  for (int64_t i = 0; i < n; ++i) {
    const float* p = points + 4 * i;
    const float x = p[0], y = p[1], z = p[2];
    f[size_t(i)] = p[3];
    f[size_t(n + i)] = x;
    f[size_t(2 * n + i)] = y;
    f[size_t(3 * n + i)] = z;
    f[size_t(4 * n + i)] = std::sqrt((x * x + y * y) + z * z);
  }
  return f;
}

namespace {

// The positions of `keys` sorted by key, equal keys in position order: a least-significant-digit
// radix sort on 11-bit digits (a scan's 124,668 keys of 33 bits: three passes, several times
// faster than a comparison sort).
std::vector<int64_t> stable_radix_order(const std::vector<uint64_t>& keys, int bits) {
  constexpr int kDigit = 11;
  const size_t n = keys.size();
  std::vector<int64_t> order(n), next(n);
  std::iota(order.begin(), order.end(), 0);
  std::vector<size_t> start(size_t(1) << kDigit);
  for (int shift = 0; shift < bits; shift += kDigit) {
    std::fill(start.begin(), start.end(), 0);
    const uint64_t mask = (uint64_t(1) << kDigit) - 1;
    for (uint64_t k : keys) ++start[(k >> shift) & mask];
    size_t at = 0;
    for (size_t& c : start) at += std::exchange(c, at);
    for (int64_t i : order) next[start[(keys[size_t(i)] >> shift) & mask]++] = i;
    order.swap(next);
  }
  return order;
}

std::vector<int64_t> voxelize_order(const float* xyz, int64_t n, int64_t stride, double voxel,
                                    const int64_t* perm) {
  WAFFLE_CHECK(n >= 0 && stride >= 3, "voxelize: n = ", n, ", stride = ", stride);
  auto index = [perm](int64_t t) { return perm ? perm[t] : t; };  // position -> original index
  std::vector<int64_t> out;
  if (n == 0) return out;
  if (voxel <= 0) {  // no down-sampling: every point, in input order
    out.resize(size_t(n));
    for (int64_t i = 0; i < n; ++i) out[size_t(i)] = index(i);
    return out;
  }
  float mn[3];
  for (int a = 0; a < 3; ++a) mn[a] = xyz[a];
  for (int64_t i = 1; i < n; ++i)
    for (int a = 0; a < 3; ++a) mn[a] = std::min(mn[a], xyz[stride * i + a]);
  const float v = float(voxel);
  std::vector<int64_t> q(static_cast<size_t>(3 * n));  // the voxel coordinates, in input order
  int64_t qmax = 0;
  for (int64_t t = 0; t < n; ++t) {
    const int64_t i = index(t);
    for (int a = 0; a < 3; ++a) {
      // float32 division truncated, as the authors' (d / voxel).astype(int); d >= 0.
      const float d = xyz[stride * i + a] - mn[a];
      q[size_t(3 * t + a)] = int64_t(d / v);
      qmax = std::max(qmax, q[size_t(3 * t + a)]);
    }
  }
  // Lexicographic (qx, qy, qz), then input order so the first point of a voxel leads.
  if (qmax < (int64_t(1) << 21)) {
    int bits = 1;  // per axis: the packed key keeps the lexicographic order
    while ((int64_t(1) << bits) <= qmax) ++bits;
    std::vector<uint64_t> packed(static_cast<size_t>(n));
    for (int64_t t = 0; t < n; ++t)
      packed[size_t(t)] = uint64_t(q[size_t(3 * t)]) << (2 * bits) | uint64_t(q[size_t(3 * t + 1)]) << bits |
                          uint64_t(q[size_t(3 * t + 2)]);
    const std::vector<int64_t> order = stable_radix_order(packed, 3 * bits);
    for (size_t j = 0; j < order.size(); ++j)
      if (j == 0 || packed[size_t(order[j])] != packed[size_t(order[j - 1])]) out.push_back(index(order[j]));
    return out;
  }
  // Clouds over 2^21 voxels wide: a comparison sort of the positions by their coordinates.
  auto coords = [&q](int64_t t) { return std::tie(q[size_t(3 * t)], q[size_t(3 * t + 1)], q[size_t(3 * t + 2)]); };
  std::vector<int64_t> order(static_cast<size_t>(n));
  std::iota(order.begin(), order.end(), 0);
  std::stable_sort(order.begin(), order.end(), [&](int64_t a, int64_t b) { return coords(a) < coords(b); });
  for (size_t j = 0; j < order.size(); ++j)
    if (j == 0 || coords(order[j]) != coords(order[j - 1])) out.push_back(index(order[j]));
  return out;
}

// Fisher-Yates with an explicit 64-bit generator (no std distribution: their output differs
// between standard libraries, and a training run must be reproducible everywhere).
std::vector<int64_t> random_permutation(int64_t n, uint64_t seed) {
  std::vector<int64_t> p(static_cast<size_t>(n));
  std::iota(p.begin(), p.end(), 0);
  std::mt19937_64 rng(seed);
  for (int64_t i = n - 1; i > 0; --i) {
    const uint64_t j = rng() % uint64_t(i + 1);  // bias < 2^-40 for any real scan
    std::swap(p[size_t(i)], p[size_t(j)]);
  }
  return p;
}

}  // namespace

std::vector<int64_t> voxelize(const float* xyz, int64_t n, int64_t stride, double voxel_size) {
  return voxelize_order(xyz, n, stride, voxel_size, nullptr);
}

std::vector<int64_t> voxelize_random(const float* xyz, int64_t n, int64_t stride,
                                     double voxel_size, uint64_t seed) {
  const std::vector<int64_t> perm = random_permutation(n, seed);
  return voxelize_order(xyz, n, stride, voxel_size, perm.data());
}

std::vector<int64_t> voxelize_random(const float* xyz, int64_t n, int64_t stride,
                                     double voxel_size, Generator& gen) {
  return voxelize_random(xyz, n, stride, voxel_size, gen.next_u64());
}

kernels::CropBox crop_box(const std::array<double, 3>& lo, const std::array<double, 3>& hi) {
  const double eps = 1e-4;
  kernels::CropBox b;
  for (int a = 0; a < 3; ++a) {
    b.lo[a] = lo[a] + eps;
    b.hi[a] = hi[a] - eps;
  }
  return b;
}

std::vector<int64_t> crop_to_box(const float* xyz, int64_t n, int64_t stride,
                                 const std::array<double, 3>& lo,
                                 const std::array<double, 3>& hi) {
  const kernels::CropBox box = crop_box(lo, hi);
  std::vector<uint8_t> in(static_cast<size_t>(n));  // the tests in parallel, the list in order
#pragma omp parallel for schedule(static) if (n >= kParallelPoints)
  for (int64_t i = 0; i < n; ++i) {
    const float* p = xyz + stride * i;
    bool inside = true;
    for (int a = 0; a < 3; ++a) inside = inside && double(p[a]) > box.lo[a] && double(p[a]) < box.hi[a];
    in[size_t(i)] = inside;
  }
  std::vector<int64_t> out;
  out.reserve(size_t(n));
  for (int64_t i = 0; i < n; ++i)
    if (in[size_t(i)]) out.push_back(i);
  return out;
}

kernels::ProjectionRule projection_rule(const Projection& proj, const std::array<double, 3>& lo,
                                        const std::array<double, 3>& hi) {
  kernels::ProjectionRule r;
  r.plane = proj.kind == ProjectionKind::Plane;
  if (r.plane) {
    static const int kAxes[3][2] = {{1, 2}, {0, 2}, {0, 1}};  // along x, along y, along z
    WAFFLE_CHECK(proj.axis >= 0 && proj.axis <= 2, "projection_cells: axis ", proj.axis);
    r.a0 = kAxes[proj.axis][0], r.a1 = kAxes[proj.axis][1];
    r.g0 = proj.grid0, r.g1 = proj.grid1;
    r.lo0 = lo[size_t(r.a0)], r.lo1 = lo[size_t(r.a1)];
    r.r0 = (hi[size_t(r.a0)] - r.lo0) / double(r.g0);
    r.r1 = (hi[size_t(r.a1)] - r.lo1) / double(r.g1);
  } else {
    r.width = proj.width, r.height = proj.height;
    const float up = float(proj.fov_up_deg * M_PI / 180.0), down = float(proj.fov_down_deg * M_PI / 180.0);
    r.fov = std::fabs(up) + std::fabs(down);
    r.adown = std::fabs(down);
  }
  return r;
}

namespace {

// One projection's cell of a point (SPEC 2.4), its constants computed once (projection_rule).
class CellRule {
 public:
  CellRule(const Projection& proj, const std::array<double, 3>& lo, const std::array<double, 3>& hi)
      : r_(projection_rule(proj, lo, hi)) {}
  bool is_plane() const { return r_.plane; }
  int32_t plane(const float* p) const {
    int64_t q0 = int64_t(std::trunc((double(p[r_.a0]) - r_.lo0) / r_.r0));
    int64_t q1 = int64_t(std::trunc((double(p[r_.a1]) - r_.lo1) / r_.r1));
    q0 = std::clamp<int64_t>(q0, 0, r_.g0 - 1);
    q1 = std::clamp<int64_t>(q1, 0, r_.g1 - 1);
    return int32_t(q0 * r_.g1 + q1);
  }
  int32_t range(const float* p) const {
    const float pi_f = float(M_PI), W = float(r_.width), H = float(r_.height);
    const float x = p[0], y = p[1], z = p[2];
    const float depth = std::sqrt((x * x + y * y) + z * z);
    const float yaw = -std::atan2(y, x);
    const float pitch = depth > 0 ? std::asin(z / depth) : 0.0f;
    const float uf = std::floor((0.5f * (yaw / pi_f + 1.0f)) * W);
    const float vf = std::floor((1.0f - (pitch + r_.adown) / r_.fov) * H);
    int u = std::isfinite(uf) ? int(std::clamp(uf, -1.0f, W)) : 0;
    int v = std::isfinite(vf) ? int(std::clamp(vf, -1.0f, H)) : 0;
    u = std::clamp(u, 0, r_.width - 1);
    v = std::clamp(v, 0, r_.height - 1);
    return int32_t(v * r_.width + u);
  }

 private:
  kernels::ProjectionRule r_;
};

// A rule's cells of n points, the iterations shared by the threads of the enclosing region.
void rule_cells(const CellRule& rule, const float* xyz, int64_t n, int64_t stride, int32_t* out) {
  if (rule.is_plane()) {
#pragma omp for schedule(static) nowait
    for (int64_t i = 0; i < n; ++i) out[i] = rule.plane(xyz + stride * i);
  } else {
#pragma omp for schedule(static) nowait
    for (int64_t i = 0; i < n; ++i) out[i] = rule.range(xyz + stride * i);
  }
}

}  // namespace

void projection_cells(const float* xyz, int64_t n, int64_t stride, const Projection& proj,
                      const std::array<double, 3>& lo, const std::array<double, 3>& hi,
                      int32_t* out) {
  const CellRule rule(proj, lo, hi);
#pragma omp parallel if (n >= kParallelPoints)
  rule_cells(rule, xyz, n, stride, out);
}

// Every projection in one parallel region, not one each: waking the thread pool costs more
// than a plane's arithmetic (the range image's is most of it).
std::vector<int32_t> all_projection_cells(const float* xyz, int64_t n, int64_t stride,
                                          const PreprocessConfig& cfg) {
  std::vector<CellRule> rules;
  for (const Projection& p : cfg.projections) rules.emplace_back(p, cfg.box_lo, cfg.box_hi);
  std::vector<int32_t> cells(rules.size() * size_t(n));
#pragma omp parallel if (n >= kParallelPoints)
  for (size_t p = 0; p < rules.size(); ++p) rule_cells(rules[p], xyz, n, stride, cells.data() + p * size_t(n));
  return cells;
}

std::vector<int64_t> training_crop(const float* xyz, int64_t n, int64_t stride,
                                   int64_t max_points, uint64_t seed, int64_t* center) {
  WAFFLE_CHECK(max_points >= 1, "training_crop: max_points = ", max_points, "; use >= 1");
  std::vector<int64_t> out(static_cast<size_t>(n));
  std::iota(out.begin(), out.end(), 0);
  if (center) *center = -1;
  if (n <= max_points) return out;
  std::mt19937_64 rng(seed);
  const int64_t c = int64_t(rng() % uint64_t(n));
  if (center) *center = c;
  const float cx = xyz[stride * c], cy = xyz[stride * c + 1], cz = xyz[stride * c + 2];
  std::vector<float> d(static_cast<size_t>(n));
  for (int64_t i = 0; i < n; ++i) {
    const float dx = xyz[stride * i] - cx, dy = xyz[stride * i + 1] - cy,
                dz = xyz[stride * i + 2] - cz;
    d[size_t(i)] = (dx * dx + dy * dy) + dz * dz;
  }
  auto closer = [&](int64_t a, int64_t b) {
    return d[size_t(a)] < d[size_t(b)] || (d[size_t(a)] == d[size_t(b)] && a < b);
  };
  std::nth_element(out.begin(), out.begin() + max_points, out.end(), closer);
  out.resize(size_t(max_points));
  std::sort(out.begin(), out.end(), closer);
  return out;
}

std::vector<int64_t> training_crop(const float* xyz, int64_t n, int64_t stride,
                                   int64_t max_points, Generator& gen, int64_t* center) {
  return training_crop(xyz, n, stride, max_points, gen.next_u64(), center);
}

}  // namespace waffle::model
