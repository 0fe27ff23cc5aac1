// The two wgmma embedding kernels' shared pieces (edge_conv_wgmma.cu: fp16 products;
// edge_conv_tf32_wgmma.cu: TF32 ones): the neighbours' differences and w1 as split fp16 pairs
// for the hidden layer's product on the tensor cores, the NaN-keeping max over a point's rows.
// See edge_conv_wgmma.cu's header for the method. sm_90a code only (callers guard it).
#pragma once
#include <cuda_fp16.h>

#include <cstdint>
#include <utility>

#include "kernels/cuda/edge_differences.cuh"
#include "kernels/cuda/check.cuh"
#include "kernels/cuda/wgmma.cuh"
#include "kernels/fused.h"

namespace waffle::kernels::cuda::edge_wgmma {

constexpr int kK = 16, kF = 256, kMaxC = 5;
constexpr int kPoints = 4;     // a warpgroup's tile: a warp a point (64 rows: 4 points x 16 neighbours)
constexpr int kThreads = 256;  // two warpgroups, each on its own tiles
// The hidden products' B: w1's split pairs, kF rows x 16 slots in no-swizzle core matrices (8
// rows x 16 bytes, 128 bytes each; 256 bytes between groups of 8 rows).
constexpr int kW1Bytes = kF * 16 * 2;  // 8 KB
constexpr uint32_t kW1GroupBytes = 8 * 16 * 2, kCoreBytes = 128;
constexpr int kAlign = 1024;  // the 128-byte swizzle's period

// Host side: whether a wgmma embedding kernel (switched by k, needing smem_bytes of shared
// memory) takes shape s; the refusal's message; the tiles, two a block at a time.
inline bool serves(const EdgeConvShape& s, WgmmaKernel k, int smem_bytes) {
  return s.K == kK && s.G == 256 && s.F == kF && s.C >= 1 && s.C <= kMaxC && wgmma_on(k) &&
         device_attribute<cudaDevAttrMaxSharedMemoryPerBlockOptin>() >= smem_bytes;
}
inline void check_serves(bool ok, const char* what, const EdgeConvShape& s) {
  WAFFLE_CHECK(ok, "edge_conv_max (CUDA, ", what, "): needs K = 16, G = F = 256, C <= ", kMaxC,
               " on a compute capability 9.0 device in an sm_90a build; got K = ", s.K, ", G = ", s.G, ", F = ", s.F,
               ", C = ", s.C);
}
inline int64_t tile_pairs(const EdgeConvShape& s) { return (s.B * ((s.N + kPoints - 1) / kPoints) + 1) / 2; }

#if defined(__CUDA_ARCH_FEAT_SM90_ALL)

// The larger of a and b, a NaN if either is one: max_k's maximum (kernels/max_rule.h), the
// sign of a zero and a NaN's payload aside. One instruction (no branch: the two-way rule with
// its NaN tests, on 64 values a tile, made the first form of this kernel branch-bound).
__device__ __forceinline__ float nan_max(float a, float b) {
  float r;
  asm("max.NaN.f32 %0, %1, %2;" : "=f"(r) : "f"(a), "f"(b));
  return r;
}
// Across the 8 lanes holding one column's rows (lane / 4 = 0..7).
__device__ __forceinline__ float lanes_max(float v) {
#pragma unroll
  for (int bit = 4; bit <= 16; bit <<= 1) v = nan_max(v, __shfl_xor_sync(0xffffffffu, v, bit));
  return v;
}

__device__ __forceinline__ uint32_t pack(__half a, __half b) {
  const __half2 h = __halves2half2(a, b);
  return *reinterpret_cast<const uint32_t*>(&h);
}
__device__ __forceinline__ uint32_t pack_relu(float a, float b) {
  const __half2 h = __floats2half2_rn(a < 0.f ? 0.f : a, b < 0.f ? 0.f : b);  // keeps a NaN
  return *reinterpret_cast<const uint32_t*>(&h);
}

// The split of v into fp16 hi + lo; v is normalized (|v| < 1, see normalizer), so neither
// overflows, and lo loses at most 2^-25 below fp16's normal range.
struct Split {
  __half hi, lo;
};
__device__ __forceinline__ Split split(float v) {
  const __half hi = __float2half_rn(v);
  return {hi, __float2half_rn(v - __half2float(hi))};
}
// Powers of two that bring a row of largest magnitude m into [0.5, 1) and back (both 1 for a
// zero or non-finite m: a NaN or an infinity stays one); exact both ways.
struct Scale {
  float down, up;
};
// (From the exponent bits: frexpf and ldexpf branch on their special cases. m below fp32's
// normal range takes 2^126, which leaves it below 0.5: a split relative to a smaller value.)
__device__ __forceinline__ Scale normalizer(float m) {
  const int biased = (__float_as_int(m) >> 23) & 0xff;  // m >= 0
  int e = biased == 0xff || m == 0.f ? 0 : max(biased, 1) - 126;
  e = max(-100, min(100, e));
  return {__int_as_float((127 - e) << 23), __int_as_float((127 + e) << 23)};
}
template <int C>
__device__ __forceinline__ float largest(const float (&v)[C]) {
  float m = 0.f;
#pragma unroll
  for (int c = 0; c < C; ++c) m = fmaxf(m, fabsf(v[c]));
  return m;
}

// k slot s (a constant) of a row of differences (A) or of w1 (B, kBSide): see the header.
template <int s, bool kBSide>
__device__ __forceinline__ __half slot(const Split (&v)[kMaxC]) {
  if constexpr (s < kMaxC) return v[s].hi;
  else if constexpr (s < 2 * kMaxC) return kBSide ? v[s - kMaxC].hi : v[s - kMaxC].lo;
  else if constexpr (s < 3 * kMaxC) return kBSide ? v[s - 2 * kMaxC].lo : v[s - 2 * kMaxC].hi;
  else return __float2half_rn(0.f);
}
template <bool kBSide, int... s>
__device__ __forceinline__ void slots(const Split (&v)[kMaxC], __half* out, std::integer_sequence<int, s...>) {
  ((out[s] = slot<s, kBSide>(v)), ...);
}

// The A fragment of the hidden products for the thread's rows (r, r + 8): slots 2q, 2q + 1,
// 2q + 8, 2q + 9 (q = lane % 4), from the rows' differences; up[e]: the factor that takes row
// e's sums back to the differences' scale. (Every slot pair made, then chosen by selects: a
// runtime slot index would put the splits in local memory, a branch a q diverges.)
__device__ __forceinline__ void difference_fragment(float (&rel)[2][kMaxC], const Scale (&column)[kMaxC], int q,
                                                    uint32_t (&a)[4], float (&up)[2]) {
  uint32_t pairs[2][8];  // row e's slots 2i, 2i + 1
#pragma unroll
  for (int e = 0; e < 2; ++e) {
#pragma unroll
    for (int c = 0; c < kMaxC; ++c) rel[e][c] *= column[c].up;
    const Scale sc = normalizer(largest(rel[e]));
    up[e] = sc.up;
    Split d[kMaxC];
#pragma unroll
    for (int c = 0; c < kMaxC; ++c) d[c] = split(rel[e][c] * sc.down);
    __half v[16];
    slots<false>(d, v, std::make_integer_sequence<int, 16>());
#pragma unroll
    for (int i = 0; i < 8; ++i) pairs[e][i] = pack(v[2 * i], v[2 * i + 1]);
  }
  auto pick = [q](const uint32_t(&p)[8], int first) {
    return q == 0 ? p[first] : q == 1 ? p[first + 1] : q == 2 ? p[first + 2] : p[first + 3];
  };
  a[0] = pick(pairs[0], 0), a[1] = pick(pairs[1], 0), a[2] = pick(pairs[0], 4), a[3] = pick(pairs[1], 4);
}

// The hidden products' operands into shared memory (w1s: kW1Bytes; b1s, w1_up: kF floats
// each) and the channels' factors, by the whole block (a barrier inside; the caller fences and
// synchronizes after its own operands).
__device__ __forceinline__ void load_hidden_operands(const float* __restrict__ w1, const float* __restrict__ b1, int C,
                                                     unsigned char* w1s, float* b1s, float* w1_up,
                                                     Scale (&column)[kMaxC]) {
  const int tid = threadIdx.x;
  // Column c's factor, a power of two near max_f |w1[f, c]|: the differences' channel c is
  // multiplied by it and w1's column c divided (exact both), so that channels whose scales the
  // weights undo (the folded input norm's) meet at similar magnitudes in a row of differences,
  // whose split is relative to its largest. The max as float bits (non-negative: ordered as
  // integers; a NaN's bits are the largest: then the factor is 1).
  __shared__ unsigned column_bits[kMaxC];
  if (tid < kMaxC) column_bits[tid] = 0;
  __syncthreads();
  for (int i = tid; i < kF * C; i += blockDim.x) atomicMax(&column_bits[i % C], __float_as_uint(fabsf(w1[i])));
  __syncthreads();
#pragma unroll
  for (int c = 0; c < kMaxC; ++c) column[c] = normalizer(__uint_as_float(column_bits[c]));
  for (int f = tid; f < kF; f += blockDim.x) {  // row f of the hidden products' B: w1[f]'s 16 slots
    float v[kMaxC];
#pragma unroll
    for (int c = 0; c < kMaxC; ++c) v[c] = c < C ? w1[f * C + c] * column[c].down : 0.f;
    const Scale sc = normalizer(largest(v));
    Split w[kMaxC];
#pragma unroll
    for (int c = 0; c < kMaxC; ++c) w[c] = split(v[c] * sc.down);
    __half row[16];
    slots<true>(w, row, std::make_integer_sequence<int, 16>());
#pragma unroll
    for (int k = 0; k < 16; ++k)
      *reinterpret_cast<__half*>(w1s + (f / 8) * kW1GroupBytes + (k / 8) * kCoreBytes + (f % 8) * 16 + (k % 8) * 2) =
          row[k];
    b1s[f] = b1[f];
    w1_up[f] = sc.up;
  }
}

// The kernels' shared memory from the dynamic block (aligned up to the swizzle's period): w2
// (w2_bytes), the hidden products' operands, b1 and w1's row factors (kF floats each), then
// the kernel's own (rest).
struct SharedLayout {
  unsigned char *w2s, *w1s;
  float *b1s, *w1_up, *rest;
};
__device__ __forceinline__ SharedLayout shared_layout(unsigned char* smem_raw, int w2_bytes) {
  unsigned char* smem = smem_raw + ((kAlign - wgmma::smem_address(smem_raw) % kAlign) % kAlign);
  SharedLayout l;
  l.w2s = smem;
  l.w1s = smem + w2_bytes;
  l.b1s = reinterpret_cast<float*>(l.w1s + kW1Bytes);
  l.w1_up = l.b1s + kF;
  l.rest = l.w1_up + kF;
  return l;
}

// The thread's two neighbours' differences x[m] - x[n] (rows lane / 4 and lane / 4 + 8 of its
// warp's point) in tile t (per_batch tiles a sample; 0 past C and past the last point).
__device__ __forceinline__ void tile_differences(const float* __restrict__ x, const int32_t* __restrict__ nbr,
                                                 const EdgeConvShape& s, int64_t t, int64_t per_batch, uint64_t* bad,
                                                 float (&rel)[2][kMaxC]) {
  const int warp = (threadIdx.x >> 5) & 3, lane = threadIdx.x & 31;
  const int64_t b = t / per_batch, n = (t % per_batch) * kPoints + warp;
  const float* xb = x + b * s.C * s.N;
#pragma unroll
  for (int e = 0; e < 2; ++e)
    neighbour_differences<kK, kMaxC>(xb, nbr, b, s.N, n, (lane >> 2) + 8 * e, static_cast<int>(s.C), bad, rel[e]);
}

#endif  // __CUDA_ARCH_FEAT_SM90_ALL

}  // namespace waffle::kernels::cuda::edge_wgmma
