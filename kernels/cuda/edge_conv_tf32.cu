// edge_conv_max on TF32 tensor cores (see kernels/fused.h), for --precision tf32.
// Block: 128 output rows (g) x 128 columns (128 / K points x K neighbours), 8 warps, each warp a
// 32 x 64 sub-tile of 2 x 4 wmma m16n16k8 accumulators. The hidden width F is walked in steps of
// 32: the block stages w2's 128 x 32 slice and computes the 32 x 128 hidden slice,
// relu(b1 + w1 (x[nbr] - x[n])), straight into shared memory (rounded to TF32 once, there), so
// the [F, N*K] hidden layer never exists in memory. The epilogue stores the accumulators 32
// rows at a time into shared memory (over the operand tiles) and takes each point's max over
// its K columns. Accumulation is fp32 in a fixed order: bitwise deterministic.
#include <mma.h>

#include "kernels/cuda/check.cuh"
#include "kernels/cuda/edge_conv_tile.cuh"

namespace waffle::kernels::cuda {
namespace {

namespace wmma = nvcuda::wmma;

constexpr int kRows = 128, kCols = edge_tile::kCols, kStep = 32, kThreads = 256;
constexpr int kLdA = kStep + 4, kLdB = kCols + 4;  // +4: fragment loads spread over the banks
constexpr int kStageRows = 32;
// The operand tiles; the epilogue's staging rows reuse the same bytes.
constexpr int kOperandFloats = kRows * kLdA + kStep * kLdB;
static_assert(kStageRows * kLdB <= kOperandFloats, "the epilogue stage fits over the operand tiles");

__global__ void __launch_bounds__(kThreads)
edge_conv_max_tf32_k(const float* __restrict__ x, const int32_t* __restrict__ nbr, const float* __restrict__ w1,
                     const float* __restrict__ b1, const float* __restrict__ w2, float* __restrict__ y,
                     EdgeConvShape s, int tile_points, uint64_t* bad) {
#if defined(__CUDA_ARCH__) && __CUDA_ARCH__ >= 800
  __shared__ __align__(32) float smem[kOperandFloats];
  __shared__ float rel[edge_tile::kMaxC][kCols];
  float* As = smem;                 // [kRows][kLdA]: w2[g0 + r, f0 + k]
  float* Bs = smem + kRows * kLdA;  // [kStep][kLdB]: hidden[f0 + k, column]
  const int tid = threadIdx.x, warp = tid / 32;
  const int wr = (warp / 2) * 32, wc = (warp % 2) * 64;  // the warp's sub-tile
  const int64_t b = blockIdx.z, n0 = (int64_t)blockIdx.x * tile_points, g0 = (int64_t)blockIdx.y * kRows;
  const int points = (int)(s.N - n0 < tile_points ? s.N - n0 : (int64_t)tile_points);
  const int cols = points * (int)s.K;
  edge_tile::load_differences<kThreads>(rel, x, nbr, s, b, n0, cols, bad);
  __syncthreads();

  wmma::fragment<wmma::accumulator, 16, 16, 8, float> acc[2][4];
#pragma unroll
  for (int i = 0; i < 2; ++i)
#pragma unroll
    for (int j = 0; j < 4; ++j) wmma::fill_fragment(acc[i][j], 0.f);

  for (int64_t f0 = 0; f0 < s.F; f0 += kStep) {
    for (int e = tid; e < kRows * kStep; e += kThreads) {  // consecutive threads: consecutive f
      const int r = e / kStep, k = e % kStep;
      const int64_t g = g0 + r, f = f0 + k;
      As[r * kLdA + k] = wmma::__float_to_tf32((g < s.G && f < s.F) ? w2[g * s.F + f] : 0.f);
    }
    for (int e = tid; e < kStep * kCols; e += kThreads) {
      const int k = e / kCols, j = e % kCols;
      const int64_t f = f0 + k;
      Bs[k * kLdB + j] = wmma::__float_to_tf32((f < s.F && j < cols) ? edge_tile::hidden(w1, b1, rel, f, j, s.C) : 0.f);
    }
    __syncthreads();
#pragma unroll
    for (int k = 0; k < kStep; k += 8) {
      wmma::fragment<wmma::matrix_a, 16, 16, 8, wmma::precision::tf32, wmma::row_major> a[2];
      wmma::fragment<wmma::matrix_b, 16, 16, 8, wmma::precision::tf32, wmma::row_major> bf[4];
#pragma unroll
      for (int i = 0; i < 2; ++i) wmma::load_matrix_sync(a[i], As + (wr + 16 * i) * kLdA + k, kLdA);
#pragma unroll
      for (int j = 0; j < 4; ++j) wmma::load_matrix_sync(bf[j], Bs + k * kLdB + wc + 16 * j, kLdB);
#pragma unroll
      for (int i = 0; i < 2; ++i)
#pragma unroll
        for (int j = 0; j < 4; ++j) wmma::mma_sync(acc[i][j], a[i], bf[j], acc[i][j]);
    }
    __syncthreads();
  }

  // Stage q: rows [32 q, 32 q + 32) of the tile, held by warps 2q and 2q + 1.
  float* Ys = smem;  // [kStageRows][kLdB]
  for (int q = 0; q < kRows / kStageRows; ++q) {
    if (warp / 2 == q) {
#pragma unroll
      for (int i = 0; i < 2; ++i)
#pragma unroll
        for (int j = 0; j < 4; ++j)
          wmma::store_matrix_sync(Ys + (16 * i) * kLdB + wc + 16 * j, acc[i][j], kLdB, wmma::mem_row_major);
    }
    __syncthreads();
    edge_tile::store_max<kThreads>(Ys, kLdB, kStageRows, g0 + q * kStageRows, s, b, n0, points, tile_points, y);
    __syncthreads();
  }
#else
  __trap();  // not reached: edge_conv_max_tf32_fwd runs the fp32 kernel below sm_80
#endif
}

}  // namespace

void edge_conv_max_tf32_fwd(const float* x, const int32_t* nbr, const float* w1, const float* b1, const float* w2,
                            float* y, const EdgeConvShape& s, uint64_t* bad, Stream st) {
  if (s.B * s.G * s.N == 0) return;
  if (s.C > edge_tile::kMaxC || s.K > kCols)
    throw Error(str("edge_conv_max (CUDA, TF32): at most ", edge_tile::kMaxC, " input channels and ", kCols,
                    " neighbours, got C = ", s.C, ", K = ", s.K));
  if (device_major() < 8) return edge_conv_max_fwd(x, nbr, w1, b1, w2, y, s, bad, st);  // no TF32 tensor cores
  const int tile_points = (int)(kCols / s.K);
  dim3 grid((unsigned)((s.N + tile_points - 1) / tile_points), (unsigned)((s.G + kRows - 1) / kRows), (unsigned)s.B);
  edge_conv_max_tf32_k<<<grid, kThreads, 0, as_cuda(st)>>>(x, nbr, w1, b1, w2, y, s, tile_points, bad);
  WAFFLE_CUDA_LAUNCH_CHECK("edge_conv_max_tf32");
}

}  // namespace waffle::kernels::cuda
