// CPU exact kNN (kernels/knn.h): a KD-tree over the points (median splits on the widest axis,
// leaves of <= 12 points), searched per query with the standard "distance to the far cell"
// bound; queries run in parallel with OpenMP. Also cpu::knn_grid, the host run of the CUDA
// kernel's uniform-grid search (kernels/knn_grid.h).
//   points [n, 3], queries [m, 3] float32; idx int32 / dist2 float32 [m, cols] or [cols, m].
// Exactness: the pruning bound is summed in the same order as the point distance, and float
// rounding is monotonic, so a pruned point can never be strictly closer than the k-th best.
#include <algorithm>
#include <cmath>
#include <limits>
#include <numeric>
#include <vector>

#include "engine/error.h"
#include "kernels/knn.h"

// The distances must be rounded exactly as brute force rounds them: no fused multiply-add.
#if defined(__clang__)
#pragma clang fp contract(off)
#elif defined(__GNUC__)
#pragma GCC optimize("fp-contract=off")
#endif
#include "kernels/knn_grid.h"

namespace waffle::kernels {

void knn_check(const KnnParams& p, const char* op) {
  WAFFLE_CHECK(p.n_points >= 1, op, ": no points to search (n_points = ", p.n_points,
               "); give at least one point");
  WAFFLE_CHECK(p.n_points <= std::numeric_limits<int32_t>::max(), op, ": n_points = ",
               p.n_points, " does not fit int32 indices; split the cloud");
  WAFFLE_CHECK(p.n_queries >= 0 && p.n_queries <= std::numeric_limits<int32_t>::max(), op,
               ": n_queries = ", p.n_queries, " out of range");
  WAFFLE_CHECK(!p.self_first || p.exclude_self, op,
               ": self_first needs exclude_self (queries must be the points)");
  WAFFLE_CHECK(!p.exclude_self || p.n_queries == p.n_points, op,
               ": exclude_self needs queries == points, got n_queries = ", p.n_queries,
               " and n_points = ", p.n_points);
  const int64_t avail = p.n_points - (p.exclude_self ? 1 : 0);
  WAFFLE_CHECK(p.k >= 1 && p.k <= avail, op, ": k = ", p.k, " but only ", avail,
               " candidate points (n_points = ", p.n_points,
               p.exclude_self ? ", self excluded" : "", "); use k in [1, ", avail, "]");
}

void points_bounds(const float* xyz, int64_t n, float out[6]) {
  WAFFLE_CHECK(n >= 1, "points_bounds: no points");
  for (int a = 0; a < 3; ++a) out[a] = out[3 + a] = xyz[a];
  for (int64_t i = 1; i < n; ++i)
    for (int a = 0; a < 3; ++a) {
      out[a] = std::min(out[a], xyz[3 * i + a]);
      out[3 + a] = std::max(out[3 + a], xyz[3 * i + a]);
    }
}

namespace {

// Writes one query's row of results (with the self column first when asked).
inline void write_row(const KnnParams& p, int64_t qi, const float* bd, const int32_t* bi,
                      int32_t* idx, float* dist2) {
  const int cols = knn_columns(p);
  const int off = p.self_first ? 1 : 0;
  const int64_t m = p.n_queries;
  auto at = [&](int c) { return p.neighbour_major ? int64_t(c) * m + qi : qi * cols + c; };
  if (p.self_first) {
    idx[at(0)] = int32_t(qi);
    if (dist2) dist2[at(0)] = 0.0f;
  }
  for (int j = 0; j < p.k; ++j) {
    idx[at(j + off)] = bi[j];
    if (dist2) dist2[at(j + off)] = bd[j];
  }
}

struct KdNode {
  float split = 0;
  int32_t axis = -1;  // -1: leaf
  int32_t begin = 0, end = 0;
  int32_t left = -1, right = -1;
};

class KdTree {
 public:
  static constexpr int kLeaf = 12;

  KdTree(const float* pts, int64_t n) : xyz_(size_t(3 * n)), index_(size_t(n)) {
    std::iota(index_.begin(), index_.end(), 0);
    nodes_.reserve(size_t(2 * (n / kLeaf + 1)));
    build(pts, 0, int32_t(n));
    for (int64_t i = 0; i < n; ++i)
      for (int a = 0; a < 3; ++a) xyz_[3 * i + a] = pts[3 * int64_t(index_[i]) + a];
  }

  const float* sorted_xyz() const { return xyz_.data(); }
  const std::vector<int32_t>& index() const { return index_; }

  // k nearest of q, skipping original index `self`; bd/bi sorted ascending; returns count.
  int query(const float* q, int32_t self, int k, float* bd, int32_t* bi) const {
    int cnt = 0;
    float off[3] = {0, 0, 0};
    search(0, q, off, self, k, cnt, bd, bi);
    return cnt;
  }

 private:
  int32_t build(const float* pts, int32_t b, int32_t e) {
    const int32_t id = int32_t(nodes_.size());
    nodes_.push_back({});
    nodes_[id].begin = b;
    nodes_[id].end = e;
    if (e - b <= kLeaf) return id;
    float lo[3], hi[3];
    for (int a = 0; a < 3; ++a) lo[a] = hi[a] = pts[3 * int64_t(index_[b]) + a];
    for (int32_t i = b + 1; i < e; ++i)
      for (int a = 0; a < 3; ++a) {
        const float v = pts[3 * int64_t(index_[i]) + a];
        lo[a] = std::min(lo[a], v);
        hi[a] = std::max(hi[a], v);
      }
    int axis = 0;
    for (int a = 1; a < 3; ++a)
      if (hi[a] - lo[a] > hi[axis] - lo[axis]) axis = a;
    const int32_t mid = b + (e - b) / 2;
    std::nth_element(index_.begin() + b, index_.begin() + mid, index_.begin() + e,
                     [&](int32_t i, int32_t j) {
                       return pts[3 * int64_t(i) + axis] < pts[3 * int64_t(j) + axis];
                     });
    // Points of [b, mid) have coordinate <= split, points of [mid, e) >= split.
    const float split = pts[3 * int64_t(index_[mid]) + axis];
    const int32_t l = build(pts, b, mid);
    const int32_t r = build(pts, mid, e);
    nodes_[id].axis = axis;
    nodes_[id].split = split;
    nodes_[id].left = l;
    nodes_[id].right = r;
    return id;
  }

  void search(int32_t nid, const float* q, float* off, int32_t self, int k, int& cnt, float* bd,
              int32_t* bi) const {
    const KdNode& nd = nodes_[size_t(nid)];
    if (nd.axis < 0) {
      for (int32_t j = nd.begin; j < nd.end; ++j) {
        const int32_t id = index_[size_t(j)];
        if (id == self) continue;
        const float* p = &xyz_[3 * size_t(j)];
        const float d = knn_grid::dist2(q[0], q[1], q[2], p[0], p[1], p[2]);
        if (cnt < k || d < bd[k - 1]) knn_grid::insert_best(d, id, k, cnt, bd, bi);
      }
      return;
    }
    const int a = nd.axis;
    const float diff = q[a] - nd.split;
    const int32_t near = diff < 0 ? nd.left : nd.right;
    const int32_t far = diff < 0 ? nd.right : nd.left;
    search(near, q, off, self, k, cnt, bd, bi);
    // Every point of the far side has |q_a - p_a| >= |diff| on this axis, and off[] holds the
    // same kind of bound on the other axes; sum it like dist2 sums its terms.
    const float saved = off[a];
    off[a] = diff * diff;
    const float rd = (off[0] + off[1]) + off[2];
    if (cnt < k || rd < bd[k - 1]) search(far, q, off, self, k, cnt, bd, bi);
    off[a] = saved;
  }

  std::vector<float> xyz_;       // [n, 3] in tree order
  std::vector<int32_t> index_;   // tree order -> original index
  std::vector<KdNode> nodes_;
};

// Scratch for up to k best entries per thread.
struct Scratch {
  std::vector<float> d;
  std::vector<int32_t> i;
  explicit Scratch(int k) : d(size_t(k)), i(size_t(k)) {}
};

}  // namespace

namespace cpu {

void knn(const float* points, const float* queries, const KnnParams& p, int32_t* idx,
         float* dist2, Stream) {
  knn_check(p, "knn (cpu)");
  WAFFLE_CHECK(idx != nullptr, "knn (cpu): idx output is null");
  if (p.n_queries == 0) return;
  const KdTree tree(points, p.n_points);
  // Self-queries run in tree order: consecutive queries then touch the same leaves.
  const bool self_order = p.exclude_self || queries == points;
  const int64_t m = p.n_queries;
#pragma omp parallel
  {
    Scratch s(p.k);
#pragma omp for schedule(dynamic, 256)
    for (int64_t t = 0; t < m; ++t) {
      const int64_t qi = self_order ? tree.index()[size_t(t)] : t;
      const float* q = self_order ? tree.sorted_xyz() + 3 * t : queries + 3 * qi;
      const int32_t self = p.exclude_self ? int32_t(qi) : -1;
      tree.query(q, self, p.k, s.d.data(), s.i.data());
      write_row(p, qi, s.d.data(), s.i.data(), idx, dist2);
    }
  }
}

void nearest(const float* points, int64_t n_points, const float* queries, int64_t n_queries,
             int32_t* idx, float* dist2, Stream s) {
  KnnParams p;
  p.n_points = n_points;
  p.n_queries = n_queries;
  p.k = 1;
  knn_check(p, "nearest (cpu)");
  knn(points, queries, p, idx, dist2, s);
}

void knn_grid(const float* points, const float* queries, const KnnParams& p, int32_t* idx,
              float* dist2, Stream) {
  knn_check(p, "knn_grid (cpu)");
  WAFFLE_CHECK(idx != nullptr, "knn_grid (cpu): idx output is null");
  WAFFLE_CHECK(p.k <= knn_grid::kMaxK, "knn_grid (cpu): k = ", p.k, " exceeds the CUDA kernel's limit of ",
               knn_grid::kMaxK, " (it runs that kernel's search)");
  if (p.n_queries == 0) return;
  const int64_t n = p.n_points;
  float box[6];
  points_bounds(points, n, box);
  const knn_grid::GridShape g = knn_grid::make_grid_shape(box, box + 3, n);
  // Same order as the GPU's stable radix sort of (cell id, original index).
  std::vector<uint32_t> key(static_cast<size_t>(n));
  for (int64_t i = 0; i < n; ++i)
    key[size_t(i)] = knn_grid::cell_id(g, points[3 * i], points[3 * i + 1], points[3 * i + 2]);
  std::vector<int32_t> order(static_cast<size_t>(n));
  std::iota(order.begin(), order.end(), 0);
  std::stable_sort(order.begin(), order.end(),
                   [&](int32_t a, int32_t b) { return key[size_t(a)] < key[size_t(b)]; });
  std::vector<float> xyz(size_t(3 * n));
  std::vector<int32_t> begin(size_t(g.cells()), 0), end(size_t(g.cells()), 0);
  for (int64_t j = 0; j < n; ++j) {
    const int32_t i = order[size_t(j)];
    for (int a = 0; a < 3; ++a) xyz[size_t(3 * j + a)] = points[3 * int64_t(i) + a];
    const uint32_t c = key[size_t(i)];
    if (j == 0 || key[size_t(order[size_t(j - 1)])] != c) begin[c] = int32_t(j);
    end[c] = int32_t(j + 1);
  }
  knn_grid::GridView v;
  v.g = g;
  v.xyz = xyz.data();
  v.index = order.data();
  v.begin = begin.data();
  v.end = end.data();
  const int64_t m = p.n_queries;
  knn_grid::with_list_size(p.k, [&](auto kmax) {  // the CUDA kernel's list sizes
#pragma omp parallel
    {
      Scratch s(p.k);
#pragma omp for schedule(dynamic, 256)
      for (int64_t qi = 0; qi < m; ++qi) {
        const float* q = queries + 3 * qi;
        const int32_t self = p.exclude_self ? int32_t(qi) : -1;
        knn_grid::query_group<decltype(kmax)::value>(v, q[0], q[1], q[2], self, p.k, knn_grid::SoloGroup{},
                                                     [&](int rank, float d, int32_t id) {
                                                       s.d[size_t(rank)] = d;
                                                       s.i[size_t(rank)] = id;
                                                     });
        write_row(p, qi, s.d.data(), s.i.data(), idx, dist2);
      }
    }
  });
}

}  // namespace cpu
}  // namespace waffle::kernels
