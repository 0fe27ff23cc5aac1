// Depth-wise 3x3 convolution, stride 1, zero padding 1 (PyTorch Conv2d(C, C, 3, padding=1,
// groups=C)): the spatial mix's grid filter.
// Layout: x, y [B, C, H, W]; w [C, 3, 3] (PyTorch's [C, 1, 3, 3]); bias [C] or null.
//   y[b, c, h, v] = bias[c] + sum_{i,j in 0..2} w[c, i, j] x[b, c, h + i - 1, v + j - 1].
// bwd_input is the same correlation with the kernel rotated by 180 degrees.
// bwd_weight overwrites dw [C, 3, 3] (and dbias [C] if non-null) with the sums over B, H, W.
// cpu: templated on float/double, OpenMP over (b, c) planes (channels for bwd_weight, double
//      accumulators); interior columns run without bounds checks.
// cuda: float. One block of 256 threads per 32x32 output tile of one plane (16x32 for planes
//      at most 16 wide): the tile plus a one-pixel halo is staged in shared memory and each
//      thread computes a column of rows from it. bwd_weight writes per-tile partials of the
//      10 sums (a fixed warp-shuffle tree), then one thread per (channel, tap) adds the
//      tile partials in order in double: deterministic, no atomics.
#pragma once
#include <cstdint>

#include "kernels/common.h"

namespace waffle::kernels {

struct ConvDwShape {
  int64_t B = 1, C = 1, H = 1, W = 1;
};

namespace cpu {
template <class T> void conv_dw3x3_fwd(const T* x, const T* w, const T* bias, T* y, const ConvDwShape& sh);
template <class T> void conv_dw3x3_bwd_input(const T* dy, const T* w, T* dx, const ConvDwShape& sh);
template <class T> void conv_dw3x3_bwd_weight(const T* x, const T* dy, T* dw, T* dbias, const ConvDwShape& sh);
}  // namespace cpu

namespace cuda {
void conv_dw3x3_fwd(const float* x, const float* w, const float* bias, float* y, const ConvDwShape& sh, Stream s);
void conv_dw3x3_bwd_input(const float* dy, const float* w, float* dx, const ConvDwShape& sh, Stream s);
// y = conv_dw3x3(relu(conv_dw3x3(x, w1, b1)), w2, b2) in one pass (the spatial mix's filter,
// inference only): the hidden layer lives in shared memory with the tile and its border.
void conv_dw3x3_pair_fwd(const float* x, const float* w1, const float* b1, const float* w2, const float* b2,
                         float* y, const ConvDwShape& sh, Stream s);
// `workspace`: conv_dw3x3_workspace_doubles(sh) doubles of device memory (tile partials).
int64_t conv_dw3x3_workspace_doubles(const ConvDwShape& sh);
void conv_dw3x3_bwd_weight(const float* x, const float* dy, float* dw, float* dbias, const ConvDwShape& sh,
                           double* workspace, Stream s);
}  // namespace cuda

}  // namespace waffle::kernels
