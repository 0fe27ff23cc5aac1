// The fp16 channels-last channel mix in one kernel on Hopper's warpgroup products (wgmma,
// sm_90a): y = x + w2 relu(w1 x + b1) + b2, x [M, 256] half, F = H = 256 (the model's).
// The two cuBLASLt products (channel_mlp_last.cu) write the hidden layer, read it back and read
// x twice (4 x 30 MB at the model's shape): 0.072-0.079 ms on an H100, 21 % of its tensor rate.
// Here the hidden layer never leaves the registers:
//   - a persistent block an SM takes tiles of 128 points in turn, its two warpgroups 64 rows
//     each;
//   - the x tile comes into shared memory by cp.async into one of two buffers, so the next
//     tile's loads run under this tile's products; the weights stream through a ring of 16 KB
//     slices (256 KB a tile, from L2 after the first tiles), kAhead slices ahead;
//   - four phases of 64 x 128 products a warpgroup (wgmma m64n128k16): the hidden layer's two
//     column halves x w1[half]^T with both operands in shared memory, whose fp32 accumulators
//     become relu(. + b1) in fp16 in exactly the register layout of the next products' A
//     operand (a warp's 16 rows x 16 columns a k step); then y's halves hidden w2[half]^T with
//     A from those registers; y + b2 + x in fp32, rounded once, written over the x tile's
//     buffer and stored from there in row segments;
// The shared-memory operands are in the no-swizzle K-major layout (kernels/cuda/wgmma.cuh): an
// operand of R rows x C columns is R / 8 groups of 8 rows, each C / 8 core matrices of 8 rows x
// 8 halves (128 contiguous bytes), so 16-byte chunk q of a tile lies at byte 16 q and a warp's
// 32 consecutive chunks cover 8 rows x 64 bytes of the global rows.
// Roundings are the cuBLASLt path's (h and y to fp16, fp32 sums, fp32 epilogues); the order of
// the sums inside the tensor cores differs, so the two agree within the fp16 bound, not bit for
// bit. One fixed order: deterministic. The ReLU keeps a NaN (v < 0 ? 0 : v).
// (ptxas: 255 registers and a few bytes spilled: it overlaps a phase's epilogue with the next
// phase's products, keeping two phases' accumulators.)
#include <cuda_fp16.h>

#include "kernels/cuda/check.cuh"
#include "kernels/cuda/cp_async.cuh"
#include "kernels/cuda/wgmma.cuh"
#include "kernels/fused_last.h"

namespace waffle::kernels::cuda {
namespace {

constexpr int kWidth = 256;  // F = H
constexpr int kHalf = kWidth / 2;
constexpr int kRows = 128;     // points a tile
constexpr int kThreads = 256;  // two warpgroups
// A tile is four phases of 64 x 128 products a warpgroup: the hidden layer's two column halves
// (x w1[half]^T), then y's (hidden w2[half]^T). 64 + 64 accumulators a phase (not 128 for all
// 256 columns) leave the registers room for the hidden layer. Each phase streams its weight half
// in 4 slices of 64 columns (16 KB).
constexpr int kPhases = 4, kSlicesPerPhase = 4, kSliceK = kWidth / kSlicesPerPhase;
constexpr int kSlicesPerTile = kPhases * kSlicesPerPhase;
constexpr int kStepsPerSlice = kSliceK / 16;  // wgmma k steps
constexpr int kStages = 5;                    // slices in the ring
// Slices loaded ahead of the one multiplied: a slice's buffer is reloaded only after every
// warpgroup waited for its products (wait<1> one slice later, then the next barrier).
constexpr int kAhead = kStages - 2;
constexpr int kTileBytes = kRows * kWidth * 2;                      // 64 KB
constexpr int kSliceBytes = kHalf * kSliceK * 2;                    // 16 KB
constexpr int kSmemBytes = 2 * kTileBytes + kStages * kSliceBytes;  // 208 KB, dynamic
constexpr int kBiasBytes = 2 * kWidth * 2;                          // b1, b2: static
constexpr uint32_t kCoreBytes = 128;                                // core matrices adjacent along K
constexpr uint32_t kStepBytes = 2 * kCoreBytes;                     // one k step (16 columns)
// Bytes between groups of 8 rows: an operand's 8 rows x its columns.
constexpr uint32_t group_bytes(int cols) { return 8 * cols * 2; }

#if defined(__CUDA_ARCH_FEAT_SM90_ALL)

// Byte offset of element (r, k) of an x tile.
__device__ __forceinline__ uint32_t tile_offset(int r, int k) {
  return (r >> 3) * group_bytes(kWidth) + (k >> 3) * kCoreBytes + (r & 7) * 16 + (k & 7) * 2;
}

// Chunk q of an operand with kCols columns: its row and first column.
template <int kCols>
__device__ __forceinline__ void chunk_at(int q, int& r, int& k) {
  r = (q / kCols) * 8 + (q & 7);
  k = ((q % kCols) >> 3) * 8;
}

__device__ __forceinline__ uint32_t pack_relu(float a, float b) {
  const __half2 h = __floats2half2_rn(a < 0.f ? 0.f : a, b < 0.f ? 0.f : b);
  return *reinterpret_cast<const uint32_t*>(&h);
}

__global__ void __launch_bounds__(kThreads, 1)
    channel_mlp_wgmma_k(const __half* __restrict__ x, const __half* __restrict__ w1, const __half* __restrict__ b1,
                        const __half* __restrict__ w2, const __half* __restrict__ b2, __half* __restrict__ y, int64_t M,
                        int64_t tiles) {
  extern __shared__ __align__(128) unsigned char smem[];
  __shared__ __align__(16) __half bias_s[2][kWidth];  // b1, b2
  static_assert(sizeof(bias_s) == kBiasBytes, "the opt-in check counts the static bias buffer");
  unsigned char* xbuf = smem;                         // two x tiles (then y)
  unsigned char* ring = smem + 2 * kTileBytes;        // kStages weight slices
  const int tid = threadIdx.x, wg = tid >> 7, warp = (tid >> 5) & 3, lane = tid & 31;
  const int64_t mine = blockIdx.x < tiles ? (tiles - 1 - blockIdx.x) / gridDim.x + 1 : 0;
  const int64_t slices = mine * kSlicesPerTile;
  auto first_row = [&](int64_t t) { return (static_cast<int64_t>(blockIdx.x) + t * gridDim.x) * kRows; };

  // Slice i's loads (the block's slices in order, tile after tile), with the x tile at a tile's
  // first slice; rows past M are zero.
  auto issue = [&](int64_t i) {
    const int64_t t = i / kSlicesPerTile;
    const int s = static_cast<int>(i % kSlicesPerTile), phase = s / kSlicesPerPhase;
    if (s == 0) {
      unsigned char* xt = xbuf + (t & 1) * kTileBytes;
      const int64_t m0 = first_row(t);
#pragma unroll 4
      for (int q = tid; q < kRows * kWidth / 8; q += kThreads) {
        int r, k;
        chunk_at<kWidth>(q, r, k);
        const bool valid = m0 + r < M;
        cp_async16(xt + 16 * q, x + (valid ? (m0 + r) * kWidth + k : 0), valid ? 16 : 0);
      }
    }
    const __half* w = (phase < 2 ? w1 : w2) + (phase % 2) * kHalf * kWidth + (s % kSlicesPerPhase) * kSliceK;
    unsigned char* dst = ring + (i % kStages) * kSliceBytes;
#pragma unroll
    for (int q = tid; q < kHalf * kSliceK / 8; q += kThreads) {
      int n, k;
      chunk_at<kSliceK>(q, n, k);
      cp_async16(dst + 16 * q, w + n * kWidth + k, 16);
    }
  };

  for (int c = tid; c < kWidth; c += kThreads) bias_s[0][c] = b1[c], bias_s[1][c] = b2[c];
  float acc[64];                 // a phase's 64 x 128 products
  uint32_t hid[kWidth / 16][4];  // the hidden layer as A fragments, one a k step
  const int r0 = wg * 64 + warp * 16 + (lane >> 2), c0 = 2 * (lane & 3);  // the thread's first row, column
  // (r0 + 8 e, 8 j + c0) of an x tile lies e row groups and j core matrices past (r0, c0).
  const uint32_t at = tile_offset(r0, c0);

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
  // y = acc + b2 + x for columns [h kHalf, (h + 1) kHalf), over the x tile.
  auto y_half = [&](unsigned char* xt, int h) {
#pragma unroll
    for (int j = 0; j < kHalf / 8; ++j) {
      const int c = h * kHalf + 8 * j + c0;
      const float2 bias = __half22float2(*reinterpret_cast<const __half2*>(&bias_s[1][c]));
#pragma unroll
      for (int e = 0; e < 2; ++e) {
        __half2* p = reinterpret_cast<__half2*>(xt + at + e * group_bytes(kWidth) + (h * kHalf / 8 + j) * kCoreBytes);
        const float2 res = __half22float2(*p);
        *p = __floats2half2_rn(acc[4 * j + 2 * e] + bias.x + res.x, acc[4 * j + 2 * e + 1] + bias.y + res.y);
      }
    }
  };
  // The warp's 16 rows of y (two row groups, 8 KB: its own, so no block barrier) out.
  auto store_rows = [&](const unsigned char* xt, int64_t t) {
    __syncwarp();
    const int g0 = (wg * 64 + warp * 16) / 8;
    const int64_t m0 = first_row(t);
#pragma unroll 4
    for (int q = lane; q < 2 * kWidth; q += 32) {
      int r, k;
      chunk_at<kWidth>(g0 * kWidth + q, r, k);
      if (m0 + r < M)
        *reinterpret_cast<uint4*>(y + (m0 + r) * kWidth + k) =
            *reinterpret_cast<const uint4*>(xt + 16 * (g0 * kWidth + q));
    }
  };

#pragma unroll
  for (int i = 0; i < kAhead; ++i) {
    if (i < slices) issue(i);
    cp_commit();
  }
  for (int64_t t = 0; t < mine; ++t) {
    unsigned char* xt = xbuf + (t & 1) * kTileBytes;
#pragma unroll
    for (int s = 0; s < kSlicesPerTile; ++s) {
      const int64_t i = t * kSlicesPerTile + s;
      const int phase = s / kSlicesPerPhase, j = s % kSlicesPerPhase;
      cp_wait<kAhead - 1>();  // this thread's part of slice i (and of the x tile) landed ...
      wgmma::fence_proxy_async();
      __syncthreads();  // ... and everyone's (and the biases); every warpgroup is done with slice i - 2
      if (i + kAhead < slices) issue(i + kAhead);
      cp_commit();  // (empty near the end: keeps the count the wait relies on)
      const uint32_t slice = wgmma::smem_address(ring + (i % kStages) * kSliceBytes);
      if (j > 0) wgmma::fence_operands(acc);  // (a phase's first step writes them without reading)
      wgmma::fence();
#pragma unroll
      for (int kk = 0; kk < kStepsPerSlice; ++kk) {
        const int step = j * kStepsPerSlice + kk;  // of the phase's 16
        const uint64_t b = wgmma::descriptor(slice + kk * kStepBytes, kCoreBytes, group_bytes(kSliceK));
        if (phase < 2) {  // x w1[half]^T, x from the tile
          const uint64_t a =
              wgmma::descriptor(wgmma::smem_address(xt) + wg * 8 * group_bytes(kWidth) + step * kStepBytes, kCoreBytes,
                                group_bytes(kWidth));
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
      if (j == kSlicesPerPhase - 1) {  // the phase's products done: use them
        wgmma::wait<0>();
        wgmma::fence_operands(acc);
        if (phase < 2) {
          hidden_half(phase);
        } else {
          y_half(xt, phase - 2);
          if (phase == 3) store_rows(xt, t);
        }
      } else {
        wgmma::wait<1>();  // slice i - 1's products are done
      }
    }
  }
  cp_wait<0>();
}

#else
__global__ void channel_mlp_wgmma_k(const __half*, const __half*, const __half*, const __half*, const __half*, __half*,
                                    int64_t, int64_t) {
  __trap();  // not built for sm_90a: the host never launches it (channel_mlp_last_f16_wgmma)
}
#endif

}  // namespace

bool channel_mlp_last_f16_wgmma(const MlpShape& s) {
  return s.F == kWidth && s.H == kWidth && wgmma_on() &&
         device_attribute<cudaDevAttrMaxSharedMemoryPerBlockOptin>() >= kSmemBytes + kBiasBytes;
}

bool channel_mlp_last_f16_wgmma_fwd(const void* x, const void* w1, const void* b1, const void* w2, const void* b2,
                                    void* y, const MlpShape& s, Stream st) {
  if (!channel_mlp_last_f16_wgmma(s)) return false;
  for (const void* p : {x, w1, b1, w2, b2, static_cast<const void*>(y)})
    if (!aligned16(p)) return false;
  const int64_t M = s.B * s.N;
  if (M == 0) return true;
  static const int sms = [] {
    WAFFLE_CUDA_CHECK(
        cudaFuncSetAttribute(channel_mlp_wgmma_k, cudaFuncAttributeMaxDynamicSharedMemorySize, kSmemBytes));
    return device_attribute<cudaDevAttrMultiProcessorCount>();
  }();
  const int64_t tiles = (M + kRows - 1) / kRows;
  const unsigned blocks = static_cast<unsigned>(tiles < sms ? tiles : sms);
  channel_mlp_wgmma_k<<<blocks, kThreads, kSmemBytes, as_cuda(st)>>>(
      static_cast<const __half*>(x), static_cast<const __half*>(w1), static_cast<const __half*>(b1),
      static_cast<const __half*>(w2), static_cast<const __half*>(b2), static_cast<__half*>(y), M, tiles);
  WAFFLE_CUDA_LAUNCH_CHECK("channel_mlp (fp16, wgmma)");
  return true;
}

}  // namespace waffle::kernels::cuda
