// CUDA channels-last spatial mix (see kernels/fused_last.h): three passes over
// x [B, N, C] and the grids [B, H, W, C], consecutive threads on consecutive channels (16-byte
// vectors when C allows: 4 floats or 8 halves; 1 in the convolutions), so every access is a
// coalesced row segment:
//   1. scatter_chunks_last: w * (x * scale + shift) summed per cell, a warp per fixed chunk of
//      the plan's order (balanced), parts of cells cut by chunks summed by the chunk that
//      completes them;
//   2. dw3x3_pair_tile: both convolutions and the ReLU on 8 x 8 tiles in shared memory;
//   3. gather_add_last: a thread per point and V channels, y = x + filtered[cell].
// Storage is float or half (Storage::F16: tokens and grids rounded to fp16 once per pass);
// arithmetic is fp32. Every output element is summed in a fixed order: bitwise reproducible.
#include <cuda_fp16.h>

#include <algorithm>
#include <atomic>
#include <cstdlib>
#include <cstring>
#include <type_traits>

#include "kernels/cuda/check.cuh"
#include "kernels/cuda/pdl.cuh"
#include "kernels/env_switch.h"
#include "kernels/fused_last.h"
#include "kernels/index.h"

namespace waffle::kernels::cuda {
namespace {

constexpr int kThreads = 256;
constexpr int64_t kMaxBlocks = 4096;  // grid-stride beyond

// V consecutive elements of storage type T to and from fp32 registers, in one access of
// V * sizeof(T) bytes (p aligned to it): float x 1, 2, 4 or half x 1, 2, 8.
template <class T, int V>
__device__ __forceinline__ void load(const T* p, float (&v)[V]) {
  if constexpr (V == 1) {
    v[0] = static_cast<float>(p[0]);
  } else if constexpr (sizeof(T) == 4 && V == 2) {
    const float2 q = *reinterpret_cast<const float2*>(p);
    v[0] = q.x, v[1] = q.y;
  } else if constexpr (sizeof(T) == 4) {
    static_assert(V == 4);
    const float4 q = *reinterpret_cast<const float4*>(p);
    v[0] = q.x, v[1] = q.y, v[2] = q.z, v[3] = q.w;
  } else if constexpr (V == 2) {
    const float2 f = __half22float2(*reinterpret_cast<const __half2*>(p));
    v[0] = f.x, v[1] = f.y;
  } else {
    static_assert(V == 8);
    const uint4 q = *reinterpret_cast<const uint4*>(p);
    const __half2* h = reinterpret_cast<const __half2*>(&q);
#pragma unroll
    for (int i = 0; i < 4; ++i) {
      const float2 f = __half22float2(h[i]);
      v[2 * i] = f.x, v[2 * i + 1] = f.y;
    }
  }
}
template <class T, int V>
__device__ __forceinline__ void store(T* p, const float (&v)[V]) {
  if constexpr (V == 1) {
    p[0] = static_cast<T>(v[0]);
  } else if constexpr (sizeof(T) == 4 && V == 2) {
    *reinterpret_cast<float2*>(p) = make_float2(v[0], v[1]);
  } else if constexpr (sizeof(T) == 4) {
    *reinterpret_cast<float4*>(p) = make_float4(v[0], v[1], v[2], v[3]);
  } else if constexpr (V == 2) {
    *reinterpret_cast<__half2*>(p) = __floats2half2_rn(v[0], v[1]);
  } else {
    uint4 q;
    __half2* h = reinterpret_cast<__half2*>(&q);
#pragma unroll
    for (int i = 0; i < 4; ++i) h[i] = __floats2half2_rn(v[2 * i], v[2 * i + 1]);
    *reinterpret_cast<uint4*>(p) = q;
  }
}

// V consecutive elements kept in their storage type (f16 rows in half the registers).
template <class T, int V>
struct alignas(sizeof(T) * V) Packed {
  T e[V];
};

// The scatter, balanced: cells are uneven (scan 00/000000: up to 175 points in a cell of the
// 250 x 250 plane, 693 in a 250 x 12 one, and a warp per cell waits on each of its points' loads
// in turn), so a warp takes a fixed chunk of kChunk consecutive positions of the plan's order
// instead (points sorted by cell) and sums them cell by cell, kPointsAhead points' loads issued
// together, P passes of 32 * V channels held at once (fp32: all 256 channels in one walk).
// A cell that lies inside the chunk is stored; a cell cut by a chunk boundary leaves its part
// in the chunk's slot 0 (the chunk's first cell) or 1 (its last), summed in chunk order (below).
// Fixed orders: deterministic.
// 32 positions: 16 took 10-15 % longer on every plane, 64 longer still (H100, session 9).
constexpr int kChunk = 32;
// fp32 rows: 8 points ahead took 128-140 registers (ptxas), too few warps; f16 rows, kept
// packed, take 8 (scatter_chunks_last_k's U).
constexpr int kPointsAhead = 4;
// Channels [c, c + V) of the cell at plan positions [beg, end), cut by chunks: its chunks' parts
// (each chunk's slot 0 holds its first cell, slot 1 its last) summed in chunk order from zero,
// read from L2 (written by other blocks). The scatter's finisher and, with the cut cells in the
// pair, the convolution pairs sum them so.
template <int V>
__device__ __forceinline__ void cut_cell_sum(const float* part, int64_t C, int64_t beg, int64_t end, int64_t c,
                                             float (&sum)[V]) {
  const int64_t c_first = beg / kChunk, c_last = (end - 1) / kChunk;
  const int first_slot = beg == c_first * kChunk ? 0 : 1;  // in its first chunk: slot 0 if it opens it
#pragma unroll
  for (int i = 0; i < V; ++i) sum[i] = 0.f;
  for (int64_t ch = c_first; ch <= c_last; ++ch) {
    const float* src = part + (ch * 2 + (ch == c_first ? first_slot : 0)) * C + c;
#pragma unroll
    for (int i = 0; i < V; ++i) sum[i] += __ldcg(src + i);
  }
}

// The prefetch (g_scatter_prefetch): lane i asks position k0 + i's whole row into L2 as soon as
// it knows the row, so that the chunk's groups of kPointsAhead (U) loads, one after another
// (4 groups in fp16, 8 in fp32 for a chunk's 32 points), wait on L2 rather than each on DRAM.
// Off unless WAFFLE_SCATTER_PREFETCH=1 until measured (built in session 23 after its device
// time: the kernel ran 23.5 us in fp16 a layer for 30 MB of rows, ~25 % of the memory's rate);
// set_spatial_mix_scatter_prefetch. No value changes.
std::atomic<bool> g_scatter_prefetch{env_switch("WAFFLE_SCATTER_PREFETCH", false)};
// Cut cells summed by the convolution pair (set_spatial_mix_cut_cells_in_pair): where the pair
// runs in the same call, the scatter leaves a cut cell in its parts, without the finisher's
// fence, count and reads at each chunk's end (the scatter's last steps, one after another),
// and the pair sums the parts as it loads its tiles (the same sums in the same order, rounded
// as the grid's row would be). Off unless WAFFLE_CUT_IN_PAIR=1 until measured.
std::atomic<bool> g_cut_in_pair{env_switch("WAFFLE_CUT_IN_PAIR", false)};

// The batch of plan position k (no 64-bit division for the usual single scan).
__device__ __forceinline__ int64_t batch_at(const ScatterPlanView& plan, int64_t k) {
  return plan.B == 1 ? 0 : k / plan.N;
}

// Lane i first loads position k0 + i's point, cell key and weight (one coalesced load each;
// shuffles broadcast them), so a point's row load waits on nothing but itself, not on its order
// and then its index (f16: 23 / 26 / 22 us against 25 / 27 / 23 on the z / range / y planes,
// fp32 the same 36 / 41 / 33; H200, session 10).
// (Two warps a chunk, each with half the channels, so that 3 blocks fit an SM for 1.5 times the
// warps in flight, was slower: f16 36 / 43 / 32 us against 26 / 30 / 22; H100, session 11.)
// Cells cut by chunk boundaries: after its passes, a chunk counts its parts of its first and
// last cells if cut (counters: zero at the launch, one a chunk, a cut cell's at its first
// chunk: only one cut cell starts in a chunk, its last), and the chunk that brings a cell's last
// part sums them, in chunk order (as the fix-up kernel before it did: the same values), and sets
// the counter back to zero (no other chunk counts it after: the launch leaves every counter
// zero, so a plan's counters serve all its layers without a memset a call). A part
// is made visible (fence) before it counts, and the last chunk reads the parts from L2 after it
// (the CUDA programming guide's threadfence reduction). (The fix-up
// kernel took 9.4 us a layer on an H100, ncu's clocks: latency, not work.)
template <class T, int V, int P>
__global__ void __launch_bounds__(kThreads, 2) scatter_chunks_last_k(const T* __restrict__ x,
                                                                     const int32_t* __restrict__ idx,
                                                                     ScatterPlanView plan, const float* __restrict__ w,
                                                                     const float* __restrict__ scale,
                                                                     const float* __restrict__ shift,
                                                                     T* __restrict__ grid, float* __restrict__ part,
                                                                     unsigned* __restrict__ counters, int64_t C,
                                                                     bool prefetch, bool finish) {
  constexpr int U = sizeof(T) == 2 && V == 8 ? 8 : kPointsAhead;  // points ahead: 8 for f16 rows
  static_assert(kChunk == 32, "a lane per position of the chunk");
  const int lane = threadIdx.x & 31;
  const int64_t total = plan.B * plan.N, chunks = (total + kChunk - 1) / kChunk;
  const int64_t warps = (int64_t)gridDim.x * (kThreads / 32);
  constexpr int64_t kPass = 32 * V * P;
  pdl_launch_dependents();
  for (int64_t chunk = (blockIdx.x * (int64_t)kThreads + threadIdx.x) / 32; chunk < chunks; chunk += warps) {
    const int64_t k0 = chunk * kChunk, k1 = min(k0 + kChunk, total);
    int64_t my_row = 0, my_key = 0;  // position k0 + lane's row of x (b N + n) and cell key
    float my_w = 0.f;
    if (k0 + lane < k1) {
      const int64_t b = batch_at(plan, k0 + lane);
      my_row = b * plan.N + plan.order[k0 + lane];
      my_key = b * plan.cells + idx[my_row];  // (the plan and the weights: made before the chain)
      my_w = w[my_row];
    }
    pdl_wait();  // x, the grid, the parts and counters: the chain's (a no-op after the first chunk)
    if (prefetch && k0 + lane < k1) {  // (g_scatter_prefetch)
      const char* row = reinterpret_cast<const char*>(x + my_row * C);
      for (int64_t at = 0; at < C * static_cast<int64_t>(sizeof(T)); at += 128)
        asm volatile("prefetch.global.L2 [%0];" ::"l"(row + at));
    }
    const int64_t first = __shfl_sync(0xffffffffu, my_key, 0);
    // Every lane walks every pass (its channels may lie past C): the shuffles need the whole warp.
    for (int64_t pass = 0; pass < C; pass += kPass) {
      const int64_t c0 = pass + lane * V;
      bool live[P];
      float sc[P][V], sh[P][V], acc[P][V] = {};
#pragma unroll
      for (int p = 0; p < P; ++p) {
        live[p] = c0 + p * 32 * V < C;
#pragma unroll
        for (int i = 0; i < V; ++i) {
          sc[p][i] = live[p] ? scale[c0 + p * 32 * V + i] : 0.f;
          sh[p][i] = live[p] ? shift[c0 + p * 32 * V + i] : 0.f;
        }
      }
      int64_t cur = first;
      auto flush = [&] {  // the sum of cell `cur`'s points in this chunk
        const int64_t beg = plan.offsets[cur], end = plan.offsets[cur + 1];
        const bool whole = beg >= k0 && end <= k1;
        const int slot = cur == first ? 0 : 1;
#pragma unroll
        for (int p = 0; p < P; ++p) {
          if (!live[p]) continue;
          const int64_t c = c0 + p * 32 * V;
          if (whole) {
            store<T, V>(grid + cur * C + c, acc[p]);
          } else {
            float* dst = part + (chunk * 2 + slot) * C + c;
#pragma unroll
            for (int i = 0; i < V; ++i) dst[i] = acc[p][i];
          }
#pragma unroll
          for (int i = 0; i < V; ++i) acc[p][i] = 0.f;
        }
      };
      for (int64_t k = k0; k < k1; k += U) {
        const int m = static_cast<int>(k1 - k < U ? k1 - k : U);
        int64_t key[U];
        float wt[U];
        Packed<T, V> v[U][P];
        // The rows first, then the cell keys and weights: a row's load waits on its order
        // only, not on the key's and weight's loads behind it (the chunk's first group).
#pragma unroll
        for (int u = 0; u < U; ++u) {
          // m is the warp's: every lane takes part in the shuffles
          const int from = static_cast<int>(k - k0) + (u < m ? u : 0);
          const int64_t row = __shfl_sync(0xffffffffu, my_row, from);
          if (u < m) {
            const T* src = x + row * C + c0;
#pragma unroll
            for (int p = 0; p < P; ++p)
              if (live[p]) v[u][p] = *reinterpret_cast<const Packed<T, V>*>(src + p * 32 * V);
          }
        }
#pragma unroll
        for (int u = 0; u < U; ++u) {
          const int from = static_cast<int>(k - k0) + (u < m ? u : 0);
          key[u] = __shfl_sync(0xffffffffu, my_key, from);
          wt[u] = __shfl_sync(0xffffffffu, my_w, from);
        }
#pragma unroll
        for (int u = 0; u < U; ++u) {
          if (u >= m) break;
          if (key[u] != cur) {
            flush();
            cur = key[u];
          }
#pragma unroll
          for (int p = 0; p < P; ++p)
#pragma unroll
            for (int i = 0; i < V; ++i)
              acc[p][i] += wt[u] * (static_cast<float>(v[u][p].e[i]) * sc[p][i] + sh[p][i]);
        }
      }
      flush();
    }
    // The cut cells among the chunk's first and last: count this chunk's parts, sum if complete
    // (unless the pair sums them: !finish).
    const int64_t last = __shfl_sync(0xffffffffu, my_key, static_cast<int>(k1 - k0 - 1));
    for (int e = 0; e < (!finish ? 0 : last == first ? 1 : 2); ++e) {
      const int64_t cell = e == 0 ? first : last, beg = plan.offsets[cell], end = plan.offsets[cell + 1];
      if (beg >= k0 && end <= k1) continue;  // whole: stored
      const int64_t c_first = beg / kChunk, c_last = (end - 1) / kChunk;
      __threadfence();
      __syncwarp();
      unsigned done = 0;
      if (lane == 0) {
        done = atomicAdd(&counters[c_first], 1u) == static_cast<unsigned>(c_last - c_first);
        if (done) counters[c_first] = 0u;  // for the next launch (the cell's chunks all counted)
      }
      if (!__shfl_sync(0xffffffffu, done, 0)) continue;
      __threadfence();
      for (int64_t c = lane * V; c < C; c += 32 * V) {
        float sum[V];
        cut_cell_sum<V>(part, C, beg, end, c, sum);
        store<T, V>(grid + cell * C + c, sum);
      }
    }
  }
}

// Sparsity: the grid is zero at empty cells, and the gather reads the result only at occupied
// ones. So the scatter writes occupied cells only, this kernel reads an input cell only if it is
// occupied (else 0, from the plan's offsets, without touching memory), skips tiles without an
// occupied cell and stores occupied cells only: both grids are touched in proportion to the
// occupied cells, and their other cells stay unwritten.
// Both depth-wise convolutions and the ReLU in one pass, out = dw(relu(dw(in, w1, b1)), w2, b2),
// on 2-D tiles: a block takes kTile x kTile output cells and kTileChannels channels (a lane a
// channel, a warp a cell: 128-byte rows), loads the (kTile + 4)^2 input cells around them into
// shared memory (empty cells as 0, without a load), computes once each into shared memory those
// of the (kTile + 2)^2 hidden cells that an occupied output reads (all of them: 55.6 / 67.4 /
// 15.2 us against 51.1 / 65.2 / 14.8, fp32, H100, session 11), then the occupied output cells.
// Zero padding: inputs outside the plane read 0; hidden cells outside it are 0 (the second
// convolution's padding), not relu(b1). Taps
// are summed by rows as the CPU kernels sum them. (A sliding window along rows, which recomputed
// each hidden row for three rows' runs, took 72 / 71 / 20 us against the tiles' 60 / 74 / 16 on
// the z / range / y planes: H100, session 9. Taps kept in registers, a warp walking down a
// column with 3 shared-memory loads a cell instead of 9, took the same time, 59 / 67 / 16
// against 58 / 69 / 16 us: H200, session 10, where Nsight Compute puts this kernel at 63 % of
// the SMs' issue rate and 36 % of L1's. The gather folded into the pair, which wrote y for its
// tiles' points from the outputs kept in shared memory, took 158 / 175 / 183 us against the two
// passes' 102 / 120 / 63, fp32, and 156 / 181 / 177 against 81 / 97 / 43 in fp16: H100, session 12.)
constexpr int kTile = 8, kTileIn = kTile + 4, kTileHid = kTile + 2, kTileChannels = 32, kTileThreads = 256;

// bias + the 3 x 3 taps around tile cell (r + 1, q + 1) of a [LD * LD][kTileChannels] tile, by rows.
template <int LD>
__device__ __forceinline__ float tile_taps(const float (&k)[9], float bias, const float (*tile)[kTileChannels], int r,
                                           int q, int lane) {
  float acc = bias;
#pragma unroll
  for (int dr = 0; dr < 3; ++dr) {
    float row = 0.f;
#pragma unroll
    for (int dc = 0; dc < 3; ++dc) row += k[dr * 3 + dc] * tile[(r + dr) * LD + q + dc][lane];
    acc += row;
  }
  return acc;
}

// A pair block's tile: its channel chunk, first cell and sample (block ids run over chunks,
// then columns, rows and samples of tiles).
struct PairTile {
  int chunk, h0, w0;
  int64_t b;
};
__device__ __forceinline__ PairTile pair_tile(int H, int W, int C, int per_block) {
  const int tiles_w = (W + kTile - 1) / kTile, tiles_h = (H + kTile - 1) / kTile;
  const int chunks = (C + per_block - 1) / per_block;
  int64_t id = blockIdx.x;
  PairTile t;
  t.chunk = static_cast<int>(id % chunks);
  id /= chunks;
  t.w0 = static_cast<int>(id % tiles_w) * kTile;
  id /= tiles_w;
  t.h0 = static_cast<int>(id % tiles_h) * kTile;
  t.b = id / tiles_h;
  return t;
}

// Which of a tile's input cells hold points, and the list of hidden cells that an occupied
// output reads (in shared memory).
constexpr uint8_t kWhole = 1, kCut = 2;
struct TileCells {
  // (h0 - 2 + r, w0 - 2 + c): 0 empty, kWhole its row in the grid, kCut its sum in the
  // scatter's parts (cut cells read from the parts: set_spatial_mix_cut_cells_in_pair)
  uint8_t occ[kTileIn * kTileIn];
  int32_t beg[kTileIn * kTileIn];     // kCut: the cell's first position in the plan's order
  int32_t end[kTileIn * kTileIn];     // and one past its last
  int16_t need[kTileHid * kTileHid];  // the hidden cells an occupied output reads
  int any, needed;
};
// Fills `cells` for tile t of a plane whose cell i holds points iff occ[i + 1] > occ[i]; false
// (for the whole block) when no output cell of the tile is occupied. The need list is read
// after the caller's next barrier.
__device__ __forceinline__ bool find_tile_cells(TileCells& cells, const int32_t* occ, const PairTile& t, int H,
                                                int W, bool cut_from_parts) {
  if (threadIdx.x == 0) cells.any = 0, cells.needed = 0;
  __syncthreads();
  for (int i = threadIdx.x; i < kTileIn * kTileIn; i += kTileThreads) {
    const int hh = t.h0 - 2 + i / kTileIn, ww = t.w0 - 2 + i % kTileIn;
    const bool inside = hh >= 0 && hh < H && ww >= 0 && ww < W;
    const int32_t beg = inside ? occ[hh * W + ww] : 0, end = inside ? occ[hh * W + ww + 1] : 0;
    const bool o = end > beg;
    // cut: the scatter's chunks of kChunk positions split it (its parts, not its grid row)
    const bool cut = cut_from_parts && o && beg / kChunk != (end - 1) / kChunk;
    cells.occ[i] = !o ? 0 : cut ? kCut : kWhole;
    cells.beg[i] = beg, cells.end[i] = end;
    const int r = i / kTileIn - 2, q = i % kTileIn - 2;
    if (o && r >= 0 && r < kTile && q >= 0 && q < kTile) cells.any = 1;
  }
  __syncthreads();
  if (!cells.any) return false;  // the gather reads only occupied cells
  // Hidden cell (r, q) is read by the outputs (r - 2..r, q - 2..q) of the tile: only those
  // read by an occupied one are computed (their order in the list does not change a value).
  for (int j = threadIdx.x; j < kTileHid * kTileHid; j += kTileThreads) {
    const int r = j / kTileHid, q = j % kTileHid;
    bool need = false;
    for (int ro = max(r - 2, 0); ro <= min(r, kTile - 1); ++ro)
      for (int qo = max(q - 2, 0); qo <= min(q, kTile - 1); ++qo) need = need || cells.occ[(ro + 2) * kTileIn + qo + 2];
    if (need) cells.need[atomicAdd(&cells.needed, 1)] = static_cast<int16_t>(j);
  }
  return true;
}

template <class T>
__global__ void __launch_bounds__(kTileThreads) dw3x3_pair_tile_k(const T* __restrict__ in, const int32_t* __restrict__ offsets,
                                                                  const float* __restrict__ w1,
                                                                  const float* __restrict__ b1,
                                                                  const float* __restrict__ w2,
                                                                  const float* __restrict__ b2, T* __restrict__ out,
                                                                  int H, int W, int C, const float* __restrict__ part) {
  __shared__ TileCells cells;
  __shared__ float in_s[kTileIn * kTileIn][kTileChannels];    // the input tile, 0 where empty
  __shared__ float hid_s[kTileHid * kTileHid][kTileChannels];  // hidden cells (h0 - 1 + r, w0 - 1 + c)
  const PairTile tile = pair_tile(H, W, C, kTileChannels);
  const int h0 = tile.h0, w0 = tile.w0;
  const int64_t b = tile.b;
  const int lane = threadIdx.x % 32, warp = threadIdx.x / 32, warps = kTileThreads / 32;
  const int c = tile.chunk * kTileChannels + lane;
  const bool live = c < C;
  pdl_launch_dependents();
  if (!find_tile_cells(cells, offsets + b * H * W, tile, H, W, part != nullptr)) return;  // (the plan's: before the chain)
  pdl_wait();  // the grid: the scatter's
  const uint8_t* occ_s = cells.occ;
  const T* plane = in + b * H * W * C;
  // A warp's share of the input tile, every load issued before the first store: a loop that
  // stored each cell as it came waited out one load's latency per cell (18 a warp).
  constexpr int kLoadsPerWarp = (kTileIn * kTileIn + kTileThreads / 32 - 1) / (kTileThreads / 32);
  float v[kLoadsPerWarp];
#pragma unroll
  for (int t = 0; t < kLoadsPerWarp; ++t) {
    const int i = warp + t * warps;
    v[t] = 0.f;
    if (i < kTileIn * kTileIn && live && occ_s[i] == kWhole) {
      const int hh = h0 - 2 + i / kTileIn, ww = w0 - 2 + i % kTileIn;
      v[t] = static_cast<float>(plane[(int64_t(hh) * W + ww) * C + c]);
    }
  }
#pragma unroll
  for (int t = 0; t < kLoadsPerWarp; ++t) {
    const int i = warp + t * warps;
    if (i < kTileIn * kTileIn) in_s[i][lane] = v[t];
  }
  if (part)  // cut cells from the parts, over the zero just stored (the grid row's rounding)
    for (int i = warp; i < kTileIn * kTileIn; i += warps)
      if (live && occ_s[i] == kCut) {
        float sum[1];
        cut_cell_sum<1>(part, C, cells.beg[i], cells.end[i], c, sum);
        in_s[i][lane] = static_cast<float>(static_cast<T>(sum[0]));
      }
  float k[9], bias = 0.f;
#pragma unroll
  for (int t = 0; t < 9; ++t) k[t] = live ? w1[c * 9 + t] : 0.f;
  if (live) bias = b1[c];
  __syncthreads();
  for (int t = warp; t < cells.needed; t += warps) {
    const int j = cells.need[t];
    const int r = j / kTileHid, q = j % kTileHid, hh = h0 - 1 + r, ww = w0 - 1 + q;
    const float acc = tile_taps<kTileIn>(k, bias, in_s, r, q, lane);
    // outside the plane the hidden layer is the second convolution's zero padding
    hid_s[j][lane] = hh >= 0 && hh < H && ww >= 0 && ww < W ? fmaxf(acc, 0.f) : 0.f;
  }
#pragma unroll
  for (int t = 0; t < 9; ++t) k[t] = live ? w2[c * 9 + t] : 0.f;
  bias = live ? b2[c] : 0.f;
  __syncthreads();
  T* oplane = out + b * H * W * C;
  for (int o = warp; o < kTile * kTile; o += warps) {
    const int r = o / kTile, q = o % kTile;
    if (!live || !occ_s[(r + 2) * kTileIn + q + 2]) continue;  // empty or outside: never read
    const float acc = tile_taps<kTileHid>(k, bias, hid_s, r, q, lane);
    oplane[(int64_t(h0 + r) * W + w0 + q) * C + c] = static_cast<T>(acc);
  }
}

__device__ __forceinline__ float2 to_float2(float2 v) { return v; }
__device__ __forceinline__ float2 to_float2(__half2 v) { return __half22float2(v); }

// The same pair with two channels a lane (64 a block): the cell lists, occupancy tests and tile
// indices are made once for twice the channels, and each tap is one 8-byte shared-memory load
// for two channels. The input tile is kept in the storage type (fp16 stores it exactly), the
// hidden layer in fp32 as above; each channel's taps are summed in the same order, so the
// result is the one-channel kernel's bit for bit (C even; it takes the others).
constexpr int kPairChannels = 64;
// set_spatial_mix_pair_channels; WAFFLE_PAIR_CHANNELS=32 or 64 in the environment (A/B timings).
// Two channels a lane: bit for bit the one-channel kernel's and 13-34 % faster in fp16 on an
// H100 (session 16, bench/RESULTS.md).
constexpr int kPairChannelsByDefault = kPairChannels;
std::atomic<int> g_pair_channels{[] {
  const char* v = std::getenv("WAFFLE_PAIR_CHANNELS");
  return v && std::strcmp(v, "32") == 0   ? kTileChannels
         : v && std::strcmp(v, "64") == 0 ? kPairChannels
                                          : kPairChannelsByDefault;
}()};
// The fp16 pair's half2 arithmetic (kHalfMath): its taps as HFMA2 in fp16 and its hidden layer
// in fp16, against fp32 sums and an fp32 hidden layer. The pair is bound by its taps' fp32
// instructions (~20 % of the memory's rate; session 18), so this halves its arithmetic at fp16
// roundings in the 9-tap sums. On by default (H100, session 19: the L48 fp16 network alone
// 6.7-6.8 ms against 6.9, the pair's benchmark 34.7 / 39.4 us against 38.1 / 45.2 on the z /
// range planes; the fp16 labels 99.985 % with strict's on every real scan, the lowest 99.968 %);
// WAFFLE_PAIR_HALF_MATH=0 switches it off.
std::atomic<bool> g_pair_half_math{env_switch("WAFFLE_PAIR_HALF_MATH", true)};
template <class T>
struct Two;  // two consecutive channels of T
template <>
struct Two<float> {
  using type = float2;
  __device__ static float2 load(const float* p) { return *reinterpret_cast<const float2*>(p); }
  __device__ static float2 from_float(float2 v) { return v; }
  __device__ static void store(float* p, float2 v) { *reinterpret_cast<float2*>(p) = v; }
};
template <>
struct Two<__half> {
  using type = __half2;
  __device__ static __half2 load(const __half* p) { return *reinterpret_cast<const __half2*>(p); }
  __device__ static __half2 from_float(float2 v) { return __floats2half2_rn(v.x, v.y); }
  __device__ static void store(__half* p, float2 v) { *reinterpret_cast<__half2*>(p) = __floats2half2_rn(v.x, v.y); }
};
// The hidden layer's pairs: fp32, or fp16 with kHalfMath.
template <bool kHalfMath>
using HiddenPair = std::conditional_t<kHalfMath, __half2, float2>;
template <class T, bool kHalfMath = false>
constexpr int pair2_smem_bytes() {
  return kTileIn * kTileIn * 32 * static_cast<int>(sizeof(typename Two<T>::type)) +
         kTileHid * kTileHid * 32 * static_cast<int>(sizeof(HiddenPair<kHalfMath>));
}

// bias + the 3 x 3 taps around (r + 1, q + 1) of a [LD * LD][32] tile of channel pairs, by rows.
template <int LD, class P>
__device__ __forceinline__ float2 tile_taps2(const float (&k)[2][9], float2 bias, const P* tile, int r, int q,
                                            int lane) {
  float2 acc = bias;
#pragma unroll
  for (int dr = 0; dr < 3; ++dr) {
    float2 row = make_float2(0.f, 0.f);
#pragma unroll
    for (int dc = 0; dc < 3; ++dc) {
      const float2 v = to_float2(tile[((r + dr) * LD + q + dc) * 32 + lane]);
      row.x += k[0][dr * 3 + dc] * v.x;
      row.y += k[1][dr * 3 + dc] * v.y;
    }
    acc.x += row.x, acc.y += row.y;
  }
  return acc;
}

// The same in half2 arithmetic: bias + the taps by rows, each row's three HFMA2 from zero.
template <int LD>
__device__ __forceinline__ __half2 tile_taps_half2(const __half2 (&k)[9], __half2 bias, const __half2* tile, int r,
                                                   int q, int lane) {
  __half2 acc = bias;
#pragma unroll
  for (int dr = 0; dr < 3; ++dr) {
    __half2 row = __float2half2_rn(0.f);
#pragma unroll
    for (int dc = 0; dc < 3; ++dc) row = __hfma2(k[dr * 3 + dc], tile[((r + dr) * LD + q + dc) * 32 + lane], row);
    acc = __hadd2(acc, row);
  }
  return acc;
}

template <class T, bool kHalfMath>
__global__ void __launch_bounds__(kTileThreads) dw3x3_pair_tile2_k(const T* __restrict__ in,
                                                                   const int32_t* __restrict__ offsets,
                                                                   const float* __restrict__ w1,
                                                                   const float* __restrict__ b1,
                                                                   const float* __restrict__ w2,
                                                                   const float* __restrict__ b2, T* __restrict__ out,
                                                                   int H, int W, int C, const float* __restrict__ part) {
  using P = typename Two<T>::type;
  static_assert(!kHalfMath || std::is_same_v<T, __half>, "half2 arithmetic for fp16 tiles");
  extern __shared__ __align__(16) unsigned char pair_smem[];
  P* in_s = reinterpret_cast<P*>(pair_smem);  // [kTileIn^2][32] channel pairs, 0 where empty
  auto* hid_s = reinterpret_cast<HiddenPair<kHalfMath>*>(pair_smem + kTileIn * kTileIn * 32 * sizeof(P));  // [kTileHid^2][32]
  __shared__ TileCells cells;
  const PairTile tile = pair_tile(H, W, C, kPairChannels);
  const int h0 = tile.h0, w0 = tile.w0;
  const int64_t b = tile.b;
  const int lane = threadIdx.x % 32, warp = threadIdx.x / 32, warps = kTileThreads / 32;
  const int c = tile.chunk * kPairChannels + 2 * lane;  // channels c, c + 1 (C even)
  const bool live = c < C;
  pdl_launch_dependents();
  if (!find_tile_cells(cells, offsets + b * H * W, tile, H, W, part != nullptr)) return;  // (the plan's: before the chain)
  pdl_wait();  // the grid: the scatter's
  const uint8_t* occ_s = cells.occ;
  const T* plane = in + b * H * W * C;
  // A warp's share of the input tile, its loads issued together before the stores (fp32 pairs
  // in two batches: all 18 took 36 registers and spilled).
  constexpr int kLoadsPerWarp = (kTileIn * kTileIn + kTileThreads / 32 - 1) / (kTileThreads / 32);
  constexpr int kBatch = sizeof(P) == 8 ? kLoadsPerWarp / 2 : kLoadsPerWarp;
  static_assert(kLoadsPerWarp % kBatch == 0, "whole batches");
#pragma unroll
  for (int t0 = 0; t0 < kLoadsPerWarp; t0 += kBatch) {
    P v[kBatch];
#pragma unroll
    for (int t = 0; t < kBatch; ++t) {
      const int i = warp + (t0 + t) * warps;
      v[t] = Two<T>::from_float(make_float2(0.f, 0.f));
      if (i < kTileIn * kTileIn && live && occ_s[i] == kWhole) {
        const int hh = h0 - 2 + i / kTileIn, ww = w0 - 2 + i % kTileIn;
        v[t] = Two<T>::load(plane + (int64_t(hh) * W + ww) * C + c);
      }
    }
#pragma unroll
    for (int t = 0; t < kBatch; ++t) {
      const int i = warp + (t0 + t) * warps;
      if (i < kTileIn * kTileIn) in_s[i * 32 + lane] = v[t];
    }
  }
  if (part)  // cut cells from the parts, over the zero just stored (the grid row's rounding)
    for (int i = warp; i < kTileIn * kTileIn; i += warps)
      if (live && occ_s[i] == kCut) {
        float sum[2];
        cut_cell_sum<2>(part, C, cells.beg[i], cells.end[i], c, sum);
        in_s[i * 32 + lane] = Two<T>::from_float(make_float2(sum[0], sum[1]));
      }
  if constexpr (kHalfMath) {
    __half2 k[9];
    const __half2 zero = __float2half2_rn(0.f);
#pragma unroll
    for (int t = 0; t < 9; ++t) k[t] = live ? __floats2half2_rn(w1[c * 9 + t], w1[(c + 1) * 9 + t]) : zero;
    __half2 bias = live ? __floats2half2_rn(b1[c], b1[c + 1]) : zero;
    __syncthreads();
    for (int t = warp; t < cells.needed; t += warps) {
      const int j = cells.need[t];
      const int r = j / kTileHid, q = j % kTileHid, hh = h0 - 1 + r, ww = w0 - 1 + q;
      const bool inside = hh >= 0 && hh < H && ww >= 0 && ww < W;
      hid_s[j * 32 + lane] = inside ? __hmax2(tile_taps_half2<kTileIn>(k, bias, in_s, r, q, lane), zero) : zero;
    }
#pragma unroll
    for (int t = 0; t < 9; ++t) k[t] = live ? __floats2half2_rn(w2[c * 9 + t], w2[(c + 1) * 9 + t]) : zero;
    bias = live ? __floats2half2_rn(b2[c], b2[c + 1]) : zero;
    __syncthreads();
    T* oplane = out + b * H * W * C;
    for (int o = warp; o < kTile * kTile; o += warps) {
      const int r = o / kTile, q = o % kTile;
      if (!live || !occ_s[(r + 2) * kTileIn + q + 2]) continue;
      *reinterpret_cast<__half2*>(oplane + (int64_t(h0 + r) * W + w0 + q) * C + c) =
          tile_taps_half2<kTileHid>(k, bias, hid_s, r, q, lane);
    }
    return;
  } else {
  float k[2][9];
  float2 bias = make_float2(0.f, 0.f);
#pragma unroll
  for (int t = 0; t < 9; ++t) k[0][t] = live ? w1[c * 9 + t] : 0.f, k[1][t] = live ? w1[(c + 1) * 9 + t] : 0.f;
  if (live) bias = make_float2(b1[c], b1[c + 1]);
  __syncthreads();
  for (int t = warp; t < cells.needed; t += warps) {
    const int j = cells.need[t];
    const int r = j / kTileHid, q = j % kTileHid, hh = h0 - 1 + r, ww = w0 - 1 + q;
    const float2 acc = tile_taps2<kTileIn>(k, bias, in_s, r, q, lane);
    const bool inside = hh >= 0 && hh < H && ww >= 0 && ww < W;
    hid_s[j * 32 + lane] = inside ? make_float2(fmaxf(acc.x, 0.f), fmaxf(acc.y, 0.f)) : make_float2(0.f, 0.f);
  }
#pragma unroll
  for (int t = 0; t < 9; ++t) k[0][t] = live ? w2[c * 9 + t] : 0.f, k[1][t] = live ? w2[(c + 1) * 9 + t] : 0.f;
  bias = live ? make_float2(b2[c], b2[c + 1]) : make_float2(0.f, 0.f);
  __syncthreads();
  T* oplane = out + b * H * W * C;
  for (int o = warp; o < kTile * kTile; o += warps) {
    const int r = o / kTile, q = o % kTile;
    if (!live || !occ_s[(r + 2) * kTileIn + q + 2]) continue;
    Two<T>::store(oplane + (int64_t(h0 + r) * W + w0 + q) * C + c, tile_taps2<kTileHid>(k, bias, hid_s, r, q, lane));
  }
  }
}

// I: the index type of the flat loop (32-bit when B * N * C / V fits: cheaper divisions).
template <class T, int V, class I>
__global__ void __launch_bounds__(kThreads) gather_add_last_k(const T* __restrict__ filtered,
                                                              const int32_t* __restrict__ idx,
                                                              const T* __restrict__ x, T* __restrict__ y, I N,
                                                              I cells, I C, I total) {
  const I CV = C / V;
  for (I e = blockIdx.x * (I)kThreads + threadIdx.x; e < total; e += (I)gridDim.x * kThreads) {
    const I p = e / CV, c = (e - p * CV) * V, b = p / N;
    float f[V], xv[V];
    load<T, V>(filtered + (int64_t(b) * cells + idx[p]) * C + c, f);
    load<T, V>(x + int64_t(p) * C + c, xv);
#pragma unroll
    for (int i = 0; i < V; ++i) xv[i] += f[i];
    store<T, V>(y + int64_t(p) * C + c, xv);
  }
}

template <class T, int V>
void launch(const T* x, const int32_t* idx, const ScatterPlanView& plan, const float* weight, const float* scale,
            const float* shift, const float* w1, const float* b1, const float* w2, const float* b2, T* y, T* grid,
            T* filtered, float* part, unsigned* counters, const SpatialMixShape& s, unsigned stages,
            cudaStream_t st) {
  const int64_t cells = s.H * s.W, total = s.B * s.N * (s.C / V);
  // The pair reads cut cells from the parts (any scatter on `part` left them there), and then
  // a scatter in the same call leaves them so.
  const bool cut_in_pair = g_cut_in_pair.load() && part;
  if (stages & kScatterStage) {
    constexpr int P = V >= 8 ? 1 : 8 / V;  // 32 floats or halves of channels a lane at once
    const int64_t chunks = (s.B * s.N + kChunk - 1) / kChunk;
    const bool finish = !(cut_in_pair && (stages & kPairStage));
    if (!counters && finish) {  // the caller's are zero; else part's tail, made so
      counters = reinterpret_cast<unsigned*>(part + 2 * chunks * s.C);
      WAFFLE_CUDA_CHECK(cudaMemsetAsync(counters, 0, chunks * sizeof(unsigned), st));
    }
    launch_chained(scatter_chunks_last_k<T, V, P>, grid_for(chunks * 32, kThreads, kMaxBlocks), kThreads, 0, st, x,
                   idx, plan, weight, scale, shift, grid, part, counters, s.C, g_scatter_prefetch.load(), finish);
    WAFFLE_CUDA_LAUNCH_CHECK("scatter_chunks_last");
  }
  if (stages & kPairStage) {
    const bool two = g_pair_channels.load() == kPairChannels && s.C % 2 == 0;
    const int per_block = two ? kPairChannels : kTileChannels;
    const int64_t tiles = s.B * ((s.H + kTile - 1) / kTile) * ((s.W + kTile - 1) / kTile) *
                          ((s.C + per_block - 1) / per_block);
    WAFFLE_CHECK(tiles < (int64_t(1) << 31) && s.H * s.W < (int64_t(1) << 31),
                 "spatial_mix (CUDA, channels-last): a ", s.B, " x ", s.H, " x ", s.W, " x ", s.C, " grid exceeds the kernels' index range");
    const int H = static_cast<int>(s.H), W = static_cast<int>(s.W), C = static_cast<int>(s.C);
    if (two) {
      auto pair = [&](auto half_math) {
        constexpr bool kHalf = decltype(half_math)::value;
        constexpr int smem = pair2_smem_bytes<T, kHalf>();
        static const bool opted_in = [] {  // above 48 KB for fp32 tiles, asked once
          WAFFLE_CUDA_CHECK(cudaFuncSetAttribute(dw3x3_pair_tile2_k<T, kHalf>,
                                                 cudaFuncAttributeMaxDynamicSharedMemorySize, smem));
          return true;
        }();
        (void)opted_in;
        launch_chained(dw3x3_pair_tile2_k<T, kHalf>, static_cast<unsigned>(tiles), kTileThreads, smem, st, grid,
                       plan.offsets, w1, b1, w2, b2, filtered, H, W, C, cut_in_pair ? part : nullptr);
      };
      if constexpr (std::is_same_v<T, __half>) {
        if (g_pair_half_math.load()) pair(std::true_type{});
        else pair(std::false_type{});
      } else {
        pair(std::false_type{});
      }
    } else {
      launch_chained(dw3x3_pair_tile_k<T>, static_cast<unsigned>(tiles), kTileThreads, 0, st, grid, plan.offsets, w1,
                     b1, w2, b2, filtered, H, W, C, cut_in_pair ? static_cast<const float*>(part) : nullptr);
    }
    WAFFLE_CUDA_LAUNCH_CHECK("dw3x3_pair_tile");
  }
  if (stages & kGatherStage) {
    const unsigned blocks = grid_for(total, kThreads, kMaxBlocks);
    if (total < (int64_t(1) << 31) && s.B * cells < (int64_t(1) << 31))
      gather_add_last_k<T, V, uint32_t><<<blocks, kThreads, 0, st>>>(filtered, idx, x, y, s.N, cells, s.C, total);
    else
      gather_add_last_k<T, V, int64_t><<<blocks, kThreads, 0, st>>>(filtered, idx, x, y, s.N, cells, s.C, total);
    WAFFLE_CUDA_LAUNCH_CHECK("gather_add_last");
  }
}

template <class T>
void dispatch(const T* x, const int32_t* idx, const ScatterPlanView& plan, const float* weight, const float* scale,
              const float* shift, const float* w1, const float* b1, const float* w2, const float* b2, T* y, T* grid,
              T* filtered, float* part, unsigned* counters, const SpatialMixShape& s, unsigned stages,
              cudaStream_t st) {
  constexpr int V = 16 / sizeof(T);
  const bool vec = s.C % V == 0 && aligned16(x) && aligned16(y) && aligned16(grid) && aligned16(filtered);
  if (vec)
    launch<T, V>(x, idx, plan, weight, scale, shift, w1, b1, w2, b2, y, grid, filtered, part, counters, s, stages, st);
  else
    launch<T, 1>(x, idx, plan, weight, scale, shift, w1, b1, w2, b2, y, grid, filtered, part, counters, s, stages, st);
}

}  // namespace

bool set_spatial_mix_pair_half_math(bool on) { return g_pair_half_math.exchange(on); }
bool set_spatial_mix_scatter_prefetch(bool on) { return g_scatter_prefetch.exchange(on); }
bool set_spatial_mix_cut_cells_in_pair(bool on) { return g_cut_in_pair.exchange(on); }

int set_spatial_mix_pair_channels(int per_block) {
  WAFFLE_CHECK(per_block == kTileChannels || per_block == kPairChannels,
               "spatial_mix (CUDA): the convolution pair takes ", kTileChannels, " or ", kPairChannels,
               " channels a block, not ", per_block);
  return g_pair_channels.exchange(per_block);
}

int64_t spatial_mix_last_part_floats(const SpatialMixShape& s) {
  const int64_t chunks = spatial_mix_last_counters(s);
  return 2 * chunks * s.C + chunks;  // two parts a chunk, then a counter a chunk
}
int64_t spatial_mix_last_counters(const SpatialMixShape& s) { return (s.B * s.N + kChunk - 1) / kChunk; }

void spatial_mix_last_fwd(const float* x, const int32_t* idx, const ScatterPlanView& plan, const float* weight,
                          const float* scale, const float* shift, const float* w1, const float* b1,
                          const float* w2, const float* b2, float* y, float* grid, float* filtered,
                          float* part, const SpatialMixShape& s, Stream st, unsigned stages, unsigned* counters) {
  if (s.B * s.N * s.C == 0) return;
  dispatch(x, idx, plan, weight, scale, shift, w1, b1, w2, b2, y, grid, filtered, part, counters, s, stages,
           as_cuda(st));
}

void spatial_mix_last_fwd_f16(const void* x, const int32_t* idx, const ScatterPlanView& plan, const float* weight,
                              const float* scale, const float* shift, const float* w1, const float* b1,
                              const float* w2, const float* b2, void* y, void* grid, void* filtered,
                              float* part, const SpatialMixShape& s, Stream st, unsigned stages,
                              unsigned* counters) {
  if (s.B * s.N * s.C == 0) return;
  dispatch(static_cast<const __half*>(x), idx, plan, weight, scale, shift, w1, b1, w2, b2, static_cast<__half*>(y),
           static_cast<__half*>(grid), static_cast<__half*>(filtered), part, counters, s, stages, as_cuda(st));
}

}  // namespace waffle::kernels::cuda
