// CUDA grid filter on the touched cells (see kernels/grid_filter.h). Every list entry's 9
// neighbours' positions in the other list, every token's cell position and the plan entries'
// cells are tabulated once a plan (grid_tables), shared by the channels and the layers. Then:
// the cell sums a block per (sample, channel) row (grid_filter_cell_sums.cuh); both
// convolutions and their input gradients a thread per list entry and 8 channels; the gather and
// its backward a block per row; the weight sums a block per (part of a list, channel), the parts
// then added in order (double partials, fixed trees: deterministic, no atomics). The cell lists
// come from the plan's offsets by cub::DeviceSelect over flags.
#include <algorithm>
#include <optional>

#include <cub/device/device_select.cuh>
#include <thrust/iterator/counting_iterator.h>

#include "kernels/cuda/check.cuh"
#include "kernels/cuda/grid_filter_cell_sums.cuh"
#include "kernels/cuda/reduce_util.cuh"
#include "kernels/cuda/scratch.cuh"
#include "kernels/device.h"
#include "kernels/grid_filter.h"
#include "kernels/norm.h"
#include "kernels/spatial_mix_train.h"

namespace waffle::kernels::cuda {
namespace {

constexpr int kThreads = 256;

__device__ __forceinline__ bool occupied(const int32_t* offsets, int64_t key) { return offsets[key + 1] > offsets[key]; }

__global__ void cell_flags_k(const int32_t* __restrict__ offsets, int64_t keys, int H, int W, uint8_t* occ,
                             uint8_t* need) {
  const int64_t hw = int64_t(H) * W;
  for (int64_t key = blockIdx.x * (int64_t)blockDim.x + threadIdx.x; key < keys; key += (int64_t)gridDim.x * blockDim.x) {
    const int64_t base = key / hw * hw;
    const int h = static_cast<int>(key % hw / W), v = static_cast<int>(key % W);
    bool near = false;
    for (int r = h - 1; r <= h + 1; ++r)
      for (int q = v - 1; q <= v + 1; ++q)
        near = near || (r >= 0 && r < H && q >= 0 && q < W && occupied(offsets, base + int64_t(r) * W + q));
    occ[key] = occupied(offsets, key);
    need[key] = near;
  }
}

__global__ void positions_k(const int32_t* __restrict__ list, int64_t n, int32_t* __restrict__ at) {
  for (int64_t p = blockIdx.x * (int64_t)blockDim.x + threadIdx.x; p < n; p += (int64_t)gridDim.x * blockDim.x)
    at[list[p]] = static_cast<int32_t>(p);
}

// For each key of a list, the positions in the other list (at_other) of its 9 neighbours, taps
// in row-major order, -1 off that list or off the plane: nb [n][9].
__global__ void neighbour_table_k(const int32_t* __restrict__ keys, int64_t n, const int32_t* __restrict__ at_other,
                                  int H, int W, int32_t* __restrict__ nb) {
  const int64_t hw = int64_t(H) * W;
  for (int64_t p = blockIdx.x * (int64_t)blockDim.x + threadIdx.x; p < n; p += (int64_t)gridDim.x * blockDim.x) {
    const int64_t key = keys[p], base = key / hw * hw;
    const int h = static_cast<int>(key % hw / W), v = static_cast<int>(key % W);
    for (int i = 0; i < 3; ++i)
      for (int j = 0; j < 3; ++j) {
        const int r = h + i - 1, q = v + j - 1;
        nb[p * 9 + 3 * i + j] = r >= 0 && r < H && q >= 0 && q < W ? at_other[base + int64_t(r) * W + q] : -1;
      }
  }
}

// Each token's cell's position in the occupied list.
__global__ void point_cells_k(const int32_t* __restrict__ idx, const int32_t* __restrict__ at_occ, int64_t B,
                              int64_t N, int64_t hw, int32_t* __restrict__ pos) {
  for (int64_t e = blockIdx.x * (int64_t)blockDim.x + threadIdx.x; e < B * N; e += (int64_t)gridDim.x * blockDim.x)
    pos[e] = at_occ[e / N * hw + idx[e]];
}

__device__ __forceinline__ float at(const float* row, int32_t p) { return p >= 0 ? row[p] : 0.f; }

// bias + the row-major 3x3 kernel k over the 9 neighbours nb of a row of values, by rows (the
// CPU kernels' order; an absent neighbour adds 0).
__device__ __forceinline__ float taps(const float* k, float bias, const int32_t* nb, const float* row) {
  float acc = bias;
  for (int i = 0; i < 3; ++i)
    acc += k[3 * i] * at(row, nb[3 * i]) + k[3 * i + 1] * at(row, nb[3 * i + 1]) + k[3 * i + 2] * at(row, nb[3 * i + 2]);
  return acc;
}

// The residual's factors (GridFilterResidual): keep[b] (null: 1) and scale[c].
struct BranchScale {
  const float *scale = nullptr, *keep = nullptr;
};

// spatial_mix_train's backward through BatchNorm, dr = weight gcell[c, pos] formed on the fly.
// One block per row (b, c): the row's sums of dr and dr (x - mean), in double.
__global__ void __launch_bounds__(kThreads) norm_row_sums_k(const float* __restrict__ gcell, const int32_t* __restrict__ pos,
                                                            const float* __restrict__ weight, const float* __restrict__ x,
                                                            const float* __restrict__ mean, int64_t C, int64_t N,
                                                            int64_t n_occ, double* __restrict__ sums) {
  const int64_t row = blockIdx.x, b = row / C, c = row % C;
  const float m = mean[c];
  const float* cells = gcell + c * n_occ;
  double s0 = 0, s1 = 0;
#pragma unroll 4
  for (int64_t n = threadIdx.x; n < N; n += kThreads) {
    const float dr = weight[b * N + n] * cells[pos[b * N + n]];
    s0 += dr;
    s1 += double(dr) * (double(x[row * N + n]) - m);
  }
  s0 = block_sum(s0);
  s1 = block_sum(s1);
  if (threadIdx.x == 0) sums[2 * row] = s0, sums[2 * row + 1] = s1;
}
// One thread per channel, the rows' sums in sample order (kernels/cuda/norm.cu's finalize):
// dgamma, dbeta and coef = (k, a, q) for dx = g + k (dr - a - (x - mean) q).
__global__ void norm_coef_k(const double* __restrict__ sums, int64_t B, int64_t C, double M,
                            const float* __restrict__ gamma, const float* __restrict__ invstd, float* dgamma,
                            float* dbeta, float* __restrict__ coef) {
  const int64_t c = blockIdx.x * int64_t(blockDim.x) + threadIdx.x;
  if (c >= C) return;
  double sdy = 0, sdy_xc = 0;
  for (int64_t b = 0; b < B; ++b) sdy += sums[2 * (b * C + c)], sdy_xc += sums[2 * (b * C + c) + 1];
  const double is = invstd[c], sdy_xhat = sdy_xc * is;
  if (dgamma) dgamma[c] = float(sdy_xhat);
  if (dbeta) dbeta[c] = float(sdy);
  coef[c] = float(double(gamma[c]) * is);
  coef[C + c] = float(sdy / M);
  coef[2 * C + c] = float(sdy_xhat / M * is);
}
__global__ void norm_dx_k(const float* __restrict__ g, const float* __restrict__ gcell, const int32_t* __restrict__ pos,
                          const float* __restrict__ weight, const float* __restrict__ x, const float* __restrict__ mean,
                          const float* __restrict__ coef, int64_t C, int64_t N, int64_t n_occ, float* __restrict__ dx) {
  const int64_t row = blockIdx.x, b = row / C, c = row % C;
  const float m = mean[c], k = coef[c], a = coef[C + c], q = coef[2 * C + c];
  const float* cells = gcell + c * n_occ;
#pragma unroll 4
  for (int64_t n = threadIdx.x; n < N; n += blockDim.x) {
    const float dr = weight[b * N + n] * cells[pos[b * N + n]];
    dx[row * N + n] = g[row * N + n] + k * (dr - a - (x[row * N + n] - m) * q);
  }
}

// One block per channel, with the residual folded in: scale's gradient from gk = the cells' sums
// of keep g, without forming the branch (dw2's output) at the cells: sum_o branch gk =
// sum_p hidden ghid + b2 sum_o gk, ghid = (hidden > 0) (w2's flipped taps of gk) at the needed
// cells (the taps' adjoint; hidden >= 0, so the mask changes nothing of the sum).
__global__ void __launch_bounds__(kThreads) residual_scale_grad_k(const float* __restrict__ hidden,
                                                                  const float* __restrict__ ghid, int64_t n_need,
                                                                  const float* __restrict__ gk, int64_t n_occ,
                                                                  const float* __restrict__ b2,
                                                                  float* __restrict__ dscale) {
  const int64_t c = blockIdx.x;
  double dot = 0, sum = 0;
  for (int64_t p = threadIdx.x; p < n_need; p += kThreads) dot += double(hidden[c * n_need + p]) * ghid[c * n_need + p];
  for (int64_t o = threadIdx.x; o < n_occ; o += kThreads) sum += gk[c * n_occ + o];
  dot = block_sum(dot);
  sum = block_sum(sum);
  if (threadIdx.x == 0) dscale[c] = static_cast<float>(dot + (b2 ? double(b2[c]) * sum : 0.0));
}

// Per (c, p) of a list: out = taps of kernel w (flipped when `flip`) over the values `in`
// [C, n_in] through the list's neighbour table nb, plus bias; relu (forward) or masked by
// mask > 0 (backward) when given, then times out_scale[c] when given. A thread per entry p and
// kTapChannels channels: the entry's 9 neighbours are loaded once for those channels, their
// kernels from shared memory.
constexpr int kTapChannels = 8;
__global__ void list_taps_k(const int32_t* __restrict__ nb, int64_t n, const float* __restrict__ w,
                            const float* __restrict__ bias, bool flip, const float* __restrict__ in, int64_t n_in,
                            int64_t C, bool relu, const float* __restrict__ mask, float* __restrict__ out,
                            const float* __restrict__ out_scale = nullptr) {
  __shared__ float k[kTapChannels][9], kb[kTapChannels], ks[kTapChannels];
  const int64_t c0 = int64_t(blockIdx.y) * kTapChannels;
  const int cn = C - c0 < kTapChannels ? int(C - c0) : kTapChannels;
  if (threadIdx.x < cn * 9) {
    const int i = threadIdx.x / 9, t = threadIdx.x % 9;
    k[i][t] = w[(c0 + i) * 9 + (flip ? 8 - t : t)];
  }
  if (threadIdx.x < cn) {
    kb[threadIdx.x] = bias ? bias[c0 + threadIdx.x] : 0.f;
    ks[threadIdx.x] = out_scale ? out_scale[c0 + threadIdx.x] : 1.f;
  }
  __syncthreads();
  for (int64_t p = blockIdx.x * (int64_t)blockDim.x + threadIdx.x; p < n; p += (int64_t)gridDim.x * blockDim.x) {
    int32_t q[9];
    for (int t = 0; t < 9; ++t) q[t] = nb[p * 9 + t];
    for (int i = 0; i < cn; ++i) {
      const int64_t c = c0 + i, e = c * n + p;
      float v = taps(k[i], kb[i], q, in + c * n_in);
      if (relu) v = v > 0.f ? v : 0.f;
      if (mask) v = mask[e] > 0.f ? v : 0.f;
      out[e] = out_scale ? ks[i] * v : v;
    }
  }
}

// Per token: y = scale[token] * cells[c, pos[token]] (scale null: 1); with `by` on,
// y = res + by(cells[c, pos[token]]) (res null: no residual). A block per (b, c) row, its threads
// over the row's tokens: the row's factors once, and the sample's cells of channel c stay in L1.
__global__ void to_points_k(const float* __restrict__ cells, const int32_t* __restrict__ pos,
                            const float* __restrict__ scale, int64_t C, int64_t N, int64_t n_occ,
                            float* __restrict__ y, BranchScale by = {}, const float* __restrict__ res = nullptr) {
  const int64_t row = blockIdx.x, b = row / C, c = row % C;
  const float* cr = cells + c * n_occ;
  const int32_t* pr = pos + b * N;
  const float* sr = scale ? scale + b * N : nullptr;
  const float kb = by.keep ? by.keep[b] : 1.f, sc = by.scale ? by.scale[c] : 1.f;
#pragma unroll 4
  for (int64_t n = threadIdx.x; n < N; n += blockDim.x) {
    const float v = cr[pr[n]];
    if (by.scale) {
      const float u = kb * (sc * v);  // the CPU's order
      y[row * N + n] = res ? res[row * N + n] + u : u;
    } else {
      y[row * N + n] = sr ? sr[n] * v : v;
    }
  }
}

// dw[c, t] = sum_p dout[c, p] in[c, nb[p][t]], db[c] = sum_p dout[c, p]: a block per (part of the
// list, channel) sums its part in double by a fixed tree into partial[c][part][10]; then one
// thread per (c, t) adds the parts in order (deterministic, no atomics), times scale[c] if given.
__global__ void __launch_bounds__(kThreads) weight_sums_k(const float* __restrict__ dout, int64_t n,
                                                          const int32_t* __restrict__ nb, const float* __restrict__ in,
                                                          int64_t n_in, double* __restrict__ partial) {
  __shared__ double red[10][kThreads];
  const int64_t part = blockIdx.x, parts = gridDim.x, c = blockIdx.y;
  const int64_t chunk = (n + parts - 1) / parts, start = part * chunk, end = min(n, start + chunk);
  const float* row = in + c * n_in;
  double acc[10] = {};
  for (int64_t p = start + threadIdx.x; p < end; p += kThreads) {
    const double d = dout[c * n + p];
    acc[9] += d;
    for (int t = 0; t < 9; ++t) acc[t] += d * double(at(row, nb[p * 9 + t]));
  }
  for (int t = 0; t < 10; ++t) red[t][threadIdx.x] = acc[t];
  __syncthreads();
  for (int s = kThreads / 2; s > 0; s /= 2) {
    if (threadIdx.x < s)
      for (int t = 0; t < 10; ++t) red[t][threadIdx.x] += red[t][threadIdx.x + s];
    __syncthreads();
  }
  if (threadIdx.x < 10) partial[(c * parts + part) * 10 + threadIdx.x] = red[threadIdx.x][0];
}
__global__ void weight_sums_finalize_k(const double* __restrict__ partial, int64_t parts, int64_t C,
                                       const float* __restrict__ scale, float* __restrict__ dw,
                                       float* __restrict__ db) {
  const int64_t e = blockIdx.x * int64_t(blockDim.x) + threadIdx.x, c = e / 10, t = e % 10;
  if (c >= C) return;
  double acc = 0;
  for (int64_t part = 0; part < parts; ++part) acc += partial[(c * parts + part) * 10 + t];
  if (scale) acc *= double(scale[c]);
  if (t < 9 && dw) dw[c * 9 + t] = static_cast<float>(acc);
  if (t == 9 && db) db[c] = static_cast<float>(acc);
}

// The plan's tables (grid_tables) and, only when a weight is given, the plan entries' weights
// (in the scratch's tail).
struct Tables {
  const int32_t *need_nb, *occ_nb, *pos, *ent_o;
  float* ent_w;
};

void fill_tables(const GridCells& gc, const int32_t* idx, const ScatterPlanView& plan, int64_t B, int64_t N, int H,
                 int W, int32_t* need_nb, int32_t* occ_nb, int32_t* pos, int32_t* ent_o, cudaStream_t cs) {
  if (gc.n_need > 0)
    neighbour_table_k<<<grid_for(gc.n_need, kThreads), kThreads, 0, cs>>>(gc.need, gc.n_need, gc.at_occ, H, W, need_nb);
  neighbour_table_k<<<grid_for(gc.n_occ, kThreads), kThreads, 0, cs>>>(gc.occ, gc.n_occ, gc.at_need, H, W, occ_nb);
  point_cells_k<<<grid_for(B * N, kThreads), kThreads, 0, cs>>>(idx, gc.at_occ, B, N, int64_t(H) * W, pos);
  plan_entries_k<<<grid_for(gc.n_occ, kThreads), kThreads, 0, cs>>>(plan, gc.occ, gc.n_occ, ent_o);
  WAFFLE_CUDA_LAUNCH_CHECK("grid_filter_tables");
}

Tables tables(const GridCells& gc, const GridFilterShape& s, const ScatterPlanView& plan, const float* weight,
              float* scratch_tail, cudaStream_t cs) {
  WAFFLE_CHECK(gc.need_nb && gc.occ_nb && gc.pos && gc.ent_o,
               "grid_filter (CUDA): the cells have no tables; make them once a plan with kernels::cuda::grid_tables");
  const Tables t{gc.need_nb, gc.occ_nb, gc.pos, gc.ent_o, scratch_tail};
  if (weight) {
    entry_weights_k<<<grid_for(s.B * s.N, kThreads), kThreads, 0, cs>>>(t.ent_o, gc.occ, plan.order, weight, s.B * s.N,
                                                                       s.N, int(s.H * s.W), t.ent_w);
    WAFFLE_CUDA_LAUNCH_CHECK("grid_filter entry weights");
  }
  return t;
}

size_t align_up(size_t b) { return (b + 255) & ~size_t(255); }

unsigned blocks(int64_t n) { return grid_for(n, kThreads); }
// n list entries along x, `rows` (channels, or groups of them) along y: no division an element.
dim3 plane(int64_t n, int64_t rows) {
  return dim3(std::max(1u, std::min(blocks(n), 65535u)), unsigned(std::clamp<int64_t>(rows, 1, 65535)));
}

// list_taps_k's grid: the entries along x, kTapChannels channels a block along y.
dim3 taps_grid(int64_t n, int64_t C) {
  const int64_t groups = (C + kTapChannels - 1) / kTapChannels;
  WAFFLE_CHECK(groups <= 65535, "grid_filter (CUDA): ", C, " channels exceed the taps' grid");
  return plane(n, groups);
}

// A block a (b, c) row.
unsigned rows(const GridFilterShape& s) {
  WAFFLE_CHECK(s.B * s.C < (int64_t(1) << 31), "grid_filter (CUDA): ", s.B * s.C, " rows exceed one grid");
  return unsigned(s.B * s.C);
}

// out [C, n_occ] = the cell sums of x (grid_filter_cell_sums.cuh): a block a row when the row
// fits in shared memory (weight null: 1, and tables() had none; keep null: 1).
void cell_sums(const float* x, const float* weight, const float* keep, const ScatterPlanView& plan,
               const GridCells& gc, const Tables& t, const GridFilterShape& s, float* out, PointNorm norm,
               cudaStream_t cs) {
  const size_t row_bytes = sizeof(float) * size_t(s.N);
  if (row_bytes <= row_smem_limit())
    cell_sums_rows_k<<<rows(s), kRowThreads, row_bytes, cs>>>(
        x, t.ent_o, weight ? t.ent_w : nullptr, keep, plan, s.C, s.N, int(s.H * s.W), gc.n_occ, out, norm);
  else
    cell_sums_k<<<plane(gc.n_occ, s.C), kThreads, 0, cs>>>(x, weight, keep, plan, gc.occ, gc.n_occ, s.C, s.N,
                                                             int(s.H * s.W), out, norm);
  WAFFLE_CUDA_LAUNCH_CHECK("grid_filter cell_sums");
}

// A convolution's weight sums over its output list of n (weight_sums_k, in parts of ~4096),
// times scale[c] when given.
void weight_sums(const float* dout, int64_t n, const int32_t* nb, const float* in, int64_t n_in, int64_t C,
                 const float* scale, float* dw, float* db, Stream st) {
  WAFFLE_CHECK(C <= 65535, "grid_filter (CUDA): ", C, " channels exceed the weight sums' grid (65535)");
  const int64_t parts = std::clamp<int64_t>(n / 4096, 1, 64);
  const Scratch partial(sizeof(double) * C * parts * 10, st);
  const dim3 parts_by_channel(unsigned(parts), unsigned(C), 1);
  weight_sums_k<<<parts_by_channel, kThreads, 0, as_cuda(st)>>>(dout, n, nb, in, n_in, partial.as<double>());
  weight_sums_finalize_k<<<blocks(C * 10), kThreads, 0, as_cuda(st)>>>(partial.as<double>(), parts, C, scale, dw,
                                                                       db);
  WAFFLE_CUDA_LAUNCH_CHECK("grid_filter weight_sums");
}

}  // namespace

GridCells grid_cells(const int32_t* offsets, int64_t B, int64_t H, int64_t W, int32_t* occ, int32_t* need,
                     int32_t* at_occ, int32_t* at_need, Stream st) {
  const int64_t keys = B * H * W;
  WAFFLE_CHECK(keys < (int64_t(1) << 31), "grid_filter (CUDA): ", B, " x ", H, " x ", W, " cells exceed int32 keys");
  cudaStream_t s = as_cuda(st);
  const int n32 = static_cast<int>(keys);
  size_t select_bytes = 0;
  thrust::counting_iterator<int32_t> counting(0);
  WAFFLE_CUDA_CHECK(cub::DeviceSelect::Flagged(nullptr, select_bytes, counting, (const uint8_t*)nullptr,
                                               (int32_t*)nullptr, (int64_t*)nullptr, n32, s));
  const size_t fb = align_up(size_t(keys)), cb = align_up(2 * sizeof(int64_t));
  const Scratch scratch(2 * fb + cb + select_bytes, st);
  char* base = scratch.as<char>();
  uint8_t *occ_flag = reinterpret_cast<uint8_t*>(base), *need_flag = occ_flag + fb;
  int64_t* counts = reinterpret_cast<int64_t*>(base + 2 * fb);
  void* temp = base + 2 * fb + cb;
  int64_t host[2] = {0, 0};
  cell_flags_k<<<blocks(keys), kThreads, 0, s>>>(offsets, keys, int(H), int(W), occ_flag, need_flag);
  WAFFLE_CUDA_LAUNCH_CHECK("grid_cells_flags");
  WAFFLE_CUDA_CHECK(cub::DeviceSelect::Flagged(temp, select_bytes, counting, occ_flag, occ, counts, n32, s));
  WAFFLE_CUDA_CHECK(cub::DeviceSelect::Flagged(temp, select_bytes, counting, need_flag, need, counts + 1, n32, s));
  memcpy_d2h(host, counts, sizeof host, st);
  memset_async(at_occ, 0xff, size_t(keys) * sizeof(int32_t), st);  // -1
  memset_async(at_need, 0xff, size_t(keys) * sizeof(int32_t), st);
  if (host[0] > 0) positions_k<<<blocks(host[0]), kThreads, 0, s>>>(occ, host[0], at_occ);
  if (host[1] > 0) positions_k<<<blocks(host[1]), kThreads, 0, s>>>(need, host[1], at_need);
  WAFFLE_CUDA_LAUNCH_CHECK("grid_cells_positions");
  return {occ, need, at_occ, at_need, host[0], host[1]};
}

int64_t grid_tables_ints(const GridCells& cells, int64_t B, int64_t N) {
  return 9 * (cells.n_occ + cells.n_need) + 2 * B * N;
}

void grid_tables(GridCells& cells, const int32_t* idx, const ScatterPlanView& plan, int64_t B, int64_t N, int64_t H,
                 int64_t W, int32_t* out, Stream st) {
  int32_t *need_nb = out, *occ_nb = need_nb + cells.n_need * 9, *pos = occ_nb + cells.n_occ * 9, *ent_o = pos + B * N;
  if (cells.n_occ > 0) fill_tables(cells, idx, plan, B, N, int(H), int(W), need_nb, occ_nb, pos, ent_o, as_cuda(st));
  cells.need_nb = need_nb, cells.occ_nb = occ_nb, cells.pos = pos, cells.ent_o = ent_o;
}

// The values ([C, n_occ] and, for the backward, [C, n_need]), then the plan entries' weights.
int64_t grid_filter_scratch_floats(const GridFilterShape& s, const GridCells& cells) {
  return s.C * (cells.n_occ + cells.n_need) + s.B * s.N;
}

namespace {

void filter_fwd(const float* x, const ScatterPlanView& plan, const float* weight, const float* w1,
                const float* b1, const float* w2, const float* b2, const GridCells& gc, const GridFilterShape& s,
                float* grid, float* hidden, float* y, float* scratch, Stream st, const GridFilterResidual<float>& res,
                PointNorm norm) {
  if (s.B * s.C * s.N == 0 || gc.n_occ == 0) return;
  cudaStream_t cs = as_cuda(st);
  float* out = scratch;  // [C, n_occ]
  const Tables t = tables(gc, s, plan, weight, scratch + s.C * (gc.n_occ + gc.n_need), cs);
  cell_sums(x, weight, nullptr, plan, gc, t, s, grid, norm, cs);
  if (gc.n_need > 0)
    list_taps_k<<<taps_grid(gc.n_need, s.C), kThreads, 0, cs>>>(t.need_nb, gc.n_need, w1, b1, false, grid, gc.n_occ,
                                                              s.C, true, nullptr, hidden);
  list_taps_k<<<taps_grid(gc.n_occ, s.C), kThreads, 0, cs>>>(t.occ_nb, gc.n_occ, w2, b2, false, hidden, gc.n_need, s.C,
                                                           false, nullptr, out);
  to_points_k<<<rows(s), kThreads, 0, cs>>>(out, t.pos, nullptr, s.C, s.N, gc.n_occ, y,
                                             BranchScale{res.scale, res.keep}, res.res);
  WAFFLE_CUDA_LAUNCH_CHECK("grid_filter_fwd");
}

// spatial_mix_train's BatchNorm in backward: with it, the filter's input gradient at the cells
// goes through the norm into dx = g + bn's dx (the residual's path and the norm's).
struct NormBackward {
  const float *g, *x, *mean, *invstd, *gamma;
  float *dgamma, *dbeta;
};

void norm_bwd(const NormBackward& nb, const float* gcell, const int32_t* pos, const float* weight,
              const GridFilterShape& s, int64_t n_occ, float* dx, Stream st) {
  WAFFLE_CHECK(s.B * s.C < (int64_t(1) << 31), "spatial_mix_train (CUDA): ", s.B * s.C, " rows exceed one grid");
  cudaStream_t cs = as_cuda(st);
  const Scratch sums_buf(sizeof(double) * 2 * s.B * s.C, st), coef_buf(sizeof(float) * 3 * s.C, st);
  double* sums = sums_buf.as<double>();
  float* coef = coef_buf.as<float>();
  const unsigned rows = unsigned(s.B * s.C);
  norm_row_sums_k<<<rows, kThreads, 0, cs>>>(gcell, pos, weight, nb.x, nb.mean, s.C, s.N, n_occ, sums);
  norm_coef_k<<<blocks(s.C), kThreads, 0, cs>>>(sums, s.B, s.C, double(s.B * s.N), nb.gamma, nb.invstd, nb.dgamma,
                                                nb.dbeta, coef);
  if (dx) norm_dx_k<<<rows, kThreads, 0, cs>>>(nb.g, gcell, pos, weight, nb.x, nb.mean, coef, s.C, s.N, n_occ, dx);
  WAFFLE_CUDA_LAUNCH_CHECK("spatial_mix_train_bwd (norm)");
}

// hidden null: made again from grid (b1 needed), as the forward made it, for the pass.
void filter_bwd(const float* g, const ScatterPlanView& plan, const float* weight, const float* w1,
                const float* b1, const float* w2, const GridCells& gc, const GridFilterShape& s, const float* grid,
                const float* hidden, float* gx, float* gw1, float* gb1, float* gw2, float* gb2, float* scratch, Stream st,
                const GridFilterResidual<float>& res, const NormBackward* nb) {
  if (s.B * s.C * s.N == 0 || gc.n_occ == 0) {  // no points: the weight gradients are sums over none
    for (float* d : {gw1, gw2})
      if (d) memset_async(d, 0, sizeof(float) * 9 * s.C, st);
    for (float* d : {gb1, gb2, res.dscale, nb ? nb->dgamma : nullptr, nb ? nb->dbeta : nullptr})
      if (d) memset_async(d, 0, sizeof(float) * s.C, st);
    return;
  }
  cudaStream_t cs = as_cuda(st);
  float* gout = scratch;                   // [C, n_occ], then dw1's input gradient
  float* ghid = scratch + s.C * gc.n_occ;  // [C, n_need]
  const Tables t = tables(gc, s, plan, nullptr, scratch + s.C * (gc.n_occ + gc.n_need), cs);
  std::optional<Scratch> made;  // the hidden layer made again
  if (!hidden) {
    made.emplace(sizeof(float) * s.C * gc.n_need, st);
    list_taps_k<<<taps_grid(gc.n_need, s.C), kThreads, 0, cs>>>(t.need_nb, gc.n_need, w1, b1, false, grid, gc.n_occ,
                                                              s.C, true, nullptr, made->as<float>());
    hidden = made->as<float>();
  }
  // With the residual folded in, the branch's gradient is keep[b] scale[c] g: the cells sum
  // keep g (gk), and scale[c], every gradient below being linear in gk, is applied at the
  // outputs (the weight sums, the input gradient's taps); scale's own gradient comes from gk and
  // the hidden layer's gradient (no [B, C, N] pass, no branch formed at the cells).
  const float* sc = res.on() ? res.scale : nullptr;
  cell_sums(g, nullptr, res.on() ? res.keep : nullptr, plan, gc, t, s, gout, PointNorm{}, cs);
  if (gw2 || gb2)
    weight_sums(gout, gc.n_occ, t.occ_nb, hidden, gc.n_need, s.C, sc, gw2, gb2, st);
  const bool to_input = gx || nb;  // the filter's input gradient wanted (the norm's sums need it)
  const bool want_dscale = res.on() && res.dscale;
  if ((to_input || gw1 || gb1 || want_dscale) && gc.n_need > 0)
    list_taps_k<<<taps_grid(gc.n_need, s.C), kThreads, 0, cs>>>(t.need_nb, gc.n_need, w2, nullptr, true, gout, gc.n_occ,
                                                                 s.C, false, hidden, ghid);
  if (want_dscale) {
    residual_scale_grad_k<<<unsigned(s.C), kThreads, 0, cs>>>(hidden, ghid, gc.n_need, gout, gc.n_occ, res.b2,
                                                               res.dscale);
    WAFFLE_CUDA_LAUNCH_CHECK("grid_filter_bwd (scale)");
  }
  if ((gw1 || gb1) && gc.n_need > 0)
    weight_sums(ghid, gc.n_need, t.need_nb, grid, gc.n_occ, s.C, sc, gw1, gb1, st);
  if (to_input && gc.n_need > 0) {
    list_taps_k<<<taps_grid(gc.n_occ, s.C), kThreads, 0, cs>>>(t.occ_nb, gc.n_occ, w1, nullptr, true, ghid, gc.n_need,
                                                               s.C, false, nullptr, gout, sc);
    if (nb)
      norm_bwd(*nb, gout, t.pos, weight, s, gc.n_occ, gx, st);
    else
      to_points_k<<<rows(s), kThreads, 0, cs>>>(gout, t.pos, weight, s.C, s.N, gc.n_occ, gx);
  }
  WAFFLE_CUDA_LAUNCH_CHECK("grid_filter_bwd");
}

}  // namespace

void grid_filter_fwd(const float* x, const int32_t* /*idx: in the cells' tables*/, const ScatterPlanView& plan,
                     const float* weight, const float* w1, const float* b1, const float* w2, const float* b2,
                     const GridCells& gc, const GridFilterShape& s, float* grid, float* hidden, float* y,
                     float* scratch, Stream st, const GridFilterResidual<float>& res) {
  filter_fwd(x, plan, weight, w1, b1, w2, b2, gc, s, grid, hidden, y, scratch, st, res, PointNorm{});
}

void grid_filter_bwd(const float* g, const int32_t* /*idx: in the cells' tables*/, const ScatterPlanView& plan,
                     const float* weight, const float* w1, const float* w2, const GridCells& gc,
                     const GridFilterShape& s, const float* grid, const float* hidden, float* gx, float* gw1,
                     float* gb1, float* gw2, float* gb2, float* scratch, Stream st,
                     const GridFilterResidual<float>& res) {
  filter_bwd(g, plan, weight, w1, nullptr, w2, gc, s, grid, hidden, gx, gw1, gb1, gw2, gb2, scratch, st, res, nullptr);
}

void spatial_mix_train_fwd(const float* x, const int32_t* /*idx: in the cells' tables*/, const ScatterPlanView& plan,
                           const float* weight, const SpatialMixTrainParams<float>& p, const GridCells& gc,
                           const GridFilterShape& s, float* grid, float* hidden, float* y, float* save_mean,
                           float* save_invstd, float* scratch, Stream st) {
  const BatchNormParams bp = batch_norm_training(s.B, s.C, s.N, p.momentum, p.eps);
  {  // the statistics only: the cell sums normalize as they read
    const Scratch ws(sizeof(double) * batch_norm_workspace_doubles(bp), st);
    batch_norm_fwd(x, p.bn_weight, p.bn_bias, p.running_mean, p.running_var, nullptr, save_mean, save_invstd, bp,
                   ws.as<double>(), st);
  }
  filter_fwd(x, plan, weight, p.w1, p.b1, p.w2, p.b2, gc, s, grid, hidden, y, scratch, st,
             GridFilterResidual<float>{x, p.scale, p.keep}, PointNorm{save_mean, save_invstd, p.bn_weight, p.bn_bias});
}

void spatial_mix_train_bwd(const float* g, const float* x, const int32_t* /*idx: in the cells' tables*/,
                           const ScatterPlanView& plan, const float* weight, const SpatialMixTrainParams<float>& p,
                           const GridCells& gc, const GridFilterShape& s, const float* grid, const float* save_mean,
                           const float* save_invstd, const SpatialMixTrainGrads<float>& d, float* scratch, Stream st) {
  const NormBackward nb{g, x, save_mean, save_invstd, p.bn_weight, d.dbn_weight, d.dbn_bias};
  filter_bwd(g, plan, weight, p.w1, p.b1, p.w2, gc, s, grid, nullptr, d.dx, d.dw1, d.db1, d.dw2, d.db2, scratch, st,
             GridFilterResidual<float>{nullptr, p.scale, p.keep, p.b2, d.dscale}, &nb);
}

}  // namespace waffle::kernels::cuda
