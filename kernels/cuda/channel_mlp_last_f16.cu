// The channels-last channel mix with fp16 storage in one kernel (see kernels/fused_last.h; the
// --precision fp16 trunk at F = H = 256): y = x + w2 relu(w1 x + b1) + b2, x [M, 256] half.
// The two cuBLASLt products (channel_mlp_last.cu) write the hidden layer and read it back
// (2 x 30 MB at the model's shape) and read x twice, 0.064 ms on an H200 (session 7). Here a
// block takes 128 points, keeps their x rows and their hidden rows in shared memory, and streams
// both weights (2 x 128 KB, from L2 after the first blocks) through it in 32-column slices, three
// in flight (cp.async): DRAM sees x once and y once.
// Products: mma.sync m16n8k16, fp16 operands from ldmatrix, fp32 accumulators; 8 warps as
// 2 x 4, a warp 64 rows x 64 columns of each product. Epilogues, fp32:
//   h = fp16(relu(acc + b1)) into the hidden tile (the cuBLASLt path also rounds h to fp16);
//   y = fp16(acc + b2 + x) over the x tile (x is read there, already fp16), then copied out in
//   16-byte row segments.
// With a spatial mix's filtered grids (channel_mlp_last_f16_gathered_fwd) the x tile is loaded
// as x + filtered[cell], the gather that would end the spatial mix, so the mix's output never
// goes through memory (2 x 30 MB at the model's shape).
// The ReLU keeps a NaN (v < 0 ? 0 : v). Fixed summation order: deterministic.
#include <cuda_fp16.h>

#include "kernels/cuda/check.cuh"
#include "kernels/fused_last.h"

namespace waffle::kernels::cuda {
namespace {

constexpr int kWidth = 256;                // F = H
constexpr int kBM = 128;                   // points a block
constexpr int kBK = 32;                    // columns of a weight slice
constexpr int kStages = 3;                 // weight slices in shared memory
constexpr int kHalfSlices = kWidth / kBK;  // slices of one weight
constexpr int kSlices = 2 * kHalfSlices;   // w1's, then w2's
constexpr int kThreads = 256;
// Row strides in halves: 528 bytes (x and hidden tiles) and 80 bytes (weight slices) put the 8
// rows that one ldmatrix 8 x 8 matrix reads in 8 different 16-byte bank groups.
constexpr int kLdT = kWidth + 8;
constexpr int kLdW = kBK + 8;
constexpr int kTileHalves = kBM * kLdT;
constexpr int kSliceHalves = kWidth * kLdW;
constexpr int kSmemBytes = static_cast<int>(sizeof(__half)) * (2 * kTileHalves + kStages * kSliceHalves);  // 192 KB

__device__ __forceinline__ unsigned shared_address(const void* p) {
  return static_cast<unsigned>(__cvta_generic_to_shared(p));
}
// 16 bytes from src, or 16 zero bytes when !valid (src is then not read).
__device__ __forceinline__ void cp_async16(void* dst, const void* src, bool valid) {
  asm volatile("cp.async.cg.shared.global [%0], [%1], 16, %2;\n" ::"r"(shared_address(dst)), "l"(src),
               "r"(valid ? 16 : 0)
               : "memory");
}
__device__ __forceinline__ void cp_async_commit() { asm volatile("cp.async.commit_group;\n" ::: "memory"); }
template <int kPending>
__device__ __forceinline__ void cp_async_wait() {
  asm volatile("cp.async.wait_group %0;\n" ::"n"(kPending) : "memory");
}
// Four 8 x 8 matrices of halves; lane l gives the address of row l % 8 of matrix l / 8.
__device__ __forceinline__ void ldmatrix_x4(unsigned (&r)[4], const __half* p) {
  asm volatile("ldmatrix.sync.aligned.m8n8.x4.shared.b16 {%0, %1, %2, %3}, [%4];\n"
               : "=r"(r[0]), "=r"(r[1]), "=r"(r[2]), "=r"(r[3])
               : "r"(shared_address(p)));
}
// d (16 x 8, fp32) += a (16 x 16, row-major) b (16 x 8, column-major).
__device__ __forceinline__ void mma16816(float (&d)[4], const unsigned (&a)[4], unsigned b0, unsigned b1) {
  asm volatile(
      "mma.sync.aligned.m16n8k16.row.col.f32.f16.f16.f32 {%0, %1, %2, %3}, {%4, %5, %6, %7}, {%8, %9}, "
      "{%0, %1, %2, %3};\n"
      : "+f"(d[0]), "+f"(d[1]), "+f"(d[2]), "+f"(d[3])
      : "r"(a[0]), "r"(a[1]), "r"(a[2]), "r"(a[3]), "r"(b0), "r"(b1));
}

// The gather that ends a spatial mix, folded into the x tile's load (see Gathered below).
struct Gathered {
  const __half* filtered = nullptr;  // null: x is the tokens themselves
  const int32_t* idx = nullptr;      // [M]: each point's cell in its scan's plane
  int64_t N = 0, cells = 0;          // points a scan, cells a plane
};

__global__ void __launch_bounds__(kThreads, 1)
    channel_mlp_last_f16_k(const __half* __restrict__ x, Gathered g, const __half* __restrict__ w1,
                           const __half* __restrict__ b1, const __half* __restrict__ w2,
                           const __half* __restrict__ b2, __half* __restrict__ y, int64_t M) {
  extern __shared__ __align__(128) unsigned char smem[];
  __half* xs = reinterpret_cast<__half*>(smem);  // [kBM][kLdT]: x, then y
  __half* hs = xs + kTileHalves;                 // [kBM][kLdT]: the hidden layer
  __half* ws = hs + kTileHalves;                 // kStages x [kWidth][kLdW]: weight slices, row n = output n
  const int tid = threadIdx.x, lane = tid & 31, warp = tid >> 5;
  const int wm = (warp >> 2) * 64, wn = (warp & 3) * 64;  // the warp's rows and columns
  const int64_t m0 = static_cast<int64_t>(blockIdx.x) * kBM;

  // Slice s: columns (s % kHalfSlices) * kBK of w1's rows (s < kHalfSlices), else of w2's.
  auto load_slice = [&](int s) {
    const __half* w = (s < kHalfSlices ? w1 : w2) + (s % kHalfSlices) * kBK;
    __half* dst = ws + (s % kStages) * kSliceHalves;
    for (int c = tid; c < kWidth * kBK / 8; c += kThreads) {
      const int n = c / (kBK / 8), q = c % (kBK / 8);
      cp_async16(dst + n * kLdW + q * 8, w + n * kWidth + q * 8, true);
    }
  };
  if (!g.filtered) {
    for (int c = tid; c < kBM * kWidth / 8; c += kThreads) {  // the x tile, rows past M zero
      const int r = c / (kWidth / 8), q = c % (kWidth / 8);
      const bool valid = m0 + r < M;
      cp_async16(xs + r * kLdT + q * 8, x + (valid ? (m0 + r) * kWidth + q * 8 : 0), valid);
    }
  }
#pragma unroll
  for (int s = 0; s < kStages - 1; ++s) {  // the x tile lands with slice 0's group
    load_slice(s);
    cp_async_commit();
  }
  if (g.filtered) {  // x + filtered[cell], rounded once to fp16 as gather_add_last rounds it
    for (int c = tid; c < kBM * kWidth / 8; c += kThreads) {
      const int r = c / (kWidth / 8), q = c % (kWidth / 8);
      uint4 out = make_uint4(0, 0, 0, 0);
      if (m0 + r < M) {
        const int64_t p = m0 + r, b = g.N >= M ? 0 : p / g.N;
        const uint4 xv = *reinterpret_cast<const uint4*>(x + p * kWidth + q * 8);
        const uint4 fv = *reinterpret_cast<const uint4*>(g.filtered + (b * g.cells + g.idx[p]) * kWidth + q * 8);
        const __half2 *xh = reinterpret_cast<const __half2*>(&xv), *fh = reinterpret_cast<const __half2*>(&fv);
        __half2* oh = reinterpret_cast<__half2*>(&out);
#pragma unroll
        for (int i = 0; i < 4; ++i) {
          const float2 a = __half22float2(xh[i]), f = __half22float2(fh[i]);
          oh[i] = __floats2half2_rn(a.x + f.x, a.y + f.y);
        }
      }
      *reinterpret_cast<uint4*>(xs + r * kLdT + q * 8) = out;  // seen by all after the first barrier
    }
  }

  float acc[4][8][4];
  auto zero = [&] {
#pragma unroll
    for (int i = 0; i < 4; ++i)
#pragma unroll
      for (int j = 0; j < 8; ++j)
#pragma unroll
        for (int e = 0; e < 4; ++e) acc[i][j][e] = 0.f;
  };
  // acc element e of fragment (i, j): row wm + 16 i + lane / 4 (+ 8 for e >= 2), column
  // wn + 8 j + 2 (lane % 4) (+ 1 for odd e). f(row, column, v0, v1) takes a pair.
  auto for_pairs = [&](auto f) {
#pragma unroll
    for (int i = 0; i < 4; ++i)
#pragma unroll
      for (int j = 0; j < 8; ++j) {
        const int r = wm + 16 * i + (lane >> 2), c = wn + 8 * j + 2 * (lane & 3);
        f(r, c, acc[i][j][0], acc[i][j][1]);
        f(r + 8, c, acc[i][j][2], acc[i][j][3]);
      }
  };
  zero();
  for (int s = 0; s < kSlices; ++s) {
    cp_async_wait<kStages - 2>();  // slice s (and the x tile) landed for this thread ...
    __syncthreads();               // ... and for all; every warp is done with slice s - 1's buffer
    if (s + kStages - 1 < kSlices) load_slice(s + kStages - 1);
    cp_async_commit();  // (empty near the end: keeps the group count the wait relies on)
    const __half* a_tile = s < kHalfSlices ? xs : hs;
    const __half* w_slice = ws + (s % kStages) * kSliceHalves;
    const int ka = (s % kHalfSlices) * kBK;
#pragma unroll
    for (int kk = 0; kk < kBK; kk += 16) {
      unsigned a[4][4];
#pragma unroll
      for (int i = 0; i < 4; ++i)  // rows 0-15 x k 0-7, rows 0-15 x k 8-15 ... as mma's a0-a3
        ldmatrix_x4(a[i], a_tile + (wm + 16 * i + (lane & 15)) * kLdT + ka + kk + (lane >> 4) * 8);
#pragma unroll
      for (int jp = 0; jp < 4; ++jp) {  // two 8-column fragments: (b0, b1) of each
        unsigned b[4];
        ldmatrix_x4(b, w_slice + (wn + 16 * jp + (lane & 7) + (lane >> 4) * 8) * kLdW + kk + ((lane >> 3) & 1) * 8);
#pragma unroll
        for (int i = 0; i < 4; ++i) {
          mma16816(acc[i][2 * jp], a[i], b[0], b[1]);
          mma16816(acc[i][2 * jp + 1], a[i], b[2], b[3]);
        }
      }
    }
    if (s == kHalfSlices - 1) {  // the hidden layer; read from slice kHalfSlices on, after its barrier
      for_pairs([&](int r, int c, float v0, float v1) {
        const float2 bias = __half22float2(*reinterpret_cast<const __half2*>(b1 + c));
        v0 += bias.x, v1 += bias.y;
        *reinterpret_cast<__half2*>(hs + r * kLdT + c) = __floats2half2_rn(v0 < 0.f ? 0.f : v0, v1 < 0.f ? 0.f : v1);
      });
      zero();
    }
  }
  // y over the x tile (each pair read and written by the same thread; no warp reads xs now).
  for_pairs([&](int r, int c, float v0, float v1) {
    const float2 bias = __half22float2(*reinterpret_cast<const __half2*>(b2 + c));
    __half2* p = reinterpret_cast<__half2*>(xs + r * kLdT + c);
    const float2 res = __half22float2(*p);
    *p = __floats2half2_rn(v0 + bias.x + res.x, v1 + bias.y + res.y);
  });
  __syncthreads();
  for (int c = tid; c < kBM * kWidth / 8; c += kThreads) {
    const int r = c / (kWidth / 8), q = c % (kWidth / 8);
    if (m0 + r < M)
      *reinterpret_cast<uint4*>(y + (m0 + r) * kWidth + q * 8) = *reinterpret_cast<const uint4*>(xs + r * kLdT + q * 8);
  }
}

}  // namespace

bool channel_mlp_last_f16_fused(const MlpShape& s) {
  return s.F == kWidth && s.H == kWidth && device_major() >= 8 &&
         device_attribute<cudaDevAttrMaxSharedMemoryPerBlockOptin>() >= kSmemBytes;
}

namespace {

bool launch(const void* x, const Gathered& g, const void* w1, const void* b1, const void* w2, const void* b2, void* y,
            const MlpShape& s, Stream st) {
  if (!channel_mlp_last_f16_fused(s)) return false;
  for (const void* p : {x, static_cast<const void*>(g.filtered), w1, b1, w2, b2, static_cast<const void*>(y)})
    if (!aligned16(p)) return false;  // (a null filtered is aligned)
  const int64_t M = s.B * s.N;
  if (M == 0) return true;
  static const bool opted_in = [] {  // the kernel's shared memory above 48 KB, asked once
    WAFFLE_CUDA_CHECK(
        cudaFuncSetAttribute(channel_mlp_last_f16_k, cudaFuncAttributeMaxDynamicSharedMemorySize, kSmemBytes));
    return true;
  }();
  (void)opted_in;
  const int64_t blocks = (M + kBM - 1) / kBM;
  WAFFLE_CHECK(blocks <= 0x7fffffff, "channel_mlp (CUDA, fp16): ", M, " points is more than one launch takes");
  channel_mlp_last_f16_k<<<static_cast<unsigned>(blocks), kThreads, kSmemBytes, as_cuda(st)>>>(
      static_cast<const __half*>(x), g, static_cast<const __half*>(w1), static_cast<const __half*>(b1),
      static_cast<const __half*>(w2), static_cast<const __half*>(b2), static_cast<__half*>(y), M);
  WAFFLE_CUDA_LAUNCH_CHECK("channel_mlp (fp16, one kernel)");
  return true;
}

}  // namespace

bool channel_mlp_last_f16_fused_fwd(const void* x, const void* w1, const void* b1, const void* w2, const void* b2,
                                    void* y, const MlpShape& s, Stream st) {
  return launch(x, Gathered{}, w1, b1, w2, b2, y, s, st);
}

bool channel_mlp_last_f16_gathered_fwd(const void* x, const void* filtered, const int32_t* idx, int64_t cells,
                                       const void* w1, const void* b1, const void* w2, const void* b2, void* y,
                                       const MlpShape& s, Stream st) {
  WAFFLE_CHECK(filtered && idx && cells > 0, "channel_mlp (fp16, gathered): needs the filtered grids and cell index");
  return launch(x, Gathered{static_cast<const __half*>(filtered), idx, s.N, cells}, w1, b1, w2, b2, y, s, st);
}

}  // namespace waffle::kernels::cuda
