// Indexing kernels: gather along the last dim, scatter-add into cells through a sorted plan,
// and max over the neighbourhood dim.
// Shapes: gather x [B, C, M], idx [B, P] (int32 in [0, M)), y [B, C, P];
//         scatter x [B, C, N], idx [B, N] (int32 in [0, cells)), y [B, C, cells];
//         max_k x [B, C, N, K] -> y [B, C, N] (rows = B*C*N, K contiguous).
// Determinism: nothing uses float atomics. A ScatterPlan lists, per batch, the points sorted
// by cell (stable, so ascending point index inside a cell) with CSR offsets; every cell then
// sums its own segment in that fixed order. The same plan serves scatter_add forward and the
// backward of gather (a gather's gradient is a scatter-add over the same index), and since
// cell indices do not change between layers it can be built once per scan and reused.
// Parallelization:
//   cpu  - OpenMP over (b, c) rows; the plan is a counting sort per batch; sums in double.
//   cuda - gather: threads over p (coalesced idx reads and y writes), each thread loops over a
//          group of channels so the random reads of x stay within rows that sit in L2.
//          scatter: a warp covers 32 consecutive cells of one channel (coalesced y writes) and
//          each lane sums its cell's segment in plan order; channel groups are the slow grid
//          dim so concurrently running blocks share the same few channel rows in L2.
//          plan: keys b*cells + idx, cub::DeviceRadixSort (stable) of (key, n), offsets by
//          binary search of every key. max_k: one thread per row (float4 loads when K % 4 == 0),
//          backward one thread per element of dx.
// Bounds: CPU callers validate indices first (scatter_plan_build reports the first bad one).
// CUDA kernels never read outside x: an out-of-range index yields 0 and records its flat
// position in *bad (atomicMin on an unsigned 64-bit word the caller set to all ones; integer
// atomics give the same result on every run).
#pragma once
#include <cstdint>

#include "kernels/common.h"

namespace waffle::kernels {

struct GatherShape {
  int64_t B = 1, C = 1, M = 1, P = 1;  // x [B, C, M], idx [B, P], y [B, C, P]
};

// Points of each batch sorted by cell, as CSR. Pointers are host or device memory.
//   order   [B*N]        point index n (0..N-1 within its batch), sorted by (b, cell, n)
//   offsets [B*cells+1]  cell c of batch b owns order[offsets[b*cells + c] .. offsets[b*cells + c + 1])
// B*N and B*cells + 1 must fit in int32.
struct ScatterPlanView {
  const int32_t* order = nullptr;
  const int32_t* offsets = nullptr;
  int64_t B = 1, N = 1, cells = 1;
};

struct MaxKShape {
  int64_t rows = 1, K = 1;  // rows = B*C*N
};

// Sentinel for the CUDA bad-index word: set it to this (all bytes 0xff) before a launch.
constexpr uint64_t kNoBadIndex = ~uint64_t(0);

namespace cpu {
// Returns -1 when every idx is in [0, limit), else the flat position of the first that is not.
int64_t index_first_out_of_range(const int32_t* idx, int64_t n, int64_t limit);
// y[b, c, p] = w[b, p] * x[b, c, idx[b, p]] (w == nullptr means 1). idx must be in range.
template <class T> void gather_fwd(const T* x, const int32_t* idx, const T* w, T* y, GatherShape sh);
// Builds order [B*N] and offsets [B*cells + 1] from idx [B, N] (counting sort, stable).
// Returns -1, or the flat position of the first out-of-range index (outputs then undefined).
int64_t scatter_plan_build(const int32_t* idx, int64_t B, int64_t N, int64_t cells, int32_t* order,
                           int32_t* offsets);
// y[b, c, cell] = sum over the cell's segment of w[b, n] * x[b, c, n] (w == nullptr means 1);
// empty cells get 0.
template <class T> void scatter_add_fwd(const T* x, ScatterPlanView plan, const T* w, T* y, int64_t C);
// y[r] = max_k x[r, k]; arg[r] = the first k reaching it (NaN wins, as in PyTorch); arg may be null.
template <class T> void max_k_fwd(const T* x, T* y, int32_t* arg, MaxKShape sh);
// dx[r, k] = (k == arg[r]) ? dy[r] : 0.
template <class T> void max_k_bwd(const T* dy, const int32_t* arg, T* dx, MaxKShape sh);
// y[b, n] = the first c with the largest x[b, c, n] (NaN wins, as max_k): labels from logits.
template <class T> void argmax_channels(const T* x, int32_t* y, int64_t B, int64_t C, int64_t N);
}  // namespace cpu

namespace cuda {
// Same contracts as cpu::, float only, asynchronous on the stream. `bad` (device, may be
// null) receives the smallest flat position of an out-of-range index; that element reads 0.
void gather_fwd(const float* x, const int32_t* idx, const float* w, float* y, GatherShape sh,
                uint64_t* bad, Stream st);
// order and offsets are device buffers of B*N and B*cells + 1 int32. Scratch (keys, sort
// workspace) comes from the stream-ordered pool and is released on the stream.
void scatter_plan_build(const int32_t* idx, int64_t B, int64_t N, int64_t cells, int32_t* order,
                        int32_t* offsets, uint64_t* bad, Stream st);
void scatter_add_fwd(const float* x, ScatterPlanView plan, const float* w, float* y, int64_t C, Stream st);
// The spatial mix's two ends. scatter_affine: each point contributes w[b, n] * (x[b, c, n] *
// scale[c] + shift[c]) (the folded BatchNorm). gather_add: y = res + gather (res [B, C, P]).
void scatter_affine_fwd(const float* x, ScatterPlanView plan, const float* w, const float* scale,
                        const float* shift, float* y, int64_t C, Stream st);
void gather_add_fwd(const float* x, const int32_t* idx, const float* w, const float* res, float* y,
                    GatherShape sh, uint64_t* bad, Stream st);
// The per-point weight of a per-cell mean: w[b, n] = occ[b, n] / (count[b, idx[b, n]] + 1e-6),
// count [B, cells] the per-cell sums of occ (idx must be in range: a plan's is).
void cell_mean_weights(const float* occ, const int32_t* idx, const float* count, float* w, int64_t B, int64_t N,
                       int64_t cells, Stream st);
void max_k_fwd(const float* x, float* y, int32_t* arg, MaxKShape sh, Stream st);
void max_k_bwd(const float* dy, const int32_t* arg, float* dx, MaxKShape sh, Stream st);
void argmax_channels(const float* x, int32_t* y, int64_t B, int64_t C, int64_t N, Stream st);
}  // namespace cuda

}  // namespace waffle::kernels
