// The cell sums of kernels/cuda/grid_filter.cu: per (channel c, occupied cell o), the sum over
// the cell's points, in plan order, of x (normalized by PointNorm when on) times weight[b, n]
// (null: 1), then times keep[b] (null: 1), in double. Two kernels, the same sums:
// - cell_sums_rows_k, a block per (b, c) row: the row is read once, coalesced, into shared
//   memory, and the block's warps walk the sample's sorted plan entries in equal parts, 32 at a
//   time, by segmented shuffle sums (so a large cell does not hold up a warp, and the entries
//   are read coalesced). Deterministic.
// - cell_sums_k, a thread per (cell, channel) reading x at the cell's scattered points: for
//   rows too long for shared memory.
// Included by grid_filter.cu only.
#pragma once
#include <cuda_runtime.h>

#include <cstdint>

#include "kernels/index.h"

namespace waffle::kernels::cuda {
namespace {

constexpr int kRowThreads = 512;

// BatchNorm on the points as the cell sums read them (spatial_mix_train): r = (x - mean) k + beta
// with k = gamma invstd, as kernels/cuda/norm.cu applies it; off when mean is null.
struct PointNorm {
  const float *mean = nullptr, *invstd = nullptr, *gamma = nullptr, *beta = nullptr;
  __device__ float apply(int64_t c, float x) const { return mean ? fmaf(x - mean[c], gamma[c] * invstd[c], beta[c]) : x; }
};

// Per sorted plan entry j: the position o of its cell in the occupied list, so that the row
// kernel reads the cells in plan order.
__global__ void plan_entries_k(ScatterPlanView plan, const int32_t* __restrict__ occ, int64_t n_occ,
                               int32_t* __restrict__ ent_o) {
  for (int64_t o = blockIdx.x * (int64_t)blockDim.x + threadIdx.x; o < n_occ; o += (int64_t)gridDim.x * blockDim.x)
    for (int32_t j = plan.offsets[occ[o]]; j < plan.offsets[occ[o] + 1]; ++j) ent_o[j] = static_cast<int32_t>(o);
}
// Per sorted plan entry j: its point's weight, read in plan order by the row kernel.
__global__ void entry_weights_k(const int32_t* __restrict__ ent_o, const int32_t* __restrict__ occ,
                                const int32_t* __restrict__ order, const float* __restrict__ weight, int64_t entries,
                                int64_t N, int hw, float* __restrict__ ent_w) {
  for (int64_t j = blockIdx.x * (int64_t)blockDim.x + threadIdx.x; j < entries; j += (int64_t)gridDim.x * blockDim.x)
    ent_w[j] = weight[occ[ent_o[j]] / hw * N + order[j]];
}

constexpr int kRowWarps = kRowThreads / 32;

// A block per (b, c) row: the row, normalized, into shared memory; then each warp walks an equal
// part of the sample's sorted plan entries 32 at a time (coalesced loads), a segmented sum over
// the 32 by shuffles (a cell is a run of equal ent_o: the entries are sorted by cell), a run that
// goes on into the next 32 carried. A run that spans parts is finished by the warp where it
// begins, adding the later parts' first runs in order. Fixed trees: deterministic.
__global__ void __launch_bounds__(kRowThreads, 2)
    cell_sums_rows_k(const float* __restrict__ x, const int32_t* __restrict__ ent_o, const float* __restrict__ ent_w,
                     const float* __restrict__ keep, ScatterPlanView plan, int64_t C, int64_t N, int hw,
                     int64_t n_occ, float* __restrict__ out, PointNorm norm) {
  extern __shared__ float s_row[];         // [N]: the row, normalized
  __shared__ double head_sum[kRowWarps];   // a part's first run's sum, when the run began in an earlier part
  __shared__ bool through[kRowWarps];      // the part is one run that began earlier and goes on
  const int64_t row = blockIdx.x, b = row / C, c = row % C;
  const int lane = threadIdx.x & 31, w = threadIdx.x >> 5;
  for (int64_t n = threadIdx.x; n < N; n += kRowThreads) s_row[n] = norm.apply(c, x[row * N + n]);
  const int32_t j0 = plan.offsets[b * hw], j1 = plan.offsets[(b + 1) * hw];
  const int32_t len = (j1 - j0 + kRowWarps - 1) / kRowWarps;
  const int32_t a = min(j1, j0 + w * len), e = min(j1, a + len);
  const double kb = keep ? double(keep[b]) : 1.0;
  float* orow = out + c * n_occ;
  // Warp-uniform: the part's first run began in an earlier part; its last run goes on in a later.
  const bool began_earlier = a < e && a > j0 && ent_o[a - 1] == ent_o[a];
  const bool goes_on = a < e && e < j1 && ent_o[e] == ent_o[e - 1];
  const int32_t head_o = a < e ? ent_o[a] : -1;
  if (lane == 0) through[w] = began_earlier && goes_on && head_o == ent_o[e - 1];
  __syncthreads();
  double carry = 0, open = 0;  // open: the part's last run's sum, when it goes on (its last lane)
  int32_t carry_o = -1, open_o = -1;
  for (int32_t base = a; base < e; base += 32) {
    const int32_t j = base + lane;
    const bool valid = j < e;
    const int32_t o = valid ? ent_o[j] : -1;
    double v = 0;
    if (valid) {
      const double xv = s_row[plan.order[j]];
      v = ent_w ? double(ent_w[j]) * xv : xv;
    }
    for (int d = 1; d < 32; d <<= 1) {  // inclusive segmented scan: lanes of one run are contiguous
      const double up = __shfl_up_sync(0xffffffffu, v, d);
      const int32_t uo = __shfl_up_sync(0xffffffffu, o, d);
      if (lane >= d && uo == o) v += up;
    }
    if (o == carry_o) v += carry;  // the first run goes on from the last 32
    const int32_t next_o = __shfl_down_sync(0xffffffffu, o, 1);
    const bool last_of_32 = valid && (lane == 31 || next_o != o);
    const bool continues = last_of_32 && lane == 31 && j + 1 < e && ent_o[j + 1] == o;
    carry = __shfl_sync(0xffffffffu, v, 31);
    carry_o = __shfl_sync(0xffffffffu, continues ? o : -1, 31);
    if (last_of_32 && !continues) {  // the run of cell o ends here in this part
      if (began_earlier && o == head_o)
        head_sum[w] = v;
      else if (goes_on && j == e - 1)
        open = v, open_o = o;
      else
        orow[o] = static_cast<float>(kb * v);
    }
  }
  __syncthreads();
  if (open_o < 0) return;
  for (int t = w + 1; t < kRowWarps; ++t) {  // the later parts' first runs, in order
    open += head_sum[t];
    if (!through[t]) break;
  }
  orow[open_o] = static_cast<float>(kb * open);
}

__global__ void cell_sums_k(const float* __restrict__ x, const float* __restrict__ weight, const float* __restrict__ keep,
                            ScatterPlanView plan, const int32_t* __restrict__ occ, int64_t n_occ, int64_t C, int64_t N,
                            int hw, float* __restrict__ out, PointNorm norm) {
  for (int64_t c = blockIdx.y; c < C; c += gridDim.y)
    for (int64_t o = blockIdx.x * (int64_t)blockDim.x + threadIdx.x; o < n_occ; o += (int64_t)gridDim.x * blockDim.x) {
      const int key = occ[o], b = key / hw;
      const float* xr = x + (b * C + c) * N;
      double acc = 0;
      for (int32_t j = plan.offsets[key]; j < plan.offsets[key + 1]; ++j) {
        const int32_t n = plan.order[j];
        const double v = norm.apply(c, xr[n]);
        acc += weight ? double(weight[b * N + n]) * v : v;
      }
      out[c * n_occ + o] = static_cast<float>(keep ? double(keep[b]) * acc : acc);
    }
}

// The dynamic shared memory the row kernel may take on this device, set once a process (0 when
// the device cannot be queried: then every row takes the thread-a-cell kernel).
inline size_t row_smem_limit() {
  static const size_t limit = [] {
    int dev = 0, optin = 0;
    if (cudaGetDevice(&dev) != cudaSuccess ||
        cudaDeviceGetAttribute(&optin, cudaDevAttrMaxSharedMemoryPerBlockOptin, dev) != cudaSuccess)
      return size_t(0);
    const size_t statics = kRowWarps * (sizeof(double) + sizeof(bool)) + 1024;  // the kernel's own arrays
    const size_t usable = size_t(optin) > statics ? size_t(optin) - statics : 0;
    if (usable > 48 * 1024 &&
        cudaFuncSetAttribute(cell_sums_rows_k, cudaFuncAttributeMaxDynamicSharedMemorySize, int(usable)) != cudaSuccess)
      return size_t(48 * 1024);
    return usable;
  }();
  return limit;
}

}  // namespace
}  // namespace waffle::kernels::cuda
