// The uniform-grid exact kNN search shared by kernels/cuda/knn.cu (a group of threads per
// query) and kernels/cpu/knn.cpp (cpu::knn_grid, the host run of the very same code with a
// group of one, so the GPU algorithm is tested on machines without a GPU). Internal to the knn
// kernels.
//   Grid: points sorted by cell id ((z * dims[1] + y) * dims[0] + x); begin/end [cells] give
//   each cell's range of sorted points; index maps a sorted point to its original index.
//   Search: shells of cells at Chebyshev distance r = r0, r0 + 1, ... around the query's cell;
//   stop once the k-th best distance is below the distance from the query to any cell not yet
//   visited (minus a margin covering float rounding of the cell assignment), or every cell is
//   visited. So the result is exact for knn_dist2; among equal distances the smaller original
//   index comes first.
#pragma once
#include <cmath>
#include <cstdint>
#include <type_traits>

#include "kernels/common.h"

namespace waffle::kernels::knn_grid {

// Squared distance (dx*dx + dy*dy) + dz*dz rounded at every step: no FMA on the device (nvcc
// contracts by default); host files that include this disable contraction with a pragma.
WAFFLE_HD inline float dist2(float ax, float ay, float az, float bx, float by, float bz) {
#if defined(__CUDA_ARCH__)
  const float dx = __fsub_rn(ax, bx), dy = __fsub_rn(ay, by), dz = __fsub_rn(az, bz);
  return __fadd_rn(__fadd_rn(__fmul_rn(dx, dx), __fmul_rn(dy, dy)), __fmul_rn(dz, dz));
#else
  const float dx = ax - bx, dy = ay - by, dz = az - bz;
  return (dx * dx + dy * dy) + dz * dz;
#endif
}

struct GridShape {
  float lo[3] = {0, 0, 0};  // lower corner of the points' bounding box
  float cell = 1;           // cell edge in metres
  float inv_cell = 1;
  float margin = 0;         // subtracted from shell distances (rounding of cell assignment)
  int dims[3] = {1, 1, 1};
  int64_t cells() const { return int64_t(dims[0]) * dims[1] * dims[2]; }
};

// Cell edge from the bounding box so that there are about n / points_per_cell cells (0.25: the
// fastest of 0.25..8 for the CPU run on voxelized SemanticKITTI scans), capped
// at 2^24 cells and 2^15 per axis. Host only.
inline GridShape make_grid_shape(const float lo[3], const float hi[3], int64_t n,
                                 double points_per_cell = 0.25) {
  GridShape g;
  double ext[3], max_ext = 0, max_abs = 0;
  for (int a = 0; a < 3; ++a) {
    ext[a] = double(hi[a]) - double(lo[a]);
    max_ext = std::fmax(max_ext, ext[a]);
    max_abs = std::fmax(max_abs, std::fmax(std::fabs(double(lo[a])), std::fabs(double(hi[a]))));
  }
  double vol = 1;
  for (int a = 0; a < 3; ++a) vol *= std::fmax(ext[a], 1e-3 * max_ext + 1e-6);
  const double target = std::fmax(1.0, double(n) / points_per_cell);
  double cell = std::cbrt(vol / target);
  cell = std::fmax(cell, 1e-6 * std::fmax(1.0, max_abs));
  for (;;) {
    int64_t total = 1;
    bool ok = true;
    for (int a = 0; a < 3; ++a) {
      const double d = std::floor(ext[a] / cell) + 1;
      if (d > 32768) ok = false;
      g.dims[a] = ok ? int(d) : 1;
      total *= g.dims[a];
    }
    if (ok && total <= (int64_t(1) << 24)) break;
    cell *= 1.25;
  }
  for (int a = 0; a < 3; ++a) g.lo[a] = lo[a];
  g.cell = float(cell);
  g.inv_cell = float(1.0 / cell);
  // Cell assignment floor((p - lo) * inv_cell) is off by a few ulps of the coordinates at most.
  g.margin = float(1e-3 * cell + 4e-6 * max_abs);
  return g;
}

// Cell coordinate along one axis, unclamped (queries may lie outside the grid), kept in a
// range where int arithmetic cannot overflow.
WAFFLE_HD inline int cell_coord_raw(const GridShape& g, int a, float v) {
  float f = floorf((v - g.lo[a]) * g.inv_cell);
  f = fminf(fmaxf(f, -1048576.0f), 1048576.0f);
  return int(f);
}
WAFFLE_HD inline int cell_coord(const GridShape& g, int a, float v) {
  const int c = cell_coord_raw(g, a, v);
  return c < 0 ? 0 : (c >= g.dims[a] ? g.dims[a] - 1 : c);
}
WAFFLE_HD inline uint32_t cell_id(const GridShape& g, float x, float y, float z) {
  return uint32_t((int64_t(cell_coord(g, 2, z)) * g.dims[1] + cell_coord(g, 1, y)) * g.dims[0] +
                  cell_coord(g, 0, x));
}

struct GridView {
  GridShape g;
  const float* xyz = nullptr;      // [n, 3] points in cell order
  const int32_t* index = nullptr;  // [n] original index of each sorted point
  const int32_t* begin = nullptr;  // [cells]
  const int32_t* end = nullptr;    // [cells]
};

// Inserts (d, id) into the ascending list best_d/best_i of length cnt (<= k), keeping k best.
// Equal distances keep the earlier one first.
WAFFLE_HD inline void insert_best(float d, int32_t id, int k, int& cnt, float* best_d,
                                  int32_t* best_i) {
  int pos;
  if (cnt < k) {
    pos = cnt++;
  } else {
    if (!(d < best_d[k - 1])) return;
    pos = k - 1;
  }
  while (pos > 0 && best_d[pos - 1] > d) {
    best_d[pos] = best_d[pos - 1];
    best_i[pos] = best_i[pos - 1];
    --pos;
  }
  best_d[pos] = d;
  best_i[pos] = id;
}

// (d, id) before (d2, id2): nearer first, the smaller original index among equal distances (a
// rule that does not depend on which thread saw which point).
WAFFLE_HD inline bool closer(float d, int32_t id, float d2, int32_t id2) { return d < d2 || (d == d2 && id < id2); }

// One query answered by a group of G threads (GroupT: kSize, lane(), sum(int), min(float&,
// int32_t&) over the group; G = 1 on the host). Every lane walks the same shells of cells and
// takes every G-th point of each cell, keeping its own KMAX >= k best (by `closer`) in a sorted
// list of registers; a shell ends the search once the group holds k points within the bound
// (the lanes' counts, each capped at k, summed: a lane's list holds all of its points within
// the bound or KMAX >= k of them, so the sum reaches k exactly when the group has k). Then the
// lists are merged, the group's nearest first: emit(rank, d, id) for rank < k, on the lane
// rank % G. Every index into a list is fixed (the k-th is not looked up: KMAX are kept), so the
// lists stay in registers. On an H100 at the model's shape, 8 lanes a query and bigger cells
// (kernels/knn.h's KnnTuning) take the graph from 1.1 ms to 0.45.
template <int KMAX, class GroupT, class Emit>
WAFFLE_HD inline void query_group(const GridView& v, float qx, float qy, float qz, int32_t self, int k,
                                  const GroupT& group, Emit&& emit) {
  constexpr int G = GroupT::kSize;
  const int lane = group.lane();
  const GridShape& g = v.g;
  float bd[KMAX];
  int32_t bi[KMAX];
  WAFFLE_UNROLL
  for (int s = 0; s < KMAX; ++s) bd[s] = INFINITY, bi[s] = INT32_MAX;
  auto scan_cell = [&](int c) {
    const int32_t e = v.end[c];
    for (int32_t j = v.begin[c] + lane; j < e; j += G) {
      const int32_t id = v.index[j];
      if (id == self) continue;
      float d = dist2(qx, qy, qz, v.xyz[3 * j], v.xyz[3 * j + 1], v.xyz[3 * j + 2]);
      if (!closer(d, id, bd[KMAX - 1], bi[KMAX - 1])) continue;
      int32_t i = id;
      WAFFLE_UNROLL
      for (int s = 0; s < KMAX; ++s)  // insertion by exchange: (d, i) ends as the entry pushed out
        if (closer(d, i, bd[s], bi[s])) {
          const float td = bd[s];
          const int32_t ti = bi[s];
          bd[s] = d, bi[s] = i, d = td, i = ti;
        }
    }
  };
  const float q[3] = {qx, qy, qz};
  int cq[3];
  int r0 = 0;
  for (int a = 0; a < 3; ++a) {
    cq[a] = cell_coord_raw(g, a, q[a]);
    const int out = cq[a] < 0 ? -cq[a] : (cq[a] > g.dims[a] - 1 ? cq[a] - (g.dims[a] - 1) : 0);
    r0 = out > r0 ? out : r0;  // shells closer than r0 hold no cell of the grid
  }
  for (int r = r0;; ++r) {
    const int z0 = cq[2] - r < 0 ? 0 : cq[2] - r;
    const int z1 = cq[2] + r > g.dims[2] - 1 ? g.dims[2] - 1 : cq[2] + r;
    const int y0 = cq[1] - r < 0 ? 0 : cq[1] - r;
    const int y1 = cq[1] + r > g.dims[1] - 1 ? g.dims[1] - 1 : cq[1] + r;
    const int x0 = cq[0] - r < 0 ? 0 : cq[0] - r;
    const int x1 = cq[0] + r > g.dims[0] - 1 ? g.dims[0] - 1 : cq[0] + r;
    for (int z = z0; z <= z1; ++z) {
      const bool zface = (z == cq[2] - r) || (z == cq[2] + r);
      for (int y = y0; y <= y1; ++y) {
        const int row = (z * g.dims[1] + y) * g.dims[0];
        if (zface || y == cq[1] - r || y == cq[1] + r) {
          for (int x = x0; x <= x1; ++x) scan_cell(row + x);
        } else {  // inside the shell's z and y faces: only its two x faces (r > 0 here)
          if (cq[0] - r >= 0) scan_cell(row + cq[0] - r);
          if (cq[0] + r < g.dims[0]) scan_cell(row + cq[0] + r);
        }
      }
    }
    // Distance from q to the nearest cell outside the visited cube (sides beyond the grid hold
    // nothing and do not count).
    float bound = INFINITY;
    bool all = true;
    for (int a = 0; a < 3; ++a) {
      if (cq[a] - r > 0) {
        all = false;
        bound = fminf(bound, q[a] - (g.lo[a] + float(cq[a] - r) * g.cell));
      }
      if (cq[a] + r < g.dims[a] - 1) {
        all = false;
        bound = fminf(bound, (g.lo[a] + float(cq[a] + r + 1) * g.cell) - q[a]);
      }
    }
    if (all) break;
    bound -= g.margin;
    if (bound > 0) {
      int within = 0;  // this lane's entries provably final: nearer than any unvisited cell
      WAFFLE_UNROLL
      for (int s = 0; s < KMAX; ++s) within += bd[s] * (1.0f + 1e-5f) <= bound * bound ? 1 : 0;
      if (group.sum(within < k ? within : k) >= k) break;
    }
  }
  // Merge: each round the group's nearest head is emitted and its lane's list moves up by one.
  for (int rank = 0; rank < k; ++rank) {
    float md = bd[0];
    int32_t mi = bi[0];
    group.min(md, mi);
    if (rank % G == lane) emit(rank, md, mi);
    if (mi == bi[0] && md == bd[0]) {  // an id is in one lane's list at most
      WAFFLE_UNROLL
      for (int s = 0; s + 1 < KMAX; ++s) bd[s] = bd[s + 1], bi[s] = bi[s + 1];
      bd[KMAX - 1] = INFINITY, bi[KMAX - 1] = INT32_MAX;
    }
  }
}

// The largest k a query answers (its list lives in registers on the GPU), and the list sizes
// built: f(std::integral_constant<int, KMAX>) with the smallest of 1, 8, 16, 32, 64 that holds
// k (1 <= k <= kMaxK). Host only.
constexpr int kMaxK = 64;
template <class F>
inline void with_list_size(int k, F&& f) {
  if (k <= 1) f(std::integral_constant<int, 1>{});
  else if (k <= 8) f(std::integral_constant<int, 8>{});
  else if (k <= 16) f(std::integral_constant<int, 16>{});
  else if (k <= 32) f(std::integral_constant<int, 32>{});
  else f(std::integral_constant<int, kMaxK>{});
}

// The host's group: one thread.
struct SoloGroup {
  static constexpr int kSize = 1;
  int lane() const { return 0; }
  int sum(int v) const { return v; }
  void min(float&, int32_t&) const {}
};

}  // namespace waffle::kernels::knn_grid
