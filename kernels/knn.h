// Exact k nearest neighbours in 3-D, on the CPU (kernels/cpu/knn.cpp: a KD-tree, OpenMP over
// queries) and on CUDA (kernels/cuda/knn.cu: a uniform grid searched in growing shells).
//   points  [n_points, 3] float32 xyz, row-major
//   queries [n_queries, 3] float32 xyz (may be the same array as points)
//   idx     int32, dist2 float32 (dist2 may be null):
//           [n_queries, cols] (query-major) or, with neighbour_major, [cols, n_queries],
//           cols = k, or k + 1 with self_first; each query's neighbours sorted by increasing
//           squared distance ((dx*dx + dy*dy) + dz*dz in float32, no FMA), ties in any order.
// Both backends are exact for that distance: the multiset of returned distances equals brute
// force bit for bit. CUDA pointers are device pointers; the CPU ignores the stream.
#pragma once
#include <cstdint>

#include "kernels/common.h"

namespace waffle::kernels {

struct KnnParams {
  int64_t n_points = 0;
  int64_t n_queries = 0;
  int k = 16;
  // Queries are the points themselves (same array, same count): query i never returns point i,
  // even when another point has the same coordinates.
  bool exclude_self = false;
  // With exclude_self: column 0 is the query itself (distance 0), then its k nearest others.
  // This is the embedding's neighbour list of SPEC 2.5.
  bool self_first = false;
  // Output [cols, n_queries] instead of [n_queries, cols].
  bool neighbour_major = false;
  // CUDA: the points' exact bounding box on the host (lo x, y, z, hi x, y, z; points_bounds
  // makes it), when the caller has it: the kernel then reads none back, and a readback waits
  // for all the stream's earlier work (a pipeline's other searches). Null: computed on the GPU.
  const float* bounds = nullptr;
};

// The exact bounding box of n points [n, 3] (lo x, y, z, hi x, y, z), for KnnParams::bounds.
void points_bounds(const float* xyz, int64_t n, float out[6]);

constexpr int knn_columns(const KnnParams& p) { return p.k + (p.self_first ? 1 : 0); }

// The embedding's neighbour graph of n points (SPEC 2.5): self first, then the k nearest
// others, output [k + 1, n].
constexpr KnnParams knn_graph_params(int64_t n, int k) {
  KnnParams p;
  p.n_points = n;
  p.n_queries = n;
  p.k = k;
  p.exclude_self = true;
  p.self_first = true;
  p.neighbour_major = true;
  return p;
}

// Throws waffle::Error (naming `op`) unless the params are consistent: n_points >= 1,
// 1 <= k <= n_points (n_points - 1 with exclude_self), self_first only with exclude_self,
// exclude_self only with n_queries == n_points.
void knn_check(const KnnParams& p, const char* op);

namespace cpu {
void knn(const float* points, const float* queries, const KnnParams& p, int32_t* idx,
         float* dist2, Stream s = nullptr);
// Nearest point of `points` for every query (k = 1): idx [n_queries], dist2 [n_queries] or null.
// Used to up-sample predictions to every original point.
void nearest(const float* points, int64_t n_points, const float* queries, int64_t n_queries,
             int32_t* idx, float* dist2, Stream s = nullptr);
// The CUDA kernel's uniform-grid algorithm run on the host (same search code, a group of one
// thread per query via OpenMP; k <= 64 as on the GPU): a second CPU implementation, and the
// CPU check of the GPU algorithm.
void knn_grid(const float* points, const float* queries, const KnnParams& p, int32_t* idx,
              float* dist2, Stream s = nullptr);
}  // namespace cpu

namespace cuda {
void knn(const float* points, const float* queries, const KnnParams& p, int32_t* idx,
         float* dist2, Stream s);
// bounds: the points' box on the host, or null (KnnParams::bounds).
void nearest(const float* points, int64_t n_points, const float* queries, int64_t n_queries,
             int32_t* idx, float* dist2, Stream s, const float* bounds = nullptr);
// The search's shape (benchmarks sweep it): threads a query (1, 4, 8 or 16) and the grid's
// points a cell (knn_grid::make_grid_shape). Returns the one before. The defaults were the
// fastest on an H100 at the model's shape (session 17, bench/RESULTS.md): 0.45 ms for the
// graph, 0.32 for the up-sampling search, against 1.1 and 1.3 with one thread a query and the
// host's 0.25 points a cell (the cells near the sensor are dense, most others empty: small
// cells cost shells of empty cells).
struct KnnTuning {
  int lanes = 8;
  double points_per_cell = 4;
};
KnnTuning set_knn_tuning(const KnnTuning& t);
}  // namespace cuda

}  // namespace waffle::kernels
