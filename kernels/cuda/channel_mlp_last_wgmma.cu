// The fp16 channels-last channel mix in one kernel on Hopper's warpgroup products (wgmma,
// sm_90a): y = x + w2 relu(w1 x + b1) + b2, x [M, 256] half, F = H = 256 (the model's).
// The two cuBLASLt products (channel_mlp_last.cu) write the hidden layer, read it back and read
// x twice (4 x 30 MB at the model's shape): 0.072-0.079 ms on an H100, 21 % of its tensor rate.
// Here the hidden layer never leaves the registers:
//   - a persistent block an SM takes tiles of 128 points in turn, its two warpgroups 64 rows
//     each;
//   - every operand moves by the tensor memory accelerator (TMA: cp.async.bulk.tensor, 2-d
//     tensor maps of x, y, w1 and w2, boxes of 64 columns) in the 128-byte-swizzled layout that
//     wgmma reads without bank conflicts: the x tile into one of two buffers a whole tile ahead,
//     the weights through a ring of 16 KB slices with full / empty mbarriers (no block barrier
//     a slice), y back out of the x tile's buffer; one thread issues them all;
//   - in a cluster of kCluster blocks each block loads 1 / kCluster of every slice and
//     multicasts it to all of them, so the weights' L2 traffic (256 KB a tile, 4x the x tile's)
//     falls by kCluster. The first form (a slice by every thread's cp.async, one block barrier a
//     slice, no cluster) ran 0.116 ms, at 19 % of the tensor rate and 60 % of L2's; with bulk
//     copies 0.092 ms, 0.073 with CTA-scope mbarrier semantics; clusters of 2 (and 4) did not
//     help (0.075), so L2 is not what bounds it. That form (no-swizzle operands, x by every
//     thread's cp.async, y by every warp's stores) spent 25 us of its 0.071 ms on those loads
//     and stores (they switched off: 0.046), hence the TMA;
//   - four phases of 64 x 128 products a warpgroup (wgmma m64n128k16): the hidden layer's two
//     column halves x w1[half]^T with both operands in shared memory, whose fp32 accumulators
//     become relu(. + b1) in fp16 in exactly the register layout of the next products' A
//     operand (a warp's 16 rows x 16 columns a k step); then y's halves hidden w2[half]^T with
//     A from those registers; y + b2 + x in fp32, rounded once, written over the x tile's
//     buffer and stored from there in row segments.
// With GatheredRows (the trunk's inference layers), x is made in the tile: the spatial mix's
// input plus its filtered grid's row of each point's cell, a box at a time under the products
// (kGather): the spatial mix's gather pass (21 us a layer at the model's shape), its write of
// the tokens and this kernel's read of them are saved.
// The shared-memory operands are K-major with 128-byte swizzling (PTX ISA, "Shared memory
// matrix layout", as TMA's CU_TENSOR_MAP_SWIZZLE_128B writes them): a box of 64 columns x R rows
// holds row r at byte 128 r, its 16-byte chunk c at chunk c ^ (r % 8); the descriptor's stride
// between 8-row groups is 1,024 bytes and a k step of 16 columns advances its start by 32 bytes
// inside the box (the hardware applies the swizzle to the address bits, so boxes are 1,024-byte
// aligned). An x tile is 4 such boxes (columns 64 b ..) of 128 rows, 16 KB apart; a slice one
// box of 128 rows.
// Roundings are the cuBLASLt path's (h and y to fp16, fp32 sums, fp32 epilogues); the order of
// the sums inside the tensor cores differs, so the two agree within the fp16 bound, not bit for
// bit. One fixed order: deterministic. The ReLU keeps a NaN (v < 0 ? 0 : v).
// H100: the form before the TMA (tree 00fd759) ran 0.074 ms against the products' 0.072
// (session 16); this TMA form 0.058 against 0.075 in one run (session 17, 40 % of the tensor
// rate), so it is on by default (wgmma_switch.cu); bench/RESULTS.md has both.
#include <cuda_fp16.h>

#include <algorithm>
#include <atomic>
#include <cstdlib>

#include "kernels/cuda/check.cuh"
#include "kernels/cuda/gathered_rows.cuh"
#include "kernels/cuda/pdl.cuh"
#include "kernels/cuda/tma.cuh"
#include "kernels/cuda/wgmma.cuh"
#include "kernels/env_switch.h"
#include "kernels/fused_last.h"

namespace waffle::kernels::cuda {
namespace {
using namespace tma;

constexpr int kWidth = 256;    // F = H
constexpr int kRows = 128;     // points a tile
constexpr int kThreads = 256;  // two warpgroups
// A tile is four phases of 64 x 128 products a warpgroup (wgmma m64n128k16): the hidden
// layer's two column halves (x w1[half]^T), then y's (hidden w2[half]^T); each streams its
// weight half in 4 slices of 64 columns (16 KB). 64 accumulators a phase (not 128 for all 256
// columns) leave the registers room for the hidden layer's 64.
// Tried on an H100 (session 16), no faster: 64 x 256 products in 2 phases (0.071 against 0.072
// ms); each phase's epilogue in pieces under the next phase's products with two sets of
// accumulators (0.074), though leaving the epilogues out altogether gave 0.047.
constexpr int kPhases = 4, kSlicesPerPhase = 4, kSliceK = kWidth / kSlicesPerPhase;
constexpr int kSlicesPerTile = kPhases * kSlicesPerPhase;
constexpr int kStepsPerSlice = kSliceK / 16;  // wgmma k steps
constexpr int kHalf = kWidth / 2;
constexpr int kStages = 6;                        // slices in the ring
constexpr int kSliceBytes = kHalf * kSliceK * 2;  // 16 KB
// Slices loaded ahead of the one multiplied: slice i + kAhead reuses slice i - 2's buffer, which
// every warpgroup of the cluster released one slice after multiplying it (its wait<1>).
constexpr int kAhead = kStages - 2;
constexpr int kBoxCols = 64;                                                 // a TMA box's columns: 128 bytes
constexpr int kBoxBytes = kBoxCols * kRows * 2;                              // an x box: 16 KB
constexpr int kTileBytes = kRows * kWidth * 2;                               // 64 KB
constexpr int kAlign = 1024;                                                 // the swizzle pattern's period
constexpr int kSmemBytes = kAlign + 2 * kTileBytes + kStages * kSliceBytes;  // 225 KB, dynamic
constexpr int kStaticBytes = 2 * kWidth * 2 + (2 * kStages + 4 + 4) * 8;     // b1, b2 and the mbarriers
constexpr int kStaticPadding = 128;  // what the compiler may add between them (ptxas: 1,280 bytes for 1,184)
constexpr uint32_t kGroupBytes = 8 * kBoxCols * 2;  // 8 rows of a box: the descriptors' stride
constexpr uint32_t kStepBytes = 32;                 // one k step (16 columns) inside a box
// The staggered form (kStagger): the second warpgroup runs kStaggerSlices slices behind the
// first, so that each one's epilogues fall under the other's products (they all came at the
// phases' ends at once: 24 us of 71 in session 16's form). Each warpgroup stores its own 64
// rows and says when they left the x buffer (xempty), the next x tile loads halfway through a
// tile, and slices load one fewer ahead (a buffer is free only once the lagging warpgroup is
// done with it). A producer warp of its own would cost registers: 9 warps a block get 168 a
// thread (the SM's four register files split by warps), and the warpgroups need 180. On by
// default: 0.057 ms against 0.059 (H100, session 18; stagger_setting).
constexpr int kStaggerSlices = 2;
template <bool kStagger>
constexpr int kSlicesAhead = kStagger ? kAhead - 1 : kAhead;

#if defined(__CUDA_ARCH_FEAT_SM90_ALL)

// Byte offset of element (r, k) of an x tile (4 swizzled boxes of 64 columns).
__device__ __forceinline__ uint32_t tile_offset(int r, int k) {
  return (k / kBoxCols) * kBoxBytes + r * 128 + ((((k % kBoxCols) >> 3) ^ (r & 7)) << 4) + (k & 7) * 2;
}

__device__ __forceinline__ uint32_t pack_relu(float a, float b) {
  const __half2 h = __floats2half2_rn(a < 0.f ? 0.f : a, b < 0.f ? 0.f : b);
  return *reinterpret_cast<const uint32_t*>(&h);
}

template <int kCluster, bool kStagger, bool kGather>
__global__ void __launch_bounds__(kThreads, 1)
    channel_mlp_wgmma_k(const __grid_constant__ CUtensorMap x_map, const __grid_constant__ CUtensorMap y_map,
                        const __grid_constant__ CUtensorMap w1_map, const __grid_constant__ CUtensorMap w2_map,
                        const __half* __restrict__ b1, const __half* __restrict__ b2, int64_t tiles,
                        int64_t halves, GatherView<__half> gather, bool by_box) {
  pdl_launch_dependents();
  extern __shared__ __align__(128) unsigned char smem_raw[];
  __shared__ __align__(16) __half bias_s[2][kWidth];  // b1, b2
  __shared__ __align__(8) uint64_t full[kStages];     // a slice landed (all kCluster parts)
  __shared__ __align__(8) uint64_t empty[kStages];    // every warpgroup of the cluster is done with it
  __shared__ __align__(8) uint64_t xfull[2];          // an x tile landed in buffer 0 / 1
  __shared__ __align__(8) uint64_t xempty[2];         // kStagger: both warpgroups' y left buffer 0 / 1
  // by_box: the block's first tile box by box (xfull[0] then completes first for tile 2), so
  // that its first slices start on the first box rather than on all four: every SM loads its
  // first tile from DRAM at once (session 23's samples: that wait 6 % of the kernel's).
  __shared__ __align__(8) uint64_t xfirst[kWidth / kBoxCols];
  static_assert(sizeof(bias_s) + sizeof(full) + sizeof(empty) + sizeof(xfull) + sizeof(xempty) + sizeof(xfirst) ==
                    kStaticBytes,
                "the opt-in check counts them");
  constexpr int kPartRows = kHalf / kCluster;  // a block's rows of every slice (a box of the weight maps)
  // The swizzle is a function of the address bits: boxes on 1,024-byte boundaries.
  unsigned char* smem = smem_raw + ((kAlign - wgmma::smem_address(smem_raw) % kAlign) % kAlign);
  unsigned char* xbuf = smem;                   // two x tiles (then y)
  unsigned char* ring = smem + 2 * kTileBytes;  // kStages weight slices
  const int tid = threadIdx.x, wg = tid >> 7, warp = (tid >> 5) & 3, lane = tid & 31;
  const uint32_t rank = kCluster > 1 ? cluster_rank() : 0;
  // Tile t of this block: t-th round of the cluster, whose blocks take kCluster adjacent tiles.
  // Every block of a cluster runs the same rounds (it loads parts of the others' slices); a tile
  // past the last is all rows past M (zero, not stored).
  // Balanced (halves > 0, the staggered form without clusters only: the host's choice): the
  // block takes a run of the grid's 64-row halves [h0, h1), ~1 / G of them, tile t its halves
  // h0 + 2t and h0 + 2t + 1, the second warpgroup idle where that is h1 (only in a last tile:
  // its rows are the next block's, loaded with the tile, never multiplied or stored). At the
  // model's 458 tiles on 132 SMs, tiles in turn leave 70 SMs idle through a fourth round.
  const bool balanced = kCluster == 1 && kStagger && halves > 0;
  const int64_t per_round = static_cast<int64_t>(gridDim.x), first = blockIdx.x - rank;
  const int64_t h0 = blockIdx.x * halves / per_round, h1 = (blockIdx.x + 1) * halves / per_round;
  // (Rounds and slice counts in 32 bits: rows below 2^31, the host checks.)
  const int rounds = static_cast<int>(balanced ? (h1 - h0 + 1) / 2
                                      : tiles > first ? (tiles - first + per_round - 1) / per_round : 0);
  const int slices_total = rounds * kSlicesPerTile;
  auto first_row = [&](int t) {
    return static_cast<int>(balanced ? (h0 + 2 * t) * 64 : (t * per_round + first + rank) * kRows);
  };
  auto active = [&](int t) { return !balanced || h0 + 2 * t + wg < h1; };  // this warpgroup has rows in tile t

  // The x tile of round t into buffer t % 2 (rows past M are zero); one thread.
  auto load_x = [&](int t) {
    unsigned char* xt = xbuf + (t & 1) * kTileBytes;
    arrive_expect(&xfull[t & 1], kTileBytes);
#pragma unroll
    for (int b = 0; b < kWidth / kBoxCols; ++b)
      tma_load<1>(xt + b * kBoxBytes, &x_map, b * kBoxCols, first_row(t), &xfull[t & 1]);
  };
  auto load_first_x = [&] {  // tile 0's, into buffer 0, box b on xfirst[b]
#pragma unroll
    for (int b = 0; b < kWidth / kBoxCols; ++b) {
      arrive_expect(&xfirst[b], kBoxBytes);
      tma_load<1>(xbuf + b * kBoxBytes, &x_map, b * kBoxCols, first_row(0), &xfirst[b]);
    }
  };
  // The next slice of the block's (tile after tile), slice s of its tile, into its ring buffer:
  // this block's part, multicast to the cluster; thread 0, whose position in the ring is `made`
  // (after `produced` slices).
  RingPosition<kStages> made;
  int produced = 0;
  auto produce = [&](int s) {
    const uint32_t stage = made.stage;
    if (produced++ >= kStages) wait_parity(&empty[stage], made.parity ^ 1);  // its last use released
    made.advance();
    arrive_expect(&full[stage], kSliceBytes);
    const int phase = s / kSlicesPerPhase;
    const CUtensorMap* w = phase < 2 ? &w1_map : &w2_map;
    const int col = (s % kSlicesPerPhase) * kSliceK, row = (phase % 2) * kHalf;
    unsigned char* dst = ring + stage * kSliceBytes;
    if (kCluster == 1) {
      for (int part = 0; part < kHalf / kPartRows; ++part)
        tma_load<1>(dst + part * kPartRows * 128, w, col, row + part * kPartRows, &full[stage]);
    } else {  // this block's rows, to every block of the cluster
      tma_load<kCluster>(dst + rank * kPartRows * 128, w, col, row + static_cast<int>(rank) * kPartRows, &full[stage]);
    }
  };
  // Ring buffer `stage` is free as far as this warpgroup goes: tell every block of the cluster.
  auto release = [&](uint32_t stage) {
    if constexpr (kCluster == 1) {  // (this block's barrier: no cluster address to map)
      if ((tid & 127) == 0) arrive(&empty[stage]);
    } else if ((tid & 127) < kCluster) {
      arrive_in(&empty[stage], tid & 127);
    }
  };

  if (tid == 0) {
    for (int s = 0; s < kStages; ++s) {
      barrier_init(&full[s], 1);
      barrier_init(&empty[s], 2 * kCluster);
    }
    for (int b = 0; b < 2; ++b) barrier_init(&xfull[b], 1), barrier_init(&xempty[b], 2);
    for (int b = 0; b < kWidth / kBoxCols; ++b) barrier_init(&xfirst[b], 1);
    fence_barrier_init();
  }
  for (int c = tid; c < kWidth; c += kThreads) bias_s[0][c] = b1[c], bias_s[1][c] = b2[c];
  cluster_sync();  // the barriers exist in every block before any multicast lands (also __syncthreads)
  pdl_wait();      // x, the grid rows, y: the chain's (the set-up above ran under the kernel before)
  if (tid == 0) {
    if (rounds > 0) by_box ? load_first_x() : load_x(0);
    for (int i = 0; i < kSlicesAhead<kStagger> && i < slices_total; ++i) produce(i);
  }

  float acc[64];                 // a phase's 64 x 128 products
  uint32_t hid[kWidth / 16][4];  // the hidden layer as A fragments, one a k step
  const int r0 = wg * 64 + warp * 16 + (lane >> 2), c0 = 2 * (lane & 3);  // the thread's first row, column

  // relu(acc + b1) into the hidden layer's A fragments for columns [h kHalf, (h + 1) kHalf).
  auto hidden_half = [&](int h) {
#pragma unroll
    for (int c = 0; c < kHalf / 16; ++c) {
      const int col = h * kHalf + 16 * c + c0;
      const float2 lo = __half22float2(*reinterpret_cast<const __half2*>(&bias_s[0][col]));
      const float2 hi = __half22float2(*reinterpret_cast<const __half2*>(&bias_s[0][col + 8]));
      uint32_t(&f)[4] = hid[h * kHalf / 16 + c];
      f[0] = pack_relu(acc[8 * c + 0] + lo.x, acc[8 * c + 1] + lo.y);  // row r0, columns col, col + 1
      f[1] = pack_relu(acc[8 * c + 2] + lo.x, acc[8 * c + 3] + lo.y);  // row r0 + 8
      f[2] = pack_relu(acc[8 * c + 4] + hi.x, acc[8 * c + 5] + hi.y);  // row r0, columns + 8
      f[3] = pack_relu(acc[8 * c + 6] + hi.x, acc[8 * c + 7] + hi.y);  // row r0 + 8, columns + 8
    }
  };
  // kGather: the spatial mix's gather and residual into this warpgroup's 64 rows of the tile
  // before its products read them, s = x + filtered[cell] (fp32 sums rounded once to fp16, as
  // gather_add_last_k: the same s bit for bit). A warp takes rows 64 wg + warp + 4 k (k < 16);
  // lane k < 16 finds row k's cell (row_cell) and shuffles hand it on. A box (64 columns) at a
  // time, each added just before the first product that reads it (phase 0's slice b reads box b
  // only), its loads issued two slices ahead under the products: boxes 0 and 1 of the next tile
  // in phase 3, boxes 2 and 3 in slices 0 and 1. (All 16 rows' loads at the tile's start, the
  // SMs' gathers all at once: 0.074 ms at the model's shape against 0.069; the adds in half2
  // arithmetic with each tile's box 0 added in the tile before, under its products: 0.070
  // against 0.068; H100, session 19.)
  auto row_cell_of = [&](int t) { return row_cell(gather, first_row(t), wg, warp, lane); };
  auto load_box_of = [&](uint4 (&r)[4], long long cells, int b) {
    load_box<kWidth, kBoxCols>(r, gather, cells, b, lane);
  };
  auto add_chunk = [](uint4 v, const uint4& f) {
    __half2* vh = reinterpret_cast<__half2*>(&v);
    const __half2* fh = reinterpret_cast<const __half2*>(&f);
#pragma unroll
    for (int e = 0; e < 4; ++e) {
      const float2 a = __half22float2(vh[e]), b = __half22float2(fh[e]);
      vh[e] = __floats2half2_rn(a.x + b.x, a.y + b.y);
    }
    return v;
  };
  // (The four chunks read before any is written, as y_half's residuals.)
  auto add_box = [&](unsigned char* xt, const uint4 (&r)[4], int b) {
    uint4* q[4];
    uint4 v[4];
#pragma unroll
    for (int i = 0; i < 4; ++i) {
      q[i] = reinterpret_cast<uint4*>(xt + tile_offset(wg * 64 + warp + 4 * (4 * i + (lane >> 3)),
                                                       b * kBoxCols + 8 * (lane & 7)));
      v[i] = *q[i];
    }
#pragma unroll
    for (int i = 0; i < 4; ++i) *q[i] = add_chunk(v[i], r[i]);
    wgmma::fence_proxy_async();  // the writes visible to the products' (async proxy) reads
    named_sync(2 + wg, 128);     // the warpgroup's 64 rows of the box all written
  };
  // y = acc + b2 + x for columns [h kHalf, (h + 1) kHalf), over the x tile. The residuals and
  // biases of kYGroup column groups are read before any of their y is written: a write over the
  // tile may alias a later read for all the compiler knows, so read-write in turn waited out
  // each read's latency (session 23's warp samples: the y epilogues 36 % of the fp16 kernel's,
  // mostly on its residual's loads).
  auto y_half = [&](unsigned char* xt, int h) {
    constexpr int kYGroup = 16;  // (all of the half: 32 registers of residuals, 179-215 in all)
#pragma unroll
    for (int j0 = 0; j0 < kHalf / 8; j0 += kYGroup) {
      __half2 res[kYGroup][2], bias[kYGroup];
#pragma unroll
      for (int j = 0; j < kYGroup; ++j) {
        const int c = h * kHalf + 8 * (j0 + j) + c0;
        bias[j] = *reinterpret_cast<const __half2*>(&bias_s[1][c]);
#pragma unroll
        for (int e = 0; e < 2; ++e) res[j][e] = *reinterpret_cast<const __half2*>(xt + tile_offset(r0 + 8 * e, c));
      }
#pragma unroll
      for (int j = 0; j < kYGroup; ++j) {
        const int c = h * kHalf + 8 * (j0 + j) + c0;
        const float2 b = __half22float2(bias[j]);
#pragma unroll
        for (int e = 0; e < 2; ++e) {
          const float2 r = __half22float2(res[j][e]);
          const float* a = &acc[4 * (j0 + j) + 2 * e];
          *reinterpret_cast<__half2*>(xt + tile_offset(r0 + 8 * e, c)) =
              __floats2half2_rn(a[0] + b.x + r.x, a[1] + b.y + r.y);
        }
      }
    }
  };
  // The tile's y out of its buffer, once every thread wrote its part (rows past M are not
  // stored); staggered, each warpgroup its own 64 rows (y_map's boxes are 64 rows then).
  auto store_tile = [&](const unsigned char* xt, int t) {
    wgmma::fence_proxy_async();  // this thread's y writes visible to the TMA's reads
    if constexpr (kStagger) {
      named_sync(2 + wg, 128);
      if ((tid & 127) == 0) {
#pragma unroll
        for (int b = 0; b < kWidth / kBoxCols; ++b)
          tma_store(&y_map, b * kBoxCols, first_row(t) + 64 * wg, xt + b * kBoxBytes + wg * 64 * 128);
        tma_commit();
      }
    } else {
      __syncthreads();
      if (tid == 0) {
#pragma unroll
        for (int b = 0; b < kWidth / kBoxCols; ++b) tma_store(&y_map, b * kBoxCols, first_row(t), xt + b * kBoxBytes);
        tma_commit();
      }
    }
  };

  uint4 box_a[4], box_b[4];  // kGather: the boxes loaded ahead (even, odd)
  long long cells_now = -1, cells_next = -1;  // kGather: row_cell of this tile, of the next
  if (kGather && rounds > 0) {
    cells_now = row_cell_of(0);
    load_box_of(box_a, cells_now, 0);
    load_box_of(box_b, cells_now, 1);
  }
  if (kStagger && wg == 1 && rounds > 0) named_sync(1, kThreads);  // start kStaggerSlices behind
  // This warpgroup's slice in the ring, and the one before it (released one slice late); the
  // B operands' descriptor at the ring's first slice (the others a fixed offset from it).
  RingPosition<kStages> pos;
  uint32_t before = 0;
  const uint64_t ring_desc = wgmma::swizzled_descriptor(wgmma::smem_address(ring));
  for (int t = 0; t < rounds; ++t) {
    if (!active(t)) {  // an idle warpgroup (balanced, so staggered; a last tile): it says tile t - 1's
                       // y left its buffer, waits on and releases every slice, as the barriers count
                       // it, and does nothing else
#pragma unroll 1  // (not unrolled: no products to schedule, and the instruction cache is short)
      for (int s = 0; s < kSlicesPerTile; ++s) {
        if (s == kStaggerSlices && t >= 1 && (tid & 127) == 0) {
          tma_wait_stores<true>();
          arrive(&xempty[(t - 1) & 1]);
        }
        wait_parity(&full[pos.stage], pos.parity);
        release(pos.stage);
        pos.advance();
      }
      continue;
    }
    unsigned char* xt = xbuf + (t & 1) * kTileBytes;
    // The A operands' descriptor at this warpgroup's rows of the tile's box 0 (the others a fixed
    // offset from it).
    const uint64_t x_desc = wgmma::swizzled_descriptor(wgmma::smem_address(xt) + wg * 8 * kGroupBytes);
    // (Buffer t % 2's earlier tiles: t / 2, less tile 0 where it came by_box.)
    if (!by_box || t > 0)
      wait_parity(&xfull[t & 1], static_cast<uint32_t>(((t >> 1) - (by_box && !(t & 1) ? 1 : 0)) & 1));
    if (!kStagger && tid == 0 && t + 1 < rounds) {
      tma_wait_stores<true>();  // tile t - 1's y has left the buffer that takes tile t + 1
      load_x(t + 1);
    }
#pragma unroll
    for (int s = 0; s < kSlicesPerTile; ++s) {
      const int i = t * kSlicesPerTile + s;  // the block's slice
      const int phase = s / kSlicesPerPhase, j = s % kSlicesPerPhase;
      if (tid == 0 && i + kSlicesAhead<kStagger> < slices_total)
        produce((s + kSlicesAhead<kStagger>) % kSlicesPerTile);
      if (kStagger && s == kStaggerSlices) {
        if (t == 0 && wg == 0) named_arrive(1, kThreads);  // the second warpgroup may start
        if (t >= 1 && (tid & 127) == 0) {  // tile t - 1's y has left its buffer (read long ago)
          tma_wait_stores<true>();
          arrive(&xempty[(t - 1) & 1]);
        }
      }
      // Halfway through tile t, tile t + 1's x into the buffer that tile t - 1's y left (both
      // warpgroups told so at their slice kStaggerSlices of tile t).
      if (kStagger && tid == 0 && s == kSlicesPerTile / 2 && t + 1 < rounds) {
        if (t >= 1) wait_parity(&xempty[(t + 1) & 1], static_cast<uint32_t>(((t - 1) >> 1) & 1));
        load_x(t + 1);
      }
      if (by_box && t == 0 && s < kWidth / kBoxCols) wait_parity(&xfirst[s], 0);  // phase 0's slice s reads box s only
      if constexpr (kGather) {
        if (s < 4) add_box(xt, s % 2 == 0 ? box_a : box_b, s);  // box s before the products that read it
        if (s == 4 && t + 1 < rounds) cells_next = row_cell_of(t + 1);
      }
      wait_parity(&full[pos.stage], pos.parity);
      const uint64_t slice = wgmma::descriptor_plus(ring_desc, pos.stage * kSliceBytes);
      if (j > 0) wgmma::fence_operands(acc);  // (a phase's first step writes them without reading)
      wgmma::fence();
#pragma unroll
      for (int kk = 0; kk < kStepsPerSlice; ++kk) {
        const int step = j * kStepsPerSlice + kk;  // of the phase's 16
        const uint64_t b = wgmma::descriptor_plus(slice, kk * kStepBytes);
        if (phase < 2) {  // x w1[half]^T, x from the tile
          const uint64_t a = wgmma::descriptor_plus(x_desc, (step / 4) * kBoxBytes + (step % 4) * kStepBytes);
          if (step == 0)
            wgmma::mma_ss_n128_first(acc, a, b);
          else
            wgmma::mma_ss_n128(acc, a, b);
        } else if (step == 0) {  // hidden w2[half]^T, the hidden layer from the registers
          wgmma::mma_rs_n128_first(acc, hid[step], b);
        } else {
          wgmma::mma_rs_n128(acc, hid[step], b);
        }
      }
      wgmma::commit();
      if constexpr (kGather) {  // the loads two slices ahead of their adds, under these products
        if (s < 2) load_box_of(s == 0 ? box_a : box_b, cells_now, s + 2);
        if (s == 13 && t + 1 < rounds) {
          load_box_of(box_a, cells_next, 0);
          load_box_of(box_b, cells_next, 1);
          cells_now = cells_next;
        }
      }
      if (j == kSlicesPerPhase - 1) {  // the phase's products done: use them
        wgmma::wait<0>();
        release(before);
        release(pos.stage);
        wgmma::fence_operands(acc);
        if (phase < 2) {
          hidden_half(phase);
        } else {
          y_half(xt, phase - 2);
          if (phase == 3) store_tile(xt, t);
        }
      } else {
        wgmma::wait<1>();  // slice i - 1's products are done
        if (j > 0) release(before);
      }
      before = pos.stage;
      pos.advance();
    }
  }
  if (kStagger ? (tid & 127) == 0 : tid == 0) tma_wait_stores<false>();
  cluster_sync();  // no block leaves while another may still multicast to it or arrive on its barriers
}

#else
template <int kCluster, bool kStagger, bool kGather>
__global__ void __launch_bounds__(kThreads, 1)
    channel_mlp_wgmma_k(const __grid_constant__ CUtensorMap, const __grid_constant__ CUtensorMap,
                        const __grid_constant__ CUtensorMap, const __grid_constant__ CUtensorMap,
                        const __half* __restrict__, const __half* __restrict__, int64_t, int64_t,
                        GatherView<__half>, bool) {
  __trap();  // not built for sm_90a: the host never launches it (channel_mlp_last_f16_wgmma)
}
#endif

// The cluster size: WAFFLE_WGMMA_CLUSTER = 1 or 2 in the environment, else kClusterByDefault.
constexpr int kClusterByDefault = 1;
std::atomic<int>& cluster_setting() {
  static std::atomic<int> n{[] {
    const char* v = std::getenv("WAFFLE_WGMMA_CLUSTER");
    const int n = v ? std::atoi(v) : 0;
    return n == 1 || n == 2 ? n : kClusterByDefault;
  }()};
  return n;
}
// The staggered form, on by default (0.057 ms against 0.059, H100, session 18):
// WAFFLE_WGMMA_STAGGER = 0 in the environment switches it off.
std::atomic<bool>& stagger_setting() {
  static std::atomic<bool> on{env_switch("WAFFLE_WGMMA_STAGGER", true)};
  return on;
}

// The first tile box by box (both channel mixes' kernels: by_box): on unless
// WAFFLE_WGMMA_FIRST_TILE_BY_BOX=0 (built in session 23 after its device time; the same loads
// and bits, the switch kept until it is measured).
std::atomic<bool>& first_tile_by_box_setting() {
  static std::atomic<bool> on{env_switch("WAFFLE_WGMMA_FIRST_TILE_BY_BOX", true)};
  return on;
}

// Balanced tiles (the staggered form without clusters): on unless WAFFLE_WGMMA_BALANCED=0
// (session 22, H200: the same bits; gathered 0.058 ms a layer against 0.060-0.061, the L48
// fp16 network 6.3 ms against 6.3-6.4).
std::atomic<bool>& balanced_setting() {
  static std::atomic<bool> on{env_switch("WAFFLE_WGMMA_BALANCED", true)};
  return on;
}

// The gathered residual in the kernel's tile loads (GatheredRows): on by default (H100, session
// 19: the L48 fp16 network alone 6.6 ms against 7.2, the benchmark 0.069 ms against the gather
// pass + kernel's 0.084); WAFFLE_WGMMA_GATHER = 0 in the environment switches it off, and then
// channel_mlp_last_f16_wgmma_fwd declines rows (the op gathers first).
std::atomic<bool>& gather_setting() {
  static std::atomic<bool> on{env_switch("WAFFLE_WGMMA_GATHER", true)};
  return on;
}

// A 2-d tensor map of a row-major [rows, 256] half matrix at `base`, boxes of 64 columns x
// box_rows rows.
CUtensorMap tensor_map(const void* base, int64_t rows, int box_rows) {
  return tma::row_tensor_map(base, CU_TENSOR_MAP_DATA_TYPE_FLOAT16, 2, rows, kWidth, kBoxCols, box_rows,
                             "channel_mlp (fp16, wgmma)");
}

// The clusters of the kernel that fit on the device at once (a cluster's blocks share a GPC).
int clusters_that_fit(const void* kernel, cudaLaunchConfig_t cfg) {
  WAFFLE_CUDA_CHECK(cudaFuncSetAttribute(kernel, cudaFuncAttributeMaxDynamicSharedMemorySize, kSmemBytes));
  cfg.gridDim = dim3(static_cast<unsigned>(device_attribute<cudaDevAttrMultiProcessorCount>()));
  int n = 0;
  WAFFLE_CUDA_CHECK(cudaOccupancyMaxActiveClusters(&n, kernel, &cfg));
  WAFFLE_CHECK(n > 0, "channel_mlp (fp16, wgmma): no cluster of ", cfg.attrs[0].val.clusterDim.x,
               " blocks fits this device");
  return n;
}

template <int kCluster, bool kStagger, bool kGather>
void launch(const void* x, const void* w1, const void* b1, const void* w2, const void* b2, void* y, int64_t M,
            const GatherView<__half>& gather, Stream st) {
  cudaLaunchAttribute attrs[2]{};  // the cluster's, and room for launch_chained's
  attrs[0].id = cudaLaunchAttributeClusterDimension;
  attrs[0].val.clusterDim.x = kCluster;
  attrs[0].val.clusterDim.y = 1;
  attrs[0].val.clusterDim.z = 1;
  cudaLaunchConfig_t cfg{};
  cfg.blockDim = dim3(kThreads);
  cfg.dynamicSmemBytes = kSmemBytes;
  cfg.attrs = attrs;
  cfg.numAttrs = 1;
  static const int fit =
      clusters_that_fit(reinterpret_cast<const void*>(&channel_mlp_wgmma_k<kCluster, kStagger, kGather>), cfg);
  const int64_t tiles = (M + kRows - 1) / kRows;
  const int64_t clusters = std::min<int64_t>(fit, (tiles + kCluster - 1) / kCluster);
  cfg.gridDim = dim3(static_cast<unsigned>(clusters * kCluster));
  cfg.stream = as_cuda(st);
  const int part_rows = kHalf / kCluster;
  const int64_t halves = kCluster == 1 && kStagger && balanced_setting().load() ? (M + 63) / 64 : 0;
  launch_chained(cfg, channel_mlp_wgmma_k<kCluster, kStagger, kGather>, tensor_map(x, M, kRows),
                 tensor_map(y, M, kStagger ? kRows / 2 : kRows), tensor_map(w1, kWidth, part_rows),
                 tensor_map(w2, kWidth, part_rows), static_cast<const __half*>(b1), static_cast<const __half*>(b2),
                 tiles, halves, gather, first_tile_by_box_setting().load());
  WAFFLE_CUDA_LAUNCH_CHECK("channel_mlp (fp16, wgmma)");
}

}  // namespace

int set_channel_mlp_wgmma_cluster(int blocks) {
  WAFFLE_CHECK(blocks == 1 || blocks == 2, "channel_mlp (fp16, wgmma): clusters of 1 or 2 blocks, not ", blocks);
  return cluster_setting().exchange(blocks);
}

bool set_channel_mlp_wgmma_stagger(bool on) { return stagger_setting().exchange(on); }
bool set_channel_mlp_wgmma_gather(bool on) { return gather_setting().exchange(on); }
bool set_channel_mlp_wgmma_balanced(bool on) { return balanced_setting().exchange(on); }
bool set_channel_mlp_first_tile_by_box(bool on) { return first_tile_by_box_setting().exchange(on); }
bool channel_mlp_first_tile_by_box() { return first_tile_by_box_setting().load(); }

bool channel_mlp_last_f16_wgmma(const MlpShape& s) {
  return s.F == kWidth && s.H == kWidth && wgmma_on(WgmmaKernel::kChannelMix) &&
         device_attribute<cudaDevAttrMaxSharedMemoryPerBlockOptin>() >= kSmemBytes + kStaticBytes + kStaticPadding;
}

bool channel_mlp_last_f16_wgmma_fwd(const void* x, const void* w1, const void* b1, const void* w2, const void* b2,
                                    void* y, const MlpShape& s, Stream st, const GatheredRows* rows) {
  if (!channel_mlp_last_f16_wgmma(s) || (rows && !gather_setting().load())) return false;
  for (const void* p : {x, w1, b1, w2, b2, static_cast<const void*>(y), rows ? rows->grid : x})
    if (!aligned16(p)) return false;
  const int64_t M = s.B * s.N;
  if (M == 0) return true;
  // The tile rows a block addresses (tiles past the last included) stay below 2^31.
  WAFFLE_CHECK(M < (int64_t{1} << 30), "channel_mlp (fp16, wgmma): ", M, " tokens, the kernel takes fewer than 2^30");
  const bool stagger = stagger_setting().load();
  if (rows) {  // the gathered residual: clusters of 1 (the default) only, fewer kernels to build
    const GatherView<__half> g{static_cast<const __half*>(rows->grid), rows->idx, M, s.B, s.N, rows->cells};
    (stagger ? launch<1, true, true> : launch<1, false, true>)(x, w1, b1, w2, b2, y, M, g, st);
    return true;
  }
  auto* run = cluster_setting().load() == 2 ? (stagger ? launch<2, true, false> : launch<2, false, false>)
                                            : (stagger ? launch<1, true, false> : launch<1, false, false>);
  run(x, w1, b1, w2, b2, y, M, GatherView<__half>{}, st);
  return true;
}

}  // namespace waffle::kernels::cuda
