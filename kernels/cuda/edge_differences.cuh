// The fp16 embedding kernels' neighbour differences (edge_conv_fused.cu, edge_conv_wgmma.cu).
#pragma once
#include <cstdint>

namespace waffle::kernels::cuda {

// Neighbour k of point n of sample b: x[m] - x[n] over the channels of xb [C, N] (0 past C,
// and all 0 for n >= N, a point past the last). A bad neighbour (m outside [0, N)) is recorded
// in *bad (the smallest position) and read as the point itself: the op throws afterwards.
template <int kK, int kMaxC>
__device__ __forceinline__ void neighbour_differences(const float* __restrict__ xb, const int32_t* __restrict__ nbr,
                                                      int64_t b, int64_t N, int64_t n, int k, int C, uint64_t* bad,
                                                      float (&rel)[kMaxC]) {
#pragma unroll
  for (int c = 0; c < kMaxC; ++c) rel[c] = 0.f;
  if (n >= N) return;
  const int64_t pos = (b * N + n) * kK + k;
  int64_t m = nbr[pos];
  if (m < 0 || m >= N) {
    if (bad) atomicMin(reinterpret_cast<unsigned long long*>(bad), static_cast<unsigned long long>(pos));
    m = n;
  }
#pragma unroll
  for (int c = 0; c < kMaxC; ++c) rel[c] = c < C ? xb[c * N + m] - xb[c * N + n] : 0.f;
}

}  // namespace waffle::kernels::cuda
