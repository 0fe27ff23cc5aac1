// The TF32 channels-last channel mix in one kernel on Hopper's TF32 warpgroup products (wgmma,
// sm_90a): y = s + w2 relu(w1 s + b1) + b2 with s = x, or with GatheredRows s = x + grid[cell]
// (the spatial mix's gather, made here), x [M, 256] fp32 (the --precision tf32 trunk), F = H = 256.
// cuBLASLt's two TF32 products (channel_mlp_last.cu) write the 60 MB hidden layer and read it
// back, and the f32 gather pass before them writes and reads the tokens once more: 2 x 55.7 +
// 41.7 us a layer on an H100 (session 19, ncu). Here, as in the fp16 kernel
// (channel_mlp_last_wgmma.cu, whose mbarrier and TMA pieces kernels/cuda/tma.cuh shares):
//   - a persistent block an SM takes tiles of 128 points, its two warpgroups 64 rows each
//     (balanced, the default: each block an equal run of 64-row halves, 6 or 7 at the model's
//     shape, rather than 3 or 4 tiles in turn); the weights stream through a ring of 16 KB
//     slices (32 fp32 columns x 128 rows) by TMA with full / empty mbarriers, thread 0 producing;
//   - fp32 doubles the tile: one 128 KB x buffer (8 swizzled boxes of 32 columns), so each
//     warpgroup stores its own 64 rows of y and reloads its rows of the next tile (thread 32 of
//     the warpgroup), which it asked into L2 halfway through the tile. Split (kSplit, the
//     default): y's first half (boxes 0-3) leaves after phase 2 and the next tile's boxes 0-3
//     come in under phase 3's products (which read only the hidden layer and boxes 4-7); boxes
//     4-7 leave at the tile's end and come in under the next tile's first four slices, which
//     read boxes 0-3 only: the reload waits on no products. Otherwise all 8 at the tile's end;
//   - four phases of 64 x 128 products a warpgroup (wgmma m64n128k8, 32 k steps a phase): the
//     hidden layer's halves s w1[half]^T with both operands in shared memory, relu(. + b1)
//     rounded to TF32 into the next products' A fragments (all 256 hidden channels: 128
//     registers), then y's halves hidden w2p[half]^T;
//   - the fp32 accumulator fragment holds columns (2q, 2q + 1) of each 8, the TF32 A fragment
//     (q, q + 4): taking the one as the other reads a k step's hidden channels in the order 0,
//     2, 4, 6, 1, 3, 5, 7, so w2's columns are permuted that way first (w2p, prepare_weights_k
//     with wgmma::tf32_fragment_column, as the TF32 embedding places its w2: with w1's rounding
//     a 512 KB pass, which a folded model makes once, ops::tf32_mlp_weights, and a bare call
//     each time);
//   - with GatheredRows, box b of this warpgroup's rows gets its grid rows added just before
//     the first product that reads it (phase 0's slice b), loaded two slices ahead (fp32 sums:
//     the gather pass's values bit for bit).
// Roundings: every product operand to TF32 to nearest, as cuBLASLt's -- w1 and w2 by
// prepare_weights_k, the hidden layer as it goes into its fragments, s stored biased in the tile
// (wgmma::tf32_biased: the products, which truncate, see it rounded; the residual takes it back
// exact) -- then fp32 sums and epilogues. (Truncated operands, this kernel's first form, put
// the trained L12's TF32 labels at 99.83-99.92 % of strict's a KITTI scan.) cuBLASLt's products
// differ in their order of sums, so the two agree within the TF32 bound
// (tests/test_channel_mlp_tf32.cpp).
// One fixed order: deterministic. The ReLU keeps a NaN (v < 0 ? 0 : v). On by default since
// session 20 (WgmmaKernel::kChannelMixTf32; bench/RESULTS.md).
#include <algorithm>
#include <atomic>
#include <climits>
#include <type_traits>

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
constexpr int kHalf = kWidth / 2;
constexpr int kRows = 128;     // points a tile
constexpr int kThreads = 256;  // two warpgroups
constexpr int kBoxCols = 32;   // fp32 columns a TMA box: 128 bytes
constexpr int kBoxes = kWidth / kBoxCols;
constexpr int kBoxBytes = kBoxCols * 4 * kRows;  // a box of the x tile: 16 KB
constexpr int kWgBoxBytes = kBoxBytes / 2;       // a warpgroup's 64 rows of it
constexpr int kTileBytes = kRows * kWidth * 4;   // 128 KB
constexpr int kPhases = 4, kSlicesPerPhase = kBoxes, kSlicesPerTile = kPhases * kSlicesPerPhase;
constexpr int kStepsPerSlice = kBoxCols / 8;     // TF32 k steps of 8
constexpr int kStages = 6;                       // slices in the ring
constexpr int kSliceBytes = kHalf * kBoxCols * 4;  // 16 KB
constexpr int kAhead = kStages - 2;  // slice i + kAhead reuses slice i - 2's buffer (released at i - 1)
constexpr int kAlign = 1024;         // the swizzle pattern's period
constexpr int kSmemBytes = kAlign + kTileBytes + kStages * kSliceBytes;  // 225 KB, dynamic
// (The biases come through L1, not shared memory: fp32 b1 and b2 would take the 2 KB that
// the opt-in maximum leaves no room for.)
constexpr int kStaticBytes = (2 * kStages + 4 + 8) * 8;  // the mbarriers
constexpr int kStaticPadding = 128;
constexpr uint32_t kGroupBytes = 8 * 128;  // 8 rows of a box: the descriptors' stride
constexpr uint32_t kStepBytes = 32;        // one k step (8 columns) inside a box


// The products' weights rounded to TF32 to nearest (the products would truncate fp32 words),
// w1r = tf32(w1), w2p[n][tf32_fragment_column(k)] = tf32(w2[n][k]): w2's columns in the A
// fragments' k order.
__global__ void prepare_weights_k(const float* __restrict__ w1, const float* __restrict__ w2, float* __restrict__ w1r,
                                  float* __restrict__ w2p) {
  const int i = blockIdx.x * blockDim.x + threadIdx.x;
  if (i >= kWidth * kWidth) return;
  const int k = i % kWidth;
  w1r[i] = wgmma::tf32_rounded(w1[i]);
  w2p[i - k + wgmma::tf32_fragment_column(k)] = wgmma::tf32_rounded(w2[i]);
}

#if defined(__CUDA_ARCH_FEAT_SM90_ALL)

// Byte offset of fp32 element (r, k) of the x tile (8 swizzled boxes of 32 columns).
__device__ __forceinline__ uint32_t tile_offset(int r, int k) {
  return (k / kBoxCols) * kBoxBytes + r * 128 + ((((k % kBoxCols) >> 2) ^ (r & 7)) << 4) + (k & 3) * 4;
}

__device__ __forceinline__ uint32_t relu_tf32(float v) { return wgmma::to_tf32(v < 0.f ? 0.f : v); }

template <bool kGather, bool kSplit>
__global__ void __launch_bounds__(kThreads, 1)
    channel_mlp_tf32_wgmma_k(const __grid_constant__ CUtensorMap x_map, const __grid_constant__ CUtensorMap y_map,
                             const __grid_constant__ CUtensorMap w1_map, const __grid_constant__ CUtensorMap w2_map,
                             const float* __restrict__ b1, const float* __restrict__ b2, int64_t tiles,
                             int64_t halves, GatherView<float> gather, bool by_box) {
  extern __shared__ __align__(128) unsigned char smem_raw[];
  __shared__ __align__(8) uint64_t full[kStages];   // a slice landed
  __shared__ __align__(8) uint64_t empty[kStages];  // both warpgroups are done with it
  // Warpgroup w's rows of the tile landed: [w][0] boxes 0-3, [w][1] boxes 4-7 (kSplit), else [w][0] all.
  __shared__ __align__(8) uint64_t xfull[2][2];
  // kSplit and by_box: the block's first tile's boxes 0-3 landed, one by one ([w][b]; boxes
  // 4-7 on xfull[w][1]), so that its first slices start on the first box rather than on four:
  // every SM loads its first tile from DRAM at once (session 23's samples: the tile's start 14 %
  // of the kernel's). xfull[w][0] then completes first for tile 1.
  __shared__ __align__(8) uint64_t xfirst[2][kBoxes / 2];
  static_assert(sizeof(full) + sizeof(empty) + sizeof(xfull) + sizeof(xfirst) == kStaticBytes,
                "the opt-in check counts them");
  unsigned char* smem = smem_raw + ((kAlign - wgmma::smem_address(smem_raw) % kAlign) % kAlign);
  unsigned char* xt = smem;                // the x tile (then y)
  unsigned char* ring = smem + kTileBytes;  // kStages weight slices
  const int tid = threadIdx.x, wg = tid >> 7, warp = (tid >> 5) & 3, lane = tid & 31;
  const bool mover = (tid & 127) == 32;  // the warpgroup's x and y traffic (thread 0 produces the slices)
  // The block's tiles: round robin (halves 0: tile t is the grid's tile t G + b), or balanced
  // (halves > 0, the 64-row halves of the M rows): a run of them [h0, h1), ~1 / G, tile t its
  // halves h0 + 2t (warpgroup 0) and h0 + 2t + 1 (warpgroup 1, idle where that is h1: only in a
  // last tile). At the model's 458 tiles on 132 SMs round robin leaves 70 SMs idle through a
  // fourth round; balanced gives every block 6 or 7 halves.
  const bool balanced = halves > 0;
  const int64_t per_round = static_cast<int64_t>(gridDim.x);
  const int64_t h0 = blockIdx.x * halves / per_round, h1 = (blockIdx.x + 1) * halves / per_round;
  // (Rounds and slice counts in 32 bits: rows below 2^30, the host checks.)
  const int rounds = static_cast<int>(balanced ? (h1 - h0 + 1) / 2
                                      : tiles > blockIdx.x ? (tiles - blockIdx.x + per_round - 1) / per_round : 0);
  const int slices_total = rounds * kSlicesPerTile;
  // Warpgroup w's 64 rows of tile t start at base + 64 w + t step; its rows end before `end`
  // (rows below 2^30: the host checks; ints keep the gather form's registers below 256).
  const int base = static_cast<int>(balanced ? h0 * 64 : blockIdx.x * kRows);
  const int step = static_cast<int>(balanced ? 2 * 64 : per_round * kRows);
  const int end = balanced ? static_cast<int>(h1 * 64) : INT_MAX;
  auto wg_row = [&](int t, int w) { return base + 64 * w + t * step; };
  auto active = [&](int t) { return wg_row(t, wg) < end; };  // this warpgroup has rows in tile t

  // Boxes [b0, b0 + n) of this warpgroup's 64 rows of tile t into its half of them (rows past M
  // are zero), completing on `bar`.
  auto load_boxes = [&](int t, int b0, int n, uint64_t* bar) {
    arrive_expect(bar, n * kWgBoxBytes);
    for (int b = b0; b < b0 + n; ++b)
      tma_load<1>(xt + b * kBoxBytes + wg * kWgBoxBytes, &x_map, b * kBoxCols, wg_row(t, wg), bar);
  };
  const bool first_by_box = kSplit && by_box;
  auto load_first_x = [&] {  // tile 0's
    if (kSplit) {
      if (first_by_box)
        for (int b = 0; b < kBoxes / 2; ++b) load_boxes(0, b, 1, &xfirst[wg][b]);
      else
        load_boxes(0, 0, kBoxes / 2, &xfull[wg][0]);
      load_boxes(0, kBoxes / 2, kBoxes / 2, &xfull[wg][1]);
    } else {
      load_boxes(0, 0, kBoxes, &xfull[wg][0]);
    }
  };
  // Slice s of the block's next tile's (tile after tile) into its ring buffer once both
  // warpgroups freed it; thread 0, whose position in the ring is `made` (after `produced` slices).
  RingPosition<kStages> made;
  int produced = 0;
  auto produce = [&](int s) {
    if (produced >= kStages) wait_parity(&empty[made.stage], made.parity ^ 1);
    arrive_expect(&full[made.stage], kSliceBytes);
    const int phase = s / kSlicesPerPhase;
    tma_load<1>(ring + made.stage * kSliceBytes, phase < 2 ? &w1_map : &w2_map, (s % kSlicesPerPhase) * kBoxCols,
                (phase % 2) * kHalf, &full[made.stage]);
    made.advance();
    ++produced;
  };
  auto release = [&](uint32_t stage) {
    if ((tid & 127) == 0) arrive(&empty[stage]);
  };

  pdl_launch_dependents();
  if (tid == 0) {
    for (int s = 0; s < kStages; ++s) barrier_init(&full[s], 1), barrier_init(&empty[s], 2);
    for (int w = 0; w < 2; ++w) {
      barrier_init(&xfull[w][0], 1), barrier_init(&xfull[w][1], 1);
      for (int b = 0; b < kBoxes / 2; ++b) barrier_init(&xfirst[w][b], 1);
    }
    fence_barrier_init();
  }
  __syncthreads();
  pdl_wait();  // x, the grid rows, y: the chain's (the barriers' set-up above ran under the kernel before)
  if (mover && rounds > 0 && active(0)) load_first_x();
  if (tid == 0)
    for (int i = 0; i < kAhead && i < slices_total; ++i) produce(i);

  float acc[64];                // a phase's 64 x 128 products
  uint32_t hid[kWidth / 8][4];  // the hidden layer as TF32 A fragments, one a k step
  const int r0 = wg * 64 + warp * 16 + (lane >> 2), q = lane & 3;

  // relu(acc + b1) rounded to TF32 into the A fragments of hidden columns [h kHalf, (h + 1) kHalf):
  // fragment k q <- column 2q, k q + 4 <- column 2q + 1 of each 8 (w2p's order).
  auto hidden_half = [&](int h) {
#pragma unroll
    for (int c = 0; c < kHalf / 8; ++c) {
      const float2 bias = __ldg(reinterpret_cast<const float2*>(b1 + h * kHalf + 8 * c + 2 * q));
      uint32_t(&f)[4] = hid[h * kHalf / 8 + c];
      f[0] = relu_tf32(acc[4 * c + 0] + bias.x);  // row r0, column 2q
      f[1] = relu_tf32(acc[4 * c + 2] + bias.x);  // row r0 + 8, column 2q
      f[2] = relu_tf32(acc[4 * c + 1] + bias.y);  // row r0, column 2q + 1
      f[3] = relu_tf32(acc[4 * c + 3] + bias.y);  // row r0 + 8, column 2q + 1
    }
  };
  // y = acc + b2 + s for columns [h kHalf, (h + 1) kHalf), over the x tile. The residuals and
  // biases of kYGroup column groups are read before any of their y is written: a write over the
  // tile may alias a later read for all the compiler knows, so read-write in turn waited out
  // each read's latency (session 23's warp samples: short-scoreboard stalls on them).
  auto y_half = [&](int h) {
    constexpr int kYGroup = 4;  // (253-255 registers; 8 spilled)
#pragma unroll
    for (int j0 = 0; j0 < kHalf / 8; j0 += kYGroup) {
      float2 res[kYGroup][2], bias[kYGroup];
#pragma unroll
      for (int j = 0; j < kYGroup; ++j) {
        const int c = h * kHalf + 8 * (j0 + j) + 2 * q;
        bias[j] = __ldg(reinterpret_cast<const float2*>(b2 + c));
#pragma unroll
        for (int e = 0; e < 2; ++e) res[j][e] = *reinterpret_cast<const float2*>(xt + tile_offset(r0 + 8 * e, c));
      }
#pragma unroll
      for (int j = 0; j < kYGroup; ++j) {
        const int c = h * kHalf + 8 * (j0 + j) + 2 * q;
#pragma unroll
        for (int e = 0; e < 2; ++e) {  // (the residual stored biased: prepare_box)
          const float* a = &acc[4 * (j0 + j) + 2 * e];
          *reinterpret_cast<float2*>(xt + tile_offset(r0 + 8 * e, c)) =
              make_float2(a[0] + bias[j].x + wgmma::tf32_unbiased(res[j][e].x),
                          a[1] + bias[j].y + wgmma::tf32_unbiased(res[j][e].y));
        }
      }
    }
  };
  // Boxes [b0, b0 + n) of this warpgroup's 64 rows of y out, once all its threads wrote them.
  auto store_boxes = [&](int t, int b0, int n) {
    wgmma::fence_proxy_async();  // this thread's y writes visible to the TMA's reads
    named_sync(2 + wg, 128);
    if (mover) {
      for (int b = b0; b < b0 + n; ++b)
        tma_store(&y_map, b * kBoxCols, wg_row(t, wg), xt + b * kBoxBytes + wg * kWgBoxBytes);
      tma_commit();
    }
  };
  // The next tile's boxes [b0, b0 + n) in, once this thread's stores have read them (the mover).
  auto reload_boxes = [&](int t, int b0, int n, uint64_t* bar) {
    tma_wait_stores<true>();
    load_boxes(t, b0, n, bar);
  };

  // kGather: a warp takes rows 64 wg + warp + 4 k (k < 16); lane k < 16 finds row k's cell.
  auto row_cell_of = [&](int t) { return row_cell(gather, wg_row(t, wg) - 64 * wg, wg, warp, lane); };
  auto load_box_of = [&](uint4 (&r)[4], long long cells, int b) {
    load_box<kWidth, kBoxCols>(r, gather, cells, b, lane);
  };
  // Box b of this warpgroup's rows as the products read it: (kGather: + its grid rows, as
  // gather_add_last_k), stored biased (wgmma::tf32_biased) so the products see it rounded to
  // nearest and the epilogue takes the residual back exactly.
  // (The four chunks read before any is written, as y_half's residuals.)
  auto prepare_box = [&](const uint4 (&r)[4], int b) {
    float4* p[4];
    float4 x4[4];
#pragma unroll
    for (int i = 0; i < 4; ++i) {
      p[i] = reinterpret_cast<float4*>(
          xt + tile_offset(wg * 64 + warp + 4 * (4 * i + (lane >> 3)), b * kBoxCols + 4 * (lane & 7)));
      x4[i] = *p[i];
    }
#pragma unroll
    for (int i = 0; i < 4; ++i) {
      float4 v = x4[i];
      if constexpr (kGather) {
        const float4 f = *reinterpret_cast<const float4*>(&r[i]);
        v.x += f.x, v.y += f.y, v.z += f.z, v.w += f.w;
      }
      *p[i] = make_float4(wgmma::tf32_biased(v.x), wgmma::tf32_biased(v.y), wgmma::tf32_biased(v.z),
                          wgmma::tf32_biased(v.w));
    }
    wgmma::fence_proxy_async();  // the writes visible to the products' (async proxy) reads
    named_sync(2 + wg, 128);     // the warpgroup's 64 rows of the box all written
  };

  uint4 box_a[4], box_b[4];  // kGather: boxes loaded ahead (even, odd)
  long long cells = -1;
  // This warpgroup's slice in the ring, and the one before it (released one slice late).
  RingPosition<kStages> pos;
  uint32_t before = 0;
  // The operands' descriptors at the ring's first slice and at this warpgroup's rows of the
  // tile's box 0, the others a fixed offset from them (descriptor_plus).
  const uint64_t ring_desc = wgmma::swizzled_descriptor(wgmma::smem_address(ring));
  const uint64_t x_desc = wgmma::swizzled_descriptor(wgmma::smem_address(xt) + wg * 8 * kGroupBytes);
  for (int t = 0; t < rounds; ++t) {
    if (!active(t)) {  // an idle warpgroup (balanced, a last tile): it waits on and releases
                       // every slice, as the ring's barriers count it, and does nothing else
#pragma unroll 1  // (not unrolled: no products to schedule, and the instruction cache is short)
      for (int s = 0; s < kSlicesPerTile; ++s) {
        wait_parity(&full[pos.stage], pos.parity);
        release(pos.stage);
        pos.advance();
      }
      continue;
    }
    auto next = [&] { return t + 1 < rounds && active(t + 1); };  // this warpgroup's next tile
    if constexpr (kGather) {  // (the grid rows need no x: their loads run while it lands)
      cells = row_cell_of(t);
      load_box_of(box_a, cells, 0);
      load_box_of(box_b, cells, 1);
    }
    if (!first_by_box)
      wait_parity(&xfull[wg][0], static_cast<uint32_t>(t & 1));
    else if (t > 0)
      wait_parity(&xfull[wg][0], static_cast<uint32_t>((t - 1) & 1));  // (tile 0's boxes on xfirst)
    // Slice j of a phase: its products (SS: s w1[half]^T, phases 0 and 1; else hidden w2p[half]^T)
    // and what the tile does around them. Phases 2 and 3, the same products' code, run as a
    // loop (the j loop unrolled, the phase not): with the idle warpgroup's loop rolled too, 4,904
    // instructions rather than 6,776 (gathered 5,736 rather than 7,664), whose instruction
    // fetches had stalled the warps (session 23: "no instruction" 14.5 % of the warp samples ->
    // 5.9 %; the L48 TF32 network 9.4 ms against 9.8). (Phases 0 and 1 as a loop spilled the
    // gathered form: its boxes ahead stayed live through phase 1.)
    auto slice = [&](auto ss, const int phase, const int j) {
      constexpr bool kSS = decltype(ss)::value;
      const int s = phase * kSlicesPerPhase + j, i = t * kSlicesPerTile + s;  // of the tile's, of the block's
      if (tid == 0 && i + kAhead < slices_total) produce((s + kAhead) % kSlicesPerTile);
      if (kSS && phase == 0) {
        if (kSplit && j == kBoxes / 2) wait_parity(&xfull[wg][1], static_cast<uint32_t>(t & 1));
        if (first_by_box && t == 0 && j < kBoxes / 2) wait_parity(&xfirst[wg][j], 0);
        prepare_box(j % 2 == 0 ? box_a : box_b, j);  // box j before the products that read it
      }
      wait_parity(&full[pos.stage], pos.parity);
      const uint64_t ring_slice = wgmma::descriptor_plus(ring_desc, pos.stage * kSliceBytes);
      if (j > 0) wgmma::fence_operands(acc);  // (a phase's first step writes them without reading)
      wgmma::fence();
#pragma unroll
      for (int kk = 0; kk < kStepsPerSlice; ++kk) {
        const int step = j * kStepsPerSlice + kk;  // of the phase's 32
        const uint64_t b = wgmma::descriptor_plus(ring_slice, kk * kStepBytes);
        if constexpr (kSS) {  // s from the tile (box j, this warpgroup's rows)
          const uint64_t a = wgmma::descriptor_plus(x_desc, j * kBoxBytes + kk * kStepBytes);
          if (step == 0)
            wgmma::mma_tf32_ss_n128_first(acc, a, b);
          else
            wgmma::mma_tf32_ss_n128(acc, a, b);
        } else if (step == 0) {  // the hidden layer from the registers
          wgmma::mma_tf32_rs_n128_first(acc, hid[step], b);
        } else {
          wgmma::mma_tf32_rs_n128(acc, hid[step], b);
        }
      }
      wgmma::commit();
      if constexpr (kGather && kSS) {  // two boxes ahead of their adds, under these products
        if (phase == 0 && j < kBoxes - 2) load_box_of(j % 2 == 0 ? box_a : box_b, cells, j + 2);
      }
      if (!kSS && phase == 2 && j == 0 && mover && next()) {  // the next rows into L2 for their reload
#pragma unroll
        for (int b = 0; b < kBoxes; ++b) tma_prefetch(&x_map, b * kBoxCols, wg_row(t + 1, wg));
      }
      if (kSplit && mover) {  // under these products: the next tile's boxes 0-3 late in phase 3 (their
                              // y left in phase 2), this tile's boxes 4-7 (tile t - 1's y left at its end)
        if (!kSS && phase == 3 && j == 2 && next()) reload_boxes(t + 1, 0, kBoxes / 2, &xfull[wg][0]);
        if (kSS && phase == 0 && j == 0 && t > 0) reload_boxes(t, kBoxes / 2, kBoxes / 2, &xfull[wg][1]);
      }
      if (j == kSlicesPerPhase - 1) {  // the phase's products done: use them
        wgmma::wait<0>();
        release(before);
        release(pos.stage);
        wgmma::fence_operands(acc);
        if constexpr (kSS) {
          if (phase == 0)  // (the fragments' index fixed at compile time: two copies)
            hidden_half(0);
          else
            hidden_half(1);
        } else {
          y_half(phase - 2);
          if (kSplit) {  // each half of y out as it is done
            store_boxes(t, (phase - 2) * kBoxes / 2, kBoxes / 2);
          } else if (phase == 3) {  // all of y, then the next tile's rows once the store read them
            store_boxes(t, 0, kBoxes);
            if (mover && next()) reload_boxes(t + 1, 0, kBoxes, &xfull[wg][0]);
          }
        }
      } else {
        wgmma::wait<1>();  // slice i - 1's products are done
        if (j > 0) release(before);
      }
      before = pos.stage;
      pos.advance();
    };
#pragma unroll
    for (int phase = 0; phase < 2; ++phase) {
#pragma unroll
      for (int j = 0; j < kSlicesPerPhase; ++j) slice(std::true_type{}, phase, j);
    }
#pragma unroll 1
    for (int phase = 2; phase < kPhases; ++phase) {
#pragma unroll
      for (int j = 0; j < kSlicesPerPhase; ++j) slice(std::false_type{}, phase, j);
    }
  }
  if (mover) tma_wait_stores<false>();
}

#else
template <bool kGather, bool kSplit>
__global__ void __launch_bounds__(kThreads, 1)
    channel_mlp_tf32_wgmma_k(const __grid_constant__ CUtensorMap, const __grid_constant__ CUtensorMap,
                             const __grid_constant__ CUtensorMap, const __grid_constant__ CUtensorMap,
                             const float* __restrict__, const float* __restrict__, int64_t, int64_t,
                             GatherView<float>, bool) {
  __trap();  // not built for sm_90a: the host never launches it (channel_mlp_last_tf32_wgmma)
}
#endif

// The split reload (kSplit): on unless WAFFLE_TF32_SPLIT_RELOAD=0 (session 20: 0.104 ms a layer
// against the whole reload's 0.118).
std::atomic<bool>& split_setting() {
  static std::atomic<bool> on{env_switch("WAFFLE_TF32_SPLIT_RELOAD", true)};
  return on;
}
// Balanced tiles (the kernel's halves > 0): on unless WAFFLE_TF32_BALANCED=0 (session 21, H200:
// the model's 3.47 rounds of tiles cost 4 in turn; balanced 0.096 ms a layer against 0.100, the
// same bits, the L48 TF32 network 9.8-10.0 ms against 10.1-10.2).
std::atomic<bool>& balanced_setting() {
  static std::atomic<bool> on{env_switch("WAFFLE_TF32_BALANCED", true)};
  return on;
}

// A 2-d tensor map of a row-major [rows, 256] fp32 matrix, boxes of 32 columns x box_rows rows.
CUtensorMap tensor_map(const void* base, int64_t rows, int box_rows) {
  return row_tensor_map(base, CU_TENSOR_MAP_DATA_TYPE_FLOAT32, 4, rows, kWidth, kBoxCols, box_rows,
                        "channel_mlp (TF32, wgmma)");
}

template <bool kGather, bool kSplit>
void launch(const float* x, const float* w1, const float* b1, const float* w2p, const float* b2, float* y, int64_t M,
            const GatherView<float>& gather, Stream st) {
  static const bool opted_in = [] {  // above 48 KB of shared memory, asked once
    WAFFLE_CUDA_CHECK(cudaFuncSetAttribute(channel_mlp_tf32_wgmma_k<kGather, kSplit>,
                                           cudaFuncAttributeMaxDynamicSharedMemorySize, kSmemBytes));
    return true;
  }();
  (void)opted_in;
  const int64_t tiles = (M + kRows - 1) / kRows;  // a persistent block an SM
  const int64_t sms = device_attribute<cudaDevAttrMultiProcessorCount>();
  const unsigned blocks = static_cast<unsigned>(std::min<int64_t>(sms, tiles));
  const int64_t halves = balanced_setting().load() ? (M + 63) / 64 : 0;
  launch_chained(channel_mlp_tf32_wgmma_k<kGather, kSplit>, blocks, kThreads, kSmemBytes, as_cuda(st),
                 tensor_map(x, M, kRows / 2), tensor_map(y, M, kRows / 2), tensor_map(w1, kWidth, kHalf),
                 tensor_map(w2p, kWidth, kHalf), b1, b2, tiles, halves, gather, channel_mlp_first_tile_by_box());
  WAFFLE_CUDA_LAUNCH_CHECK("channel_mlp (TF32, wgmma)");
}

}  // namespace

bool set_channel_mlp_tf32_wgmma_split(bool on) { return split_setting().exchange(on); }

void channel_mlp_tf32_wgmma_weights(const float* w1, const float* w2, float* out, Stream st) {
  prepare_weights_k<<<kWidth * kWidth / 256, 256, 0, as_cuda(st)>>>(w1, w2, out, out + kWidth * kWidth);
  WAFFLE_CUDA_LAUNCH_CHECK("channel_mlp (TF32, wgmma): the weights rounded");
}
bool set_channel_mlp_tf32_wgmma_balanced(bool on) { return balanced_setting().exchange(on); }

bool channel_mlp_last_tf32_wgmma(const MlpShape& s) {
  return s.F == kWidth && s.H == kWidth && s.tf32 && wgmma_on(WgmmaKernel::kChannelMixTf32) &&
         device_attribute<cudaDevAttrMaxSharedMemoryPerBlockOptin>() >= kSmemBytes + kStaticBytes + kStaticPadding;
}

bool channel_mlp_last_tf32_wgmma_fwd(const float* x, const float* w1, const float* b1, const float* w2,
                                     const float* b2, float* y, float* weight_scratch, const MlpShape& s, Stream st,
                                     const GatheredRows* rows, bool weights_prepared) {
  if (!channel_mlp_last_tf32_wgmma(s)) return false;
  for (const void* p : {static_cast<const void*>(x), static_cast<const void*>(w1), static_cast<const void*>(b1),
                        static_cast<const void*>(w2), static_cast<const void*>(b2), static_cast<const void*>(y),
                        static_cast<const void*>(weight_scratch), rows ? rows->grid : static_cast<const void*>(x)})
    if (!aligned16(p)) return false;
  const int64_t M = s.B * s.N;
  if (M == 0) return true;
  WAFFLE_CHECK(M < (int64_t{1} << 30), "channel_mlp (TF32, wgmma): ", M, " tokens, the kernel takes fewer than 2^30");
  float *w1r = weight_scratch, *w2p = weight_scratch + kWidth * kWidth;
  // (WAFFLE_TF32_WEIGHTS_ONCE=0: made again over the caller's copy, the same values, for the A/B.)
  static const bool once = env_switch("WAFFLE_TF32_WEIGHTS_ONCE", true);
  if (!weights_prepared || !once)
    channel_mlp_tf32_wgmma_weights(w1, w2, weight_scratch, st);
  const bool split = split_setting().load();
  if (rows) {
    const GatherView<float> g{static_cast<const float*>(rows->grid), rows->idx, M, s.B, s.N, rows->cells};
    (split ? launch<true, true> : launch<true, false>)(x, w1r, b1, w2p, b2, y, M, g, st);
  } else {
    (split ? launch<false, true> : launch<false, false>)(x, w1r, b1, w2p, b2, y, M, GatherView<float>{}, st);
  }
  return true;
}

}  // namespace waffle::kernels::cuda
