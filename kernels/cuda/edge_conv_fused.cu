// edge_conv_max in one kernel with fp16 tensor-core products (see kernels/fused.h; the
// --precision fp16 embedding). The cuBLAS path (edge_conv_gemm.cu)
// writes each chunk's hidden layer and product to memory and reads them back: 4 x 58,568 x 16 x
// 256 floats, ~3.8 GB a scan, most of its 2.2 ms. Here a block holds its rows of w2 in shared
// memory for its whole life and takes tiles of 4 points x K = 16 neighbours (64 columns) in
// turn: it builds the tile's hidden layer h = relu(b1 + w1 (x[nbr] - x[n])) in shared memory (fp32
// sums, rounded once to fp16), multiplies w2 h with wmma (fp32 accumulators), and takes
// each point's max over its 16 columns straight from the accumulators. Nothing but x, nbr and y
// touches memory.
// All 256 rows of w2 (128 KB) sit in a block; two groups of 8 warps work on different tiles with
// their own hidden buffers and named barriers, so one group's hidden layer and max overlap the
// other's products. 1.01 ms at the model's shape against 2.39 ms for cuBLAS's TF32 chunks (H100,
// sessions 9 and 11). A TF32 form (fp32 w2 is 256 KB: 128 rows a block, one group) took 6.4 ms, slower
// than cuBLAS's TF32 chunks, and was removed (git history: 9ef4784).
// Fixed order everywhere (hidden sums in channel order, wmma's fixed accumulation, the max in
// column order by max_k's rule): deterministic.
#include <cuda_fp16.h>
#include <mma.h>

#include <algorithm>

#include "kernels/cuda/check.cuh"
#include "kernels/cuda/edge_differences.cuh"
#include "kernels/fused.h"
#include "kernels/max_rule.h"

namespace waffle::kernels::cuda {
namespace {

namespace wmma = nvcuda::wmma;

constexpr int kK = 16;                   // neighbours a point: one 16-column fragment
constexpr int kTilePoints = 4;           // points a tile
constexpr int kCols = kTilePoints * kK;  // 64 columns a tile
constexpr int kG = 256;                  // output channels
constexpr int kGroupWarps = 8, kGroupThreads = kGroupWarps * 32;
constexpr int kMaxF = 256, kMaxC = 8;
constexpr int kEpiLd = 20;               // floats a row of a warp's 16 x 16 max scratch

constexpr int kGroups = 2, kThreads = kGroups * kGroupThreads;
constexpr int kRowFrags = 2;  // a warp: 2 fragments of 16 rows of w2 (8 warps: all 256)
constexpr int kPad = 8;       // halves after each shared row: 16-byte aligned rows, fewer bank conflicts
static_assert(kG == kGroupWarps * kRowFrags * 16, "a group's warps cover w2's rows");

constexpr int64_t w2_halves(int F) { return int64_t(kG) * (F + kPad); }
constexpr int64_t max64(int64_t a, int64_t b) { return a > b ? a : b; }
// A group's region: its hidden layer (the tile's columns, a row of F each), and after the
// products its warps' max scratch (which can need more than the hidden layer when F is small);
// then the columns' differences.
constexpr int64_t kRelBytes = int64_t(kCols) * kMaxC * sizeof(float);
constexpr int64_t group_bytes(int F) {
  const int64_t hidden = int64_t(kCols) * (F + kPad) * sizeof(__half);
  const int64_t scratch = int64_t(kGroupWarps) * 16 * kEpiLd * sizeof(float);
  return max64(hidden, scratch) + kRelBytes;
}
constexpr int64_t smem_bytes(int F) { return w2_halves(F) * int64_t(sizeof(__half)) + kGroups * group_bytes(F); }

// The group's barrier (ids 1 and 2; 0 is __syncthreads).
__device__ __forceinline__ void group_sync(int group) {
  asm volatile("bar.sync %0, %1;" ::"r"(group + 1), "r"(kGroupThreads) : "memory");
}

// The hidden layer is stored column by column ([kCols][F], the products' B operand
// column-major), each thread one row f of it with that row's w1 and b1 in registers, the
// columns' differences read from shared memory (broadcast). (A thread a column, reading w1 and b1
// from L1 for each of its 64 values, took 1.37 ms against 1.01; H100, session 11.)
__global__ void __launch_bounds__(kThreads, 1)
    edge_conv_f16_k(const float* __restrict__ x, const int32_t* __restrict__ nbr, const float* __restrict__ w1,
                    const float* __restrict__ b1, const __half* __restrict__ w2, float* __restrict__ y,
                    EdgeConvShape s, uint64_t* bad) {
  extern __shared__ __align__(128) unsigned char smem[];
  const int F = static_cast<int>(s.F), C = static_cast<int>(s.C), ldw = F + kPad;
  __half* w2s = reinterpret_cast<__half*>(smem);  // [kG][F + kPad]
  const int group = threadIdx.x / kGroupThreads, gt = threadIdx.x % kGroupThreads;
  const int warp = gt / 32, lane = gt % 32;
  unsigned char* region = smem + w2_halves(F) * sizeof(__half) + group * group_bytes(F);
  __half* hs = reinterpret_cast<__half*>(region);  // [kCols][F + kPad]
  // The max scratch reuses the group's region once its products are done.
  float* es = reinterpret_cast<float*>(region) + warp * 16 * kEpiLd;
  float* rel_s = reinterpret_cast<float*>(region + group_bytes(F) - kRelBytes);  // [kCols][kMaxC]
  const int ldf = F + kPad;

  for (int i = threadIdx.x; i < kG * F / 8; i += kThreads) {  // w2 in 16-byte pieces
    const int g = i / (F / 8), f = (i % (F / 8)) * 8;
    *reinterpret_cast<uint4*>(w2s + g * ldw + f) = *reinterpret_cast<const uint4*>(w2 + int64_t(g) * F + f);
  }
  __syncthreads();

  const int64_t N = s.N, per_batch = (N + kTilePoints - 1) / kTilePoints, tiles = s.B * per_batch;
  for (int64_t t = int64_t(blockIdx.x) * kGroups + group; t < tiles; t += int64_t(gridDim.x) * kGroups) {
    const int64_t b = t / per_batch, n0 = (t % per_batch) * kTilePoints;
    const float* xb = x + b * s.C * N;
    // The columns' differences: thread j < kCols -> rel_s[j]; then thread -> row f of every column.
    if (gt < kCols) {
      const int j = gt;
      float rel[kMaxC];
      neighbour_differences<kK, kMaxC>(xb, nbr, b, N, n0 + j / kK, j % kK, C, bad, rel);
      float4* dst = reinterpret_cast<float4*>(rel_s + j * kMaxC);
      dst[0] = make_float4(rel[0], rel[1], rel[2], rel[3]);
      dst[1] = make_float4(rel[4], rel[5], rel[6], rel[7]);
    }
    group_sync(group);
    for (int f = gt; f < F; f += kGroupThreads) {
      float wr[kMaxC];
#pragma unroll
      for (int c = 0; c < kMaxC; ++c) wr[c] = c < C ? __ldg(w1 + f * C + c) : 0.f;
      const float bias = __ldg(b1 + f);
      for (int j = 0; j < kCols; ++j) {
        const float4* src = reinterpret_cast<const float4*>(rel_s + j * kMaxC);
        const float4 r0 = src[0], r1 = src[1];
        const float rel[kMaxC] = {r0.x, r0.y, r0.z, r0.w, r1.x, r1.y, r1.z, r1.w};
        float z = 0.f;  // in channel order, as the CPU kernel
#pragma unroll
        for (int c = 0; c < kMaxC; ++c)
          if (c < C) z += wr[c] * rel[c];
        const float v = z + bias;  // the ReLU keeps a NaN (as the CPU's std::max; fmaxf would drop it)
        hs[j * ldf + f] = __float2half_rn(n0 + j / kK < N ? (v < 0.f ? 0.f : v) : 0.f);
      }
    }
    group_sync(group);
    // Products: warp -> kRowFrags fragments of 16 rows x the tile's 4 points.
    const int g0 = warp * kRowFrags * 16;
    wmma::fragment<wmma::accumulator, 16, 16, 16, float> acc[kRowFrags][kTilePoints];
#pragma unroll
    for (int i = 0; i < kRowFrags; ++i)
#pragma unroll
      for (int p = 0; p < kTilePoints; ++p) wmma::fill_fragment(acc[i][p], 0.f);
    for (int k = 0; k < F; k += 16) {
      wmma::fragment<wmma::matrix_a, 16, 16, 16, __half, wmma::row_major> a[kRowFrags];
#pragma unroll
      for (int i = 0; i < kRowFrags; ++i) wmma::load_matrix_sync(a[i], w2s + (g0 + 16 * i) * ldw + k, ldw);
#pragma unroll
      for (int p = 0; p < kTilePoints; ++p) {
        wmma::fragment<wmma::matrix_b, 16, 16, 16, __half, wmma::col_major> bf;
        wmma::load_matrix_sync(bf, hs + (p * kK) * ldf + k, ldf);
#pragma unroll
        for (int i = 0; i < kRowFrags; ++i) wmma::mma_sync(acc[i][p], a[i], bf, acc[i][p]);
      }
    }
    group_sync(group);  // every warp of the group is done reading hs: its region becomes the max scratch
    // Max over each point's 16 columns: a fragment is 16 output rows x one point's neighbours.
#pragma unroll
    for (int i = 0; i < kRowFrags; ++i)
#pragma unroll
      for (int p = 0; p < kTilePoints; ++p) {
        wmma::store_matrix_sync(es, acc[i][p], kEpiLd, wmma::mem_row_major);
        __syncwarp();
        const int64_t n = n0 + p;
        if (lane < 16 && n < N) {
          const float* r = es + lane * kEpiLd;
          float best = r[0];
#pragma unroll
          for (int k = 1; k < kK; ++k)
            if (max_beats(r[k], best)) best = r[k];
          y[(b * kG + g0 + 16 * i + lane) * N + n] = best;
        }
        __syncwarp();
      }
    group_sync(group);  // the scratch is read before the next tile's hidden layer overwrites it
  }
}

int smem_optin() { return device_attribute<cudaDevAttrMaxSharedMemoryPerBlockOptin>(); }

const char* kShapes = "K = 16, G = 256, F a multiple of 16 up to 256 and C <= 8";

}  // namespace

bool edge_conv_f16_supported(const EdgeConvShape& s) {
  return s.K == kK && s.G == kG && s.F % 16 == 0 && s.F > 0 && s.F <= kMaxF && s.C >= 1 && s.C <= kMaxC &&
         device_major() >= 7 && smem_bytes(static_cast<int>(s.F)) <= smem_optin();
}

void edge_conv_max_f16_fwd(const float* x, const int32_t* nbr, const float* w1, const float* b1, const void* w2,
                           float* y, const EdgeConvShape& s, uint64_t* bad, Stream st) {
  if (s.B * s.G * s.N == 0) return;
  if (edge_conv_wgmma(s)) return edge_conv_max_wgmma_fwd(x, nbr, w1, b1, w2, y, s, bad, st);
  WAFFLE_CHECK(edge_conv_f16_supported(s), "edge_conv_max (CUDA, fp16): needs ", kShapes, "; got K = ", s.K,
               ", G = ", s.G, ", F = ", s.F, ", C = ", s.C);
  static const bool opted_in = [] {  // the kernels' shared memory above 48 KB, asked once
    const int bytes = static_cast<int>(std::min<int64_t>(smem_bytes(kMaxF), smem_optin()));
    WAFFLE_CUDA_CHECK(cudaFuncSetAttribute(edge_conv_f16_k, cudaFuncAttributeMaxDynamicSharedMemorySize, bytes));
    return true;
  }();
  (void)opted_in;
  const int64_t tiles = s.B * ((s.N + kTilePoints - 1) / kTilePoints);
  const int64_t blocks = std::max<int64_t>(
      1, std::min<int64_t>(device_attribute<cudaDevAttrMultiProcessorCount>(), (tiles + kGroups - 1) / kGroups));
  const size_t smem = static_cast<size_t>(smem_bytes(static_cast<int>(s.F)));
  edge_conv_f16_k<<<static_cast<unsigned>(blocks), kThreads, smem, as_cuda(st)>>>(
      x, nbr, w1, b1, static_cast<const __half*>(w2), y, s, bad);
  WAFFLE_CUDA_LAUNCH_CHECK("edge_conv_max (fp16)");
}

}  // namespace waffle::kernels::cuda
