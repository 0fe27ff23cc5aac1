// CUDA spatial mix (see kernels/fused.h): three bandwidth-bound passes instead of the unfused
// ops' seven (affine, scatter, conv, relu, conv, gather, add).
//   1. scatter_affine: the per-cell weighted sum of x * scale + shift, in plan order;
//   2. conv_dw3x3_pair: both depth-wise convolutions and the ReLU, the hidden layer in shared memory;
//   3. gather_add: each point's filtered cell plus its own x.
// Every output element is summed by one thread in a fixed order: bitwise reproducible.
#include "kernels/conv_dw.h"
#include "kernels/fused.h"
#include "kernels/index.h"

namespace waffle::kernels::cuda {

void spatial_mix_fwd(const float* x, const int32_t* idx, const ScatterPlanView& plan, const float* weight,
                     const float* scale, const float* shift, const float* w1, const float* b1, const float* w2,
                     const float* b2, float* y, float* grid, float* filtered, const SpatialMixShape& s,
                     Stream st) {
  scatter_affine_fwd(x, plan, weight, scale, shift, grid, s.C, st);
  conv_dw3x3_pair_fwd(grid, w1, b1, w2, b2, filtered, ConvDwShape{s.B, s.C, s.H, s.W}, st);
  gather_add_fwd(filtered, idx, nullptr, x, y, GatherShape{s.B, s.C, s.H * s.W, s.N}, nullptr, st);
}

}  // namespace waffle::kernels::cuda
