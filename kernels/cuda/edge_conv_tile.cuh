// The strict edge_conv_max tile (fused.cu): a block's 128 columns = 128 / K points x K
// neighbours, the C channel differences of its columns, the hidden value of one (f, column), and
// the max over each point's K columns of staged output rows.
#pragma once
#include "kernels/fused.h"
#include "kernels/max_rule.h"

namespace waffle::kernels::cuda::edge_tile {

constexpr int kCols = 128, kMaxC = 8;

// rel[c][j] = x[c, nbr of column j] - x[c, its point], 0 for columns past the last point. A bad
// neighbour index is recorded in *bad and read as the point itself (the op throws afterwards).
template <int kThreads>
__device__ inline void load_differences(float (&rel)[kMaxC][kCols], const float* __restrict__ x,
                                        const int32_t* __restrict__ nbr, const EdgeConvShape& s, int64_t b,
                                        int64_t n0, int cols, uint64_t* bad) {
  const int64_t N = s.N, K = s.K;
  const float* xb = x + b * s.C * N;
  const int32_t* nb = nbr + (b * N + n0) * K;
  for (int j = threadIdx.x; j < kCols; j += kThreads) {
    const bool valid = j < cols;
    const int64_t n = valid ? n0 + j / K : 0;
    int64_t m = valid ? nb[j] : 0;
    if (m < 0 || m >= N) {
      if (bad) atomicMin(reinterpret_cast<unsigned long long*>(bad), (unsigned long long)((b * N + n0) * K + j));
      m = n;
    }
    for (int c = 0; c < s.C; ++c) rel[c][j] = valid ? xb[c * N + m] - xb[c * N + n] : 0.f;
  }
}

// relu(b1[f] + sum_c w1[f, c] rel[c][j]), in channel order.
__device__ inline float hidden(const float* __restrict__ w1, const float* __restrict__ b1,
                               const float (&rel)[kMaxC][kCols], int64_t f, int j, int64_t C) {
  float z = 0.f;
  for (int c = 0; c < C; ++c) z += __ldg(w1 + f * C + c) * rel[c][j];
  return fmaxf(z + __ldg(b1 + f), 0.f);
}

// Rows [row0, row0 + rows) of the output, staged as ys[r * ld + column]: y[b, g, n0 + p] = the
// max over point p's K columns (max_k's rule).
template <int kThreads>
__device__ inline void store_max(const float* ys, int ld, int rows, int64_t row0, const EdgeConvShape& s,
                                 int64_t b, int64_t n0, int points, int tile_points, float* __restrict__ y) {
  for (int e = threadIdx.x; e < rows * tile_points; e += kThreads) {
    const int lr = e / tile_points, p = e % tile_points;
    const int64_t g = row0 + lr;
    if (p >= points || g >= s.G) continue;
    const float* r = ys + lr * ld + p * s.K;
    float best = r[0];
    for (int k = 1; k < s.K; ++k)
      if (max_beats(r[k], best)) best = r[k];
    y[(b * s.G + g) * s.N + n0 + p] = best;
  }
}

}  // namespace waffle::kernels::cuda::edge_tile
