// CUDA edge_conv_max, strict fp32 (see kernels/fused.h; the TF32 form is edge_conv_gemm.cu,
// channel_mlp is channel_mlp.cu, spatial_mix spatial_mix.cu).
// edge_conv_max_k: block = 128 output channels (g) x 128 columns (128 / K points x K neighbours),
// 256 threads, each accumulating an 8 x 8 register tile over the hidden width F in steps of 8.
// The right operand of each step, relu(b1 + w1 (x[nbr] - x[n])), is computed into shared memory
// from the tile's differences (C values per column, loaded once), so the [F, N*K] hidden layer
// never exists in memory. The epilogue stages 32 rows at a time in shared memory and takes the
// max over each point's K columns. Summation order is fixed: bitwise deterministic.
#include "kernels/cuda/check.cuh"
#include "kernels/cuda/edge_conv_tile.cuh"
#include "kernels/fused.h"
#include "kernels/index.h"
#include "kernels/max_rule.h"

namespace waffle::kernels::cuda {
namespace {

constexpr int kBM = 128, kBN = edge_tile::kCols, kBK = 8, kThreads = 256, kMaxC = edge_tile::kMaxC;
constexpr int kStage = 32;


__global__ void __launch_bounds__(kThreads)
edge_conv_max_k(const float* __restrict__ x, const int32_t* __restrict__ nbr, const float* __restrict__ w1,
                const float* __restrict__ b1, const float* __restrict__ w2, float* __restrict__ y,
                EdgeConvShape s, int tile_points, uint64_t* bad) {
  __shared__ __align__(16) float As[kBK][kBM];
  __shared__ __align__(16) float Bs[kBK][kBN];
  __shared__ float rel[kMaxC][kBN];
  __shared__ float Ys[kStage][kBN + 1];
  const int tid = threadIdx.x, tx = tid % 16, ty = tid / 16;
  const int64_t b = blockIdx.z, n0 = (int64_t)blockIdx.x * tile_points, g0 = (int64_t)blockIdx.y * kBM;
  const int64_t N = s.N, K = s.K, F = s.F;
  const int points = (int)(N - n0 < tile_points ? N - n0 : (int64_t)tile_points);
  const int cols = points * (int)K;
  edge_tile::load_differences<kThreads>(rel, x, nbr, s, b, n0, cols, bad);
  __syncthreads();

  float acc[8][8];
#pragma unroll
  for (int i = 0; i < 8; ++i)
#pragma unroll
    for (int j = 0; j < 8; ++j) acc[i][j] = 0.f;

  for (int64_t f0 = 0; f0 < F; f0 += kBK) {
    for (int e = tid; e < kBK * kBM; e += kThreads) {
      const int m = e / kBK, kk = e % kBK;
      const int64_t g = g0 + m, f = f0 + kk;
      As[kk][m] = (g < s.G && f < F) ? w2[g * F + f] : 0.f;
    }
    for (int e = tid; e < kBK * kBN; e += kThreads) {
      const int kk = e / kBN, j = e % kBN;
      const int64_t f = f0 + kk;
      Bs[kk][j] = (f < F && j < cols) ? edge_tile::hidden(w1, b1, rel, f, j, s.C) : 0.f;
    }
    __syncthreads();
#pragma unroll
    for (int kk = 0; kk < kBK; ++kk) {
      float a[8], bv[8];
      *reinterpret_cast<float4*>(a) = *reinterpret_cast<const float4*>(&As[kk][ty * 4]);
      *reinterpret_cast<float4*>(a + 4) = *reinterpret_cast<const float4*>(&As[kk][64 + ty * 4]);
      *reinterpret_cast<float4*>(bv) = *reinterpret_cast<const float4*>(&Bs[kk][tx * 4]);
      *reinterpret_cast<float4*>(bv + 4) = *reinterpret_cast<const float4*>(&Bs[kk][64 + tx * 4]);
#pragma unroll
      for (int i = 0; i < 8; ++i)
#pragma unroll
        for (int j = 0; j < 8; ++j) acc[i][j] += a[i] * bv[j];
    }
    __syncthreads();
  }

  // Epilogue in four stages of 32 rows: stage q holds rows (q / 2) * 64 + (q % 2) * 32 + [0, 32).
#pragma unroll
  for (int q = 0; q < 4; ++q) {
    if (ty / 8 == q % 2) {
#pragma unroll
      for (int i4 = 0; i4 < 4; ++i4) {
        const int lr = ty * 4 + i4 - (q % 2) * 32;
#pragma unroll
        for (int j = 0; j < 8; ++j) Ys[lr][j < 4 ? tx * 4 + j : 64 + tx * 4 + j - 4] = acc[(q / 2) * 4 + i4][j];
      }
    }
    __syncthreads();
    const int64_t row0 = g0 + (q / 2) * 64 + (q % 2) * 32;
    edge_tile::store_max<kThreads>(&Ys[0][0], kBN + 1, kStage, row0, s, b, n0, points, tile_points, y);
    __syncthreads();
  }
}

}  // namespace

void edge_conv_max_fwd(const float* x, const int32_t* nbr, const float* w1, const float* b1, const float* w2,
                       float* y, const EdgeConvShape& s, uint64_t* bad, Stream st) {
  if (s.B * s.G * s.N == 0) return;
  if (s.C > kMaxC || s.K > kBN)
    throw Error(str("edge_conv_max (CUDA): at most ", kMaxC, " input channels and ", kBN,
                    " neighbours, got C = ", s.C, ", K = ", s.K));
  const int tile_points = (int)(kBN / s.K);
  dim3 grid((unsigned)((s.N + tile_points - 1) / tile_points), (unsigned)((s.G + kBM - 1) / kBM), (unsigned)s.B);
  edge_conv_max_k<<<grid, kThreads, 0, as_cuda(st)>>>(x, nbr, w1, b1, w2, y, s, tile_points, bad);
  WAFFLE_CUDA_LAUNCH_CHECK("edge_conv_max");
}

}  // namespace waffle::kernels::cuda
