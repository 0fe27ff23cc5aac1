// edge_conv_max through cuBLAS (see kernels/fused.h), a chunk of points at a time: one kernel
// writes the chunk's hidden layer h [F, P*K] = relu(b1 + w1 (x[nbr] - x[n])), cuBLAS multiplies
// z [G, P*K] = w2 h, and one kernel takes each point's max over its K columns, so the
// [B, F, N, K] tensor never exists whole (chunk size: kEdgeConvChunkCols in kernels/fused.h).
// cuBLAS's products are what hand-written tiles did not reach: 2.2 ms TF32 against 8.8 for a
// wmma tile (removed in session 5), 4.6 ms strict against 7.2 for a SIMT tile (removed in
// session 6; the 108 ms once seen for strict cuBLAS was its first call's kernel loading).
// TF32: h and a copy of w2 are rounded to TF32 (round to nearest) before the product, so the
// result does not depend on how cuBLAS converts fp32 operands; sums stay fp32.
// Strict: the same with cuBLAS's fp32 products. cuBLAS's products are bitwise reproducible on one
// GPU model and toolkit, and the kernels here have a fixed order: deterministic.
#include <mma.h>

#include <algorithm>

#include "kernels/cuda/check.cuh"
#include "kernels/fused.h"
#include "kernels/gemm.h"
#include "kernels/index.h"
#include "kernels/max_rule.h"

namespace waffle::kernels::cuda {
namespace {

constexpr int kMaxC = 8;

__device__ __forceinline__ float round_tf32(float v) {
#if defined(__CUDA_ARCH__) && __CUDA_ARCH__ >= 800
  return nvcuda::wmma::__float_to_tf32(v);
#else
  return v;
#endif
}

// A thread per column j of the chunk (point n0 + j / K, neighbour j % K) and group of kRowsPerThread
// hidden rows (grid-stride; consecutive threads take consecutive columns of one group, so the
// writes coalesce): its C channel differences in registers, then its rows. Splitting the rows
// gives a small, L2-resident chunk enough threads (16,384 columns: 131,072 threads, not 16,384).
// A bad neighbour index is recorded in *bad and read as the point itself (the op throws afterwards).
constexpr int kRowsPerThread = 32;

__global__ void edge_hidden_k(const float* __restrict__ x, const int32_t* __restrict__ nbr,
                              const float* __restrict__ w1, const float* __restrict__ b1, float* __restrict__ h,
                              EdgeConvShape s, int64_t b, int64_t n0, int64_t cols, bool tf32, uint64_t* bad) {
  const int64_t N = s.N, K = s.K, groups = (s.F + kRowsPerThread - 1) / kRowsPerThread;
  const float* xb = x + b * s.C * N;
  for (int64_t e = blockIdx.x * (int64_t)blockDim.x + threadIdx.x; e < cols * groups;
       e += (int64_t)gridDim.x * blockDim.x) {
    const int64_t j = e % cols, f0 = (e / cols) * kRowsPerThread;
    const int64_t n = n0 + j / K, pos = (b * N + n0) * K + j;
    int64_t m = nbr[pos];
    if (m < 0 || m >= N) {
      if (bad) atomicMin(reinterpret_cast<unsigned long long*>(bad), (unsigned long long)pos);
      m = n;
    }
    float rel[kMaxC];
#pragma unroll
    for (int c = 0; c < kMaxC; ++c) rel[c] = c < s.C ? xb[c * N + m] - xb[c * N + n] : 0.f;
    const int64_t f1 = f0 + kRowsPerThread < s.F ? f0 + kRowsPerThread : s.F;
    for (int64_t f = f0; f < f1; ++f) {
      float z = 0.f;  // in channel order, as the CPU kernel
#pragma unroll
      for (int c = 0; c < kMaxC; ++c)
        if (c < s.C) z += __ldg(w1 + f * s.C + c) * rel[c];
      const float v = fmaxf(z + __ldg(b1 + f), 0.f);
      h[f * cols + j] = tf32 ? round_tf32(v) : v;
    }
  }
}

// y[b, g, n0 + p] = the max over point p's K columns of z[g, :] (max_k's rule).
__global__ void edge_max_k(const float* __restrict__ z, float* __restrict__ y, EdgeConvShape s, int64_t b,
                           int64_t n0, int64_t points, int64_t cols) {
  for (int64_t e = blockIdx.x * (int64_t)blockDim.x + threadIdx.x; e < s.G * points;
       e += (int64_t)gridDim.x * blockDim.x) {
    const int64_t g = e / points, p = e % points;
    const float* r = z + g * cols + p * s.K;
    float best = r[0];
    for (int64_t k = 1; k < s.K; ++k)
      if (max_beats(r[k], best)) best = r[k];
    y[(b * s.G + g) * s.N + n0 + p] = best;
  }
}

__global__ void round_tf32_k(const float* __restrict__ src, float* __restrict__ dst, int64_t n) {
  for (int64_t i = blockIdx.x * (int64_t)blockDim.x + threadIdx.x; i < n; i += (int64_t)gridDim.x * blockDim.x)
    dst[i] = round_tf32(src[i]);
}

// Points per chunk: chunk_cols / K, at least 1, at most all of them.
int64_t chunk_points(const EdgeConvShape& s, int64_t chunk_cols) {
  return std::max<int64_t>(1, std::min<int64_t>(s.N, chunk_cols / std::max<int64_t>(1, s.K)));
}

}  // namespace

int64_t edge_conv_gemm_scratch_floats(const EdgeConvShape& s, int64_t chunk_cols) {
  return chunk_points(s, chunk_cols) * s.K * (s.F + s.G) + s.G * s.F;
}

void edge_conv_max_gemm_fwd(const float* x, const int32_t* nbr, const float* w1, const float* b1, const float* w2,
                            float* y, float* scratch, int64_t chunk_cols, bool tf32, const EdgeConvShape& s,
                            uint64_t* bad, Stream st) {
  if (s.B * s.G * s.N == 0) return;
  if (s.C > kMaxC)
    throw Error(str("edge_conv_max (CUDA, cuBLAS): at most ", kMaxC, " input channels, got C = ", s.C));
  tf32 = tf32 && device_major() >= 8;
  const int64_t P = chunk_points(s, chunk_cols), max_cols = P * s.K;
  float* h = scratch;
  float* z = h + max_cols * s.F;
  const float* w = w2;
  if (tf32) {  // a TF32 copy of w2, behind h and z
    float* w_tf32 = z + max_cols * s.G;
    round_tf32_k<<<grid_for(s.G * s.F, 256), 256, 0, as_cuda(st)>>>(w2, w_tf32, s.G * s.F);
    WAFFLE_CUDA_LAUNCH_CHECK("edge_conv_max: round w2 to TF32");
    w = w_tf32;
  }
  GemmShape g;
  g.Ci = s.F;
  g.Co = s.G;
  g.tf32 = tf32;
  for (int64_t b = 0; b < s.B; ++b)
    for (int64_t n0 = 0; n0 < s.N; n0 += P) {
      const int64_t points = std::min(P, s.N - n0), cols = points * s.K;
      const int64_t threads = cols * ((s.F + kRowsPerThread - 1) / kRowsPerThread);
      edge_hidden_k<<<grid_for(threads, 128), 128, 0, as_cuda(st)>>>(x, nbr, w1, b1, h, s, b, n0, cols, tf32, bad);
      WAFFLE_CUDA_LAUNCH_CHECK("edge_conv_max: hidden layer");
      g.S = cols;
      conv1x1_fwd(h, w, nullptr, z, g, st);
      edge_max_k<<<grid_for(s.G * points, 256), 256, 0, as_cuda(st)>>>(z, y, s, b, n0, points, cols);
      WAFFLE_CUDA_LAUNCH_CHECK("edge_conv_max: max over the neighbours");
    }
}

}  // namespace waffle::kernels::cuda
