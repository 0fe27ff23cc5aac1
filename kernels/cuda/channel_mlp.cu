// CUDA channel_mlp (see kernels/fused.h): y = x + w2 relu(w1 x + b1) + b2, x [B, F, N].
// TF32 (MlpShape::tf32; F and H multiples of 16, at most 256; sm_80+): one fused kernel, because
//   the composition below moves the [H, N] hidden layer through DRAM four times and x twice,
//   while the ideal reads x once and writes y once.
//   Block: BN = 64 consecutive points of one batch and every channel; 256 threads (8 warps).
//   Shared memory: the x tile [F][64] and the hidden tile [H][64], both rounded to TF32 once
//   (row stride 72 floats), and two k-slices [max(F, H)][32] of w1 or w2 (row stride 36) that
//   cp.async streams from L2 into one buffer while the tensor cores read the other: 216 KB at
//   F = H = 256, so one block per SM. Each block reads each weight once (2 F H 4 bytes, 512 KB).
//   Warp w owns output fragments (rows (w / 2 + 4 i) * 16, columns ((w % 2) * 2 + j) * 16),
//   i < 4, j < 2: rows interleave by 4 so narrow widths still spread over the warps.
//   hidden = tf32(relu(w1 x + b1)) never leaves shared memory; w2 hidden is stored over the x
//   tile (no longer needed) and the epilogue adds b2 and the fp32 x, read again from global
//   memory (still in L2), writing y coalesced.
//   Precision: the products' operands are rounded to TF32 (10 explicit mantissa bits, unit
//   roundoff 2^-11) and multiplied exactly; sums, biases, ReLU and the residual are fp32. That is
//   what cuBLAS's TF32 mode gives the composition too (relative error ~1e-3 or less).
//   Fixed summation order: bitwise deterministic.
// Strict fp32 (the default) and shapes the kernel does not take: two cuBLAS products
//   (kernels/gemm.h) with an in-place ReLU and the residual add, the hidden layer in memory.
#include <mma.h>

#include <algorithm>

#include "kernels/cuda/check.cuh"
#include "kernels/cuda/cp_async.cuh"
#include "kernels/elementwise.h"
#include "kernels/fused.h"
#include "kernels/gemm.h"

namespace waffle::kernels::cuda {
namespace {

constexpr int kBN = 64;         // points per block
constexpr int kBK = 32;         // k columns of a weight slice
constexpr int kMaxWidth = 256;  // F and H at most: 4 row fragments per warp
constexpr int kThreads = 256;   // 8 warps
// Row strides in floats. A B-fragment load reads rows k = lane % 4 (+4) at column lane / 4: a
// stride of 8 banks mod 32 puts the 32 lanes in 32 banks. An A-fragment load reads rows lane / 4
// (+8) at column lane % 4: a stride of 4 banks mod 32 does the same. Both keep rows 32-byte aligned.
constexpr int kLdT = kBN + 8;
constexpr int kLdW = kBK + 4;

size_t smem_bytes(int64_t F, int64_t H) {
  return sizeof(float) * static_cast<size_t>((F + H) * kLdT + 2 * std::max(F, H) * kLdW);
}

#if defined(__CUDA_ARCH__) && __CUDA_ARCH__ >= 800
namespace wmma = nvcuda::wmma;
using FragA = wmma::fragment<wmma::matrix_a, 16, 16, 8, wmma::precision::tf32, wmma::row_major>;
using FragB = wmma::fragment<wmma::matrix_b, 16, 16, 8, wmma::precision::tf32, wmma::row_major>;
using FragC = wmma::fragment<wmma::accumulator, 16, 16, 8, float>;

// An asynchronous copy of 4 bytes, or none (bytes = 0: a zero).
__device__ __forceinline__ void cp_async4(float* dst, const float* src, int bytes) {
  asm volatile("cp.async.ca.shared.global [%0], [%1], 4, %2;\n" ::"r"(
                   static_cast<unsigned>(__cvta_generic_to_shared(dst))),
               "l"(__cvta_generic_to_global(src)), "r"(bytes)
               : "memory");
}

// Four floats into 16-byte aligned dst, the first `valid` from src (which must be a readable
// address even when valid is 0), the rest zero: one copy when src is 16-byte aligned, else four.
__device__ __forceinline__ void copy4(float* dst, const float* src, int valid, bool vec) {
  if (vec) {
    cp_async16(dst, src, 4 * valid);
  } else {
#pragma unroll
    for (int i = 0; i < 4; ++i) cp_async4(dst + i, i < valid ? src + i : src, i < valid ? 4 : 0);
  }
}

// Columns [k0, k0 + kBK) of W [M, K] into ws [M][kLdW], zero past K (K is a multiple of 16).
__device__ void load_slice(float* ws, const float* W, int M, int K, int k0, bool vec) {
  for (int e = threadIdx.x; e < M * (kBK / 4); e += kThreads) {
    const int r = e / (kBK / 4), k = k0 + (e % (kBK / 4)) * 4;
    const int valid = K - k >= 4 ? 4 : 0;
    copy4(ws + r * kLdW + (k - k0), W + static_cast<int64_t>(r) * K + (valid ? k : 0), valid, vec);
  }
}

// x[b, :, n0 : n0 + kBN] into xs [F][kLdT], zero past N. round_x then rounds each thread's own
// elements to TF32 once its copies have landed (its own, so no barrier is needed before it).
__device__ void load_x(float* xs, const float* xb, int F, int64_t N, int64_t n0, bool vec) {
  for (int e = threadIdx.x; e < F * (kBN / 4); e += kThreads) {
    const int f = e / (kBN / 4), j = (e % (kBN / 4)) * 4;
    const int64_t left = N - (n0 + j);
    const int valid = left >= 4 ? 4 : (left > 0 ? static_cast<int>(left) : 0);
    const float* row = xb + f * N;
    copy4(xs + f * kLdT + j, valid ? row + n0 + j : row, valid, vec);
  }
}
__device__ void round_x(float* xs, int F) {
  for (int e = threadIdx.x; e < F * (kBN / 4); e += kThreads) {
    float4* p = reinterpret_cast<float4*>(xs + (e / (kBN / 4)) * kLdT + (e % (kBN / 4)) * 4);
    float4 v = *p;
    v.x = wmma::__float_to_tf32(v.x);
    v.y = wmma::__float_to_tf32(v.y);
    v.z = wmma::__float_to_tf32(v.z);
    v.w = wmma::__float_to_tf32(v.w);
    *p = v;
  }
}

// acc = W [M, K] . src [K][kBN] (src in shared memory, TF32 already). On entry slice 0 of W is
// committed into buffer 0 of ws; each step streams slice s + 1 into the other buffer while the
// warps multiply slice s. Returns after a barrier, with no copies pending and ws free.
__device__ void gemm(FragC (&acc)[4][2], const float* W, int M, int K, const float* src, float* ws, int wbuf,
                     bool vec) {
  const int warp = threadIdx.x / 32, mfrags = M / 16;
#pragma unroll
  for (int i = 0; i < 4; ++i)
#pragma unroll
    for (int j = 0; j < 2; ++j) wmma::fill_fragment(acc[i][j], 0.f);
  const int slices = (K + kBK - 1) / kBK;
  for (int s = 0; s < slices; ++s) {
    if (s + 1 < slices) {
      load_slice(ws + ((s + 1) & 1) * wbuf, W, M, K, (s + 1) * kBK, vec);
      cp_commit();
      cp_wait<1>();
    } else {
      cp_wait<0>();
    }
    __syncthreads();
    const float* w = ws + (s & 1) * wbuf;
    const int kw = K - s * kBK < kBK ? K - s * kBK : kBK;
#pragma unroll
    for (int kk = 0; kk < kBK; kk += 8) {
      if (kk >= kw) break;
      FragB bf[2];
#pragma unroll
      for (int j = 0; j < 2; ++j)
        wmma::load_matrix_sync(bf[j], src + (s * kBK + kk) * kLdT + ((warp % 2) * 2 + j) * 16, kLdT);
#pragma unroll
      for (int i = 0; i < 4; ++i) {
        const int rf = warp / 2 + 4 * i;
        if (rf >= mfrags) continue;
        FragA af;
        wmma::load_matrix_sync(af, w + rf * 16 * kLdW + kk, kLdW);
#pragma unroll
        for (int t = 0; t < af.num_elements; ++t) af.x[t] = wmma::__float_to_tf32(af.x[t]);
#pragma unroll
        for (int j = 0; j < 2; ++j) wmma::mma_sync(acc[i][j], af, bf[j], acc[i][j]);
      }
    }
    __syncthreads();  // before the next step overwrites this buffer
  }
}

__device__ void store_acc(float* dst, FragC (&acc)[4][2], int M) {
  const int warp = threadIdx.x / 32;
#pragma unroll
  for (int i = 0; i < 4; ++i) {
    const int rf = warp / 2 + 4 * i;
    if (rf >= M / 16) continue;
#pragma unroll
    for (int j = 0; j < 2; ++j)
      wmma::store_matrix_sync(dst + rf * 16 * kLdT + ((warp % 2) * 2 + j) * 16, acc[i][j], kLdT,
                              wmma::mem_row_major);
  }
}
#endif

// xvec: x and y 16-byte aligned and N a multiple of 4 (every row of x aligned); wvec: w1 and w2
// 16-byte aligned (their rows are, F and H being multiples of 16).
__global__ void __launch_bounds__(kThreads, 1)
channel_mlp_tf32_k(const float* __restrict__ x, const float* __restrict__ w1, const float* __restrict__ b1,
                   const float* __restrict__ w2, const float* __restrict__ b2, float* __restrict__ y, MlpShape s,
                   bool xvec, bool wvec) {
#if defined(__CUDA_ARCH__) && __CUDA_ARCH__ >= 800
  extern __shared__ __align__(128) float smem[];
  const int F = static_cast<int>(s.F), H = static_cast<int>(s.H), wbuf = (F > H ? F : H) * kLdW;
  const int64_t N = s.N, n0 = static_cast<int64_t>(blockIdx.x) * kBN, b = blockIdx.y;
  float* xs = smem;            // [F][kLdT]: the x tile, then w2 hidden
  float* hs = xs + F * kLdT;   // [H][kLdT]: the hidden tile
  float* ws = hs + H * kLdT;   // 2 x [max(F, H)][kLdW]: weight slices
  const float* xb = x + b * F * N;
  float* yb = y + b * F * N;

  load_x(xs, xb, F, N, n0, xvec);
  load_slice(ws, w1, H, F, 0, wvec);
  cp_commit();
  cp_wait<0>();
  round_x(xs, F);  // gemm's first barrier publishes it

  FragC acc[4][2];
  gemm(acc, w1, H, F, xs, ws, wbuf, wvec);
  load_slice(ws, w2, F, H, 0, wvec);  // streams in while the hidden tile is finished
  cp_commit();
  store_acc(hs, acc, H);
  __syncthreads();
  for (int e = threadIdx.x; e < H * kBN; e += kThreads) {
    const int h = e / kBN;
    float* p = hs + h * kLdT + e % kBN;
    *p = wmma::__float_to_tf32(fmaxf(*p + b1[h], 0.f));  // fmaxf: NaN -> 0, like relu_fwd
  }
  gemm(acc, w2, F, H, hs, ws, wbuf, wvec);  // its first barrier publishes the hidden tile
  store_acc(xs, acc, F);
  __syncthreads();

  // y = (w2 hidden + b2) + x, the order of the composition.
  for (int e = threadIdx.x; e < F * (kBN / 4); e += kThreads) {
    const int f = e / (kBN / 4), j = (e % (kBN / 4)) * 4;
    const int64_t n = n0 + j, o = f * N + n;
    const float4 a = *reinterpret_cast<const float4*>(xs + f * kLdT + j);
    const float bias = b2[f];
    if (xvec && n + 4 <= N) {
      const float4 xv = *reinterpret_cast<const float4*>(xb + o);
      *reinterpret_cast<float4*>(yb + o) =
          make_float4(a.x + bias + xv.x, a.y + bias + xv.y, a.z + bias + xv.z, a.w + bias + xv.w);
    } else {
      const float r[4] = {a.x, a.y, a.z, a.w};
      for (int i = 0; i < 4 && n + i < N; ++i) yb[o + i] = r[i] + bias + xb[o + i];
    }
  }
#endif
}

// The largest dynamic shared memory a block may have, 0 without TF32 tensor cores (sm_80+).
// Asked of the current device once, like the memory pool (kernels/cuda/device.cu).
int fused_smem_limit() {
  static const int limit = [] {
    if (device_major() < 8) return 0;
    const int optin = device_attribute<cudaDevAttrMaxSharedMemoryPerBlockOptin>();
    WAFFLE_CUDA_CHECK(
        cudaFuncSetAttribute(channel_mlp_tf32_k, cudaFuncAttributeMaxDynamicSharedMemorySize, optin));
    return optin;
  }();
  return limit;
}

}  // namespace

bool channel_mlp_fused(const MlpShape& s) {
  const bool widths = s.F >= 16 && s.H >= 16 && s.F <= kMaxWidth && s.H <= kMaxWidth && s.F % 16 == 0 &&
                      s.H % 16 == 0;
  return s.tf32 && widths && s.B <= 65535 && smem_bytes(s.F, s.H) <= static_cast<size_t>(fused_smem_limit());
}

void channel_mlp_fwd(const float* x, const float* w1, const float* b1, const float* w2, const float* b2,
                     float* y, float* hidden, const MlpShape& s, Stream st) {
  if (channel_mlp_fused(s)) {
    if (s.B * s.N == 0) return;
    const bool xvec = s.N % 4 == 0 && aligned16(x) && aligned16(y), wvec = aligned16(w1) && aligned16(w2);
    const dim3 grid(static_cast<unsigned>((s.N + kBN - 1) / kBN), static_cast<unsigned>(s.B));
    channel_mlp_tf32_k<<<grid, kThreads, smem_bytes(s.F, s.H), as_cuda(st)>>>(x, w1, b1, w2, b2, y, s, xvec,
                                                                              wvec);
    WAFFLE_CUDA_LAUNCH_CHECK("channel_mlp_tf32");
    return;
  }
  if (!hidden)
    throw Error("channel_mlp (CUDA): strict fp32 and this shape need the hidden scratch of B * H * N floats "
                "(pass it when channel_mlp_fused() is false)");
  GemmShape g1{s.B, s.F, s.H, s.N, 1, s.tf32}, g2{s.B, s.H, s.F, s.N, 1, s.tf32};
  conv1x1_fwd(x, w1, b1, hidden, g1, st);
  relu_fwd(hidden, hidden, s.B * s.H * s.N, st);
  conv1x1_fwd(hidden, w2, b2, y, g2, st);
  binary_fwd(BinaryOp::Add, y, x, y, s.B * s.F * s.N, st);
}

}  // namespace waffle::kernels::cuda
