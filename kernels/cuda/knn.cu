// CUDA exact kNN (kernels/knn.h) on a uniform grid (kernels/knn_grid.h).
// Build: bounding box (one block) -> grid shape on the host -> cell id per point -> stable
// radix sort of (cell id, point index) -> per-cell [begin, end) and the points in cell order.
// Query: a group of KnnTuning::lanes threads per query (knn_grid::query_group), queries taken
// in cell order (neighbouring groups read the same cells), each lane keeping the best of its
// share of every cell's points in registers; shells of cells grow until the k-th best is
// provably final. No float atomics: the result (ties included) does not depend on scheduling.
//   points [n, 3], queries [m, 3] float32 device pointers; idx int32 / dist2 float32
//   [m, cols] or [cols, m] device pointers. Temporaries come from the stream-ordered pool.
#include <cuda_runtime.h>

#include <cmath>
#include <cstdlib>
#include <deque>
#include <utility>
#include <cub/device/device_radix_sort.cuh>

#include "engine/error.h"
#include "kernels/cuda/check.cuh"
#include "kernels/cuda/scratch.cuh"
#include "kernels/device.h"
#include "kernels/knn.h"
#include "kernels/knn_grid.h"

namespace waffle::kernels::cuda {
namespace {

constexpr int kThreads = 256;
inline unsigned blocks_for(int64_t n) { return unsigned((n + kThreads - 1) / kThreads); }

// One block of 1024 threads: lo[3], hi[3] of all points into out[6].
__global__ void bbox_kernel(const float* __restrict__ pts, int64_t n, float* __restrict__ out) {
  __shared__ float s[6][1024];
  float lo[3] = {INFINITY, INFINITY, INFINITY}, hi[3] = {-INFINITY, -INFINITY, -INFINITY};
  for (int64_t i = threadIdx.x; i < n; i += blockDim.x)
    for (int a = 0; a < 3; ++a) {
      const float v = pts[3 * i + a];
      lo[a] = fminf(lo[a], v);
      hi[a] = fmaxf(hi[a], v);
    }
  for (int a = 0; a < 3; ++a) {
    s[a][threadIdx.x] = lo[a];
    s[3 + a][threadIdx.x] = hi[a];
  }
  __syncthreads();
  for (unsigned w = blockDim.x / 2; w > 0; w /= 2) {
    if (threadIdx.x < w)
      for (int a = 0; a < 3; ++a) {
        s[a][threadIdx.x] = fminf(s[a][threadIdx.x], s[a][threadIdx.x + w]);
        s[3 + a][threadIdx.x] = fmaxf(s[3 + a][threadIdx.x], s[3 + a][threadIdx.x + w]);
      }
    __syncthreads();
  }
  if (threadIdx.x < 6) out[threadIdx.x] = s[threadIdx.x][0];
}

__global__ void cell_keys_kernel(const float* __restrict__ pts, int64_t n, knn_grid::GridShape g,
                                 uint32_t* __restrict__ keys, int32_t* __restrict__ vals) {
  const int64_t i = int64_t(blockIdx.x) * blockDim.x + threadIdx.x;
  if (i >= n) return;
  keys[i] = knn_grid::cell_id(g, pts[3 * i], pts[3 * i + 1], pts[3 * i + 2]);
  vals[i] = int32_t(i);
}

// begin/end of each occupied cell from the sorted keys (cells start zeroed = empty).
__global__ void cell_ranges_kernel(const uint32_t* __restrict__ keys, int64_t n,
                                   int32_t* __restrict__ begin, int32_t* __restrict__ end) {
  const int64_t j = int64_t(blockIdx.x) * blockDim.x + threadIdx.x;
  if (j >= n) return;
  const uint32_t c = keys[j];
  if (j == 0 || keys[j - 1] != c) begin[c] = int32_t(j);
  if (j == n - 1 || keys[j + 1] != c) end[c] = int32_t(j + 1);
}

__global__ void gather_xyz_kernel(const float* __restrict__ pts, const int32_t* __restrict__ order,
                                  int64_t n, float* __restrict__ out) {
  const int64_t j = int64_t(blockIdx.x) * blockDim.x + threadIdx.x;
  if (j >= n) return;
  const int64_t i = order[j];
  out[3 * j] = pts[3 * i];
  out[3 * j + 1] = pts[3 * i + 1];
  out[3 * j + 2] = pts[3 * i + 2];
}

// The G threads of a warp that answer one query (knn_grid::query_group): shuffles among them.
template <int G>
struct LaneGroup {
  static constexpr int kSize = G;
  unsigned mask;
  int lane_;
  __device__ LaneGroup() : mask(((1u << G) - 1) << (threadIdx.x % 32 / G * G)), lane_(int(threadIdx.x % G)) {}
  __device__ int lane() const { return lane_; }
  __device__ int sum(int v) const {
#pragma unroll
    for (int o = G / 2; o > 0; o /= 2) v += __shfl_xor_sync(mask, v, o);
    return v;
  }
  __device__ void min(float& d, int32_t& id) const {
#pragma unroll
    for (int o = G / 2; o > 0; o /= 2) {
      const float od = __shfl_xor_sync(mask, d, o);
      const int32_t oi = __shfl_xor_sync(mask, id, o);
      if (knn_grid::closer(od, oi, d, id)) d = od, id = oi;
    }
  }
};
// The threads a query that knn_query_kernel is built for (launch_query).
bool lanes_built(int lanes) { return lanes == 1 || lanes == 4 || lanes == 8 || lanes == 16; }
// WAFFLE_KNN_LANES sets the threads a query at start (A/B timings of a whole pipeline).
KnnTuning& tuning() {
  static KnnTuning t = [] {
    KnnTuning d;
    const char* v = std::getenv("WAFFLE_KNN_LANES");
    if (v && lanes_built(std::atoi(v))) d.lanes = std::atoi(v);
    return d;
  }();
  return t;
}

// Group t (threads G t ..) answers query qorder[t] (its coordinates at qxyz[3t]), writing its
// row of results, rank r by the group's lane r % G.
template <int KMAX, int G>
__global__ void knn_query_kernel(knn_grid::GridView v, const float* __restrict__ qxyz,
                                 const int32_t* __restrict__ qorder, KnnParams p,
                                 int32_t* __restrict__ idx, float* __restrict__ dist2) {
  const int64_t t = (int64_t(blockIdx.x) * blockDim.x + threadIdx.x) / G;
  if (t >= p.n_queries) return;  // the whole group: its shuffles name only its own lanes
  const LaneGroup<G> group;
  const int64_t qi = qorder[t];
  const int32_t self = p.exclude_self ? int32_t(qi) : -1;
  const int cols = knn_columns(p);
  const int off = p.self_first ? 1 : 0;
  const int64_t m = p.n_queries;
  auto at = [&](int c) { return p.neighbour_major ? int64_t(c) * m + qi : qi * cols + c; };
  if (p.self_first && group.lane() == 0) {
    idx[at(0)] = int32_t(qi);
    if (dist2) dist2[at(0)] = 0.0f;
  }
  knn_grid::query_group<KMAX>(v, qxyz[3 * t], qxyz[3 * t + 1], qxyz[3 * t + 2], self, p.k, group,
                              [&](int rank, float d, int32_t id) {
                                idx[at(rank + off)] = id;
                                if (dist2) dist2[at(rank + off)] = d;
                              });
}

template <int KMAX>
void launch_query(const knn_grid::GridView& v, const float* qxyz, const int32_t* qorder,
                  const KnnParams& p, int32_t* idx, float* dist2, cudaStream_t st) {
  const int lanes = tuning().lanes;
  const unsigned blocks = blocks_for(p.n_queries * lanes);
  if (lanes == 1) knn_query_kernel<KMAX, 1><<<blocks, kThreads, 0, st>>>(v, qxyz, qorder, p, idx, dist2);
  else if (lanes == 4) knn_query_kernel<KMAX, 4><<<blocks, kThreads, 0, st>>>(v, qxyz, qorder, p, idx, dist2);
  else if (lanes == 8) knn_query_kernel<KMAX, 8><<<blocks, kThreads, 0, st>>>(v, qxyz, qorder, p, idx, dist2);
  else knn_query_kernel<KMAX, 16><<<blocks, kThreads, 0, st>>>(v, qxyz, qorder, p, idx, dist2);
  WAFFLE_CUDA_LAUNCH_CHECK("knn_query_kernel");
}

// Device buffers released on scope exit (also when an error is thrown): Scratch blocks.
struct Buffers {
  Stream s;
  std::deque<Scratch> blocks;  // a deque: Scratch does not move, and the blocks stay put
  explicit Buffers(Stream st) : s(st) {}
  template <class T>
  T* get(int64_t count) {
    return blocks.emplace_back(size_t(count > 0 ? count : 1) * sizeof(T), s).template as<T>();
  }
};

int key_bits(int64_t cells) {
  int bits = 1;
  while ((int64_t(1) << bits) < cells) ++bits;
  return bits;
}

// Stable sort of (keys, vals) into (keys_out, vals_out).
void sort_pairs(Buffers& buf, const uint32_t* keys, uint32_t* keys_out, const int32_t* vals,
                int32_t* vals_out, int64_t n, int bits, cudaStream_t st) {
  size_t temp = 0;
  WAFFLE_CUDA_CHECK(cub::DeviceRadixSort::SortPairs(nullptr, temp, keys, keys_out, vals, vals_out,
                                                 int(n), 0, bits, st));
  void* scratch = buf.get<unsigned char>(int64_t(temp));
  WAFFLE_CUDA_CHECK(cub::DeviceRadixSort::SortPairs(scratch, temp, keys, keys_out, vals, vals_out,
                                                 int(n), 0, bits, st));
}

void run(const float* points, const float* queries, const KnnParams& p, int32_t* idx,
         float* dist2, Stream s, const char* op) {
  knn_check(p, op);
  WAFFLE_CHECK(p.k <= knn_grid::kMaxK, op, ": k = ", p.k, " exceeds the CUDA kernel's limit of ", knn_grid::kMaxK);
  WAFFLE_CHECK(points != nullptr && queries != nullptr && idx != nullptr, op,
               ": null device pointer");
  if (p.n_queries == 0) return;
  const cudaStream_t st = static_cast<cudaStream_t>(s);
  const int64_t n = p.n_points;
  Buffers buf(s);

  float hbox[6];
  if (p.bounds) {
    std::copy(p.bounds, p.bounds + 6, hbox);
  } else {
    float* box = buf.get<float>(6);
    bbox_kernel<<<1, 1024, 0, st>>>(points, n, box);
    WAFFLE_CUDA_LAUNCH_CHECK("knn bbox_kernel");
    memcpy_d2h(hbox, box, sizeof(hbox), s);
  }
  for (float v : hbox)
    WAFFLE_CHECK(std::isfinite(v), op, ": points hold NaN or Inf coordinates; clean the cloud");
  const knn_grid::GridShape g = knn_grid::make_grid_shape(hbox, hbox + 3, n, tuning().points_per_cell);
  const int bits = key_bits(g.cells());

  uint32_t* keys = buf.get<uint32_t>(n);
  uint32_t* keys_sorted = buf.get<uint32_t>(n);
  int32_t* vals = buf.get<int32_t>(n);
  int32_t* order = buf.get<int32_t>(n);
  cell_keys_kernel<<<blocks_for(n), kThreads, 0, st>>>(points, n, g, keys, vals);
  WAFFLE_CUDA_LAUNCH_CHECK("knn cell_keys_kernel");
  sort_pairs(buf, keys, keys_sorted, vals, order, n, bits, st);
  int32_t* begin = buf.get<int32_t>(g.cells());
  int32_t* end = buf.get<int32_t>(g.cells());
  memset_async(begin, 0, size_t(g.cells()) * sizeof(int32_t), s);
  memset_async(end, 0, size_t(g.cells()) * sizeof(int32_t), s);
  cell_ranges_kernel<<<blocks_for(n), kThreads, 0, st>>>(keys_sorted, n, begin, end);
  WAFFLE_CUDA_LAUNCH_CHECK("knn cell_ranges_kernel");
  float* xyz = buf.get<float>(3 * n);
  gather_xyz_kernel<<<blocks_for(n), kThreads, 0, st>>>(points, order, n, xyz);
  WAFFLE_CUDA_LAUNCH_CHECK("knn gather_xyz_kernel");

  knn_grid::GridView v;
  v.g = g;
  v.xyz = xyz;
  v.index = order;
  v.begin = begin;
  v.end = end;

  // Queries in cell order: the points' own order when they are the points.
  const float* qxyz = xyz;
  const int32_t* qorder = order;
  if (!(p.exclude_self || queries == points)) {
    const int64_t m = p.n_queries;
    uint32_t* qkeys = buf.get<uint32_t>(m);
    uint32_t* qkeys_sorted = buf.get<uint32_t>(m);
    int32_t* qvals = buf.get<int32_t>(m);
    int32_t* qord = buf.get<int32_t>(m);
    cell_keys_kernel<<<blocks_for(m), kThreads, 0, st>>>(queries, m, g, qkeys, qvals);
    WAFFLE_CUDA_LAUNCH_CHECK("knn cell_keys_kernel (queries)");
    sort_pairs(buf, qkeys, qkeys_sorted, qvals, qord, m, bits, st);
    float* qsorted = buf.get<float>(3 * m);
    gather_xyz_kernel<<<blocks_for(m), kThreads, 0, st>>>(queries, qord, m, qsorted);
    WAFFLE_CUDA_LAUNCH_CHECK("knn gather_xyz_kernel (queries)");
    qxyz = qsorted;
    qorder = qord;
  }

  knn_grid::with_list_size(
      p.k, [&](auto kmax) { launch_query<decltype(kmax)::value>(v, qxyz, qorder, p, idx, dist2, st); });
}

}  // namespace

KnnTuning set_knn_tuning(const KnnTuning& t) {
  WAFFLE_CHECK(lanes_built(t.lanes), "set_knn_tuning: lanes must be 1, 4, 8 or 16, got ", t.lanes);
  WAFFLE_CHECK(t.points_per_cell > 0, "set_knn_tuning: points_per_cell must be positive, got ", t.points_per_cell);
  return std::exchange(tuning(), t);
}

void knn(const float* points, const float* queries, const KnnParams& p, int32_t* idx,
         float* dist2, Stream s) {
  run(points, queries, p, idx, dist2, s, "knn (cuda)");
}

void nearest(const float* points, int64_t n_points, const float* queries, int64_t n_queries,
             int32_t* idx, float* dist2, Stream s, const float* bounds) {
  KnnParams p;
  p.n_points = n_points;
  p.n_queries = n_queries;
  p.k = 1;
  p.bounds = bounds;
  run(points, queries, p, idx, dist2, s, "nearest (cuda)");
}

}  // namespace waffle::kernels::cuda
