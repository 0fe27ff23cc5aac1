// CPU spatial mix of a training layer (see kernels/spatial_mix_train.h): the reference, the
// separate kernels in sequence, so its values are those of batch_norm, grid_filter with the
// residual folded in, and autograd's sum of x's two gradients.
#include "kernels/spatial_mix_train.h"

#include "kernels/elementwise.h"
#include "kernels/norm.h"

namespace waffle::kernels::cpu {

template <class T>
void spatial_mix_train_fwd(const T* x, const int32_t* idx, const ScatterPlanView& plan, const T* weight,
                           const SpatialMixTrainParams<T>& p, const GridCells& cells, const GridFilterShape& s,
                           T* grid, T* hidden, T* y, T* save_mean, T* save_invstd, T* scratch) {
  T* r = scratch;  // the normalized tokens
  batch_norm_fwd<T>(x, p.bn_weight, p.bn_bias, p.running_mean, p.running_var, r, save_mean, save_invstd,
                    batch_norm_training(s.B, s.C, s.N, p.momentum, p.eps));
  grid_filter_fwd<T>(r, idx, plan, weight, p.w1, p.b1, p.w2, p.b2, cells, s, grid, hidden, y,
                     GridFilterResidual<T>{x, p.scale, p.keep});
}

template <class T>
void spatial_mix_train_bwd(const T* g, const T* x, const int32_t* idx, const ScatterPlanView& plan, const T* weight,
                           const SpatialMixTrainParams<T>& p, const GridCells& cells, const GridFilterShape& s,
                           const T* grid, const T* save_mean, const T* save_invstd, const SpatialMixTrainGrads<T>& d,
                           T* scratch) {
  T* dr = scratch;  // the gradient of the normalized tokens
  const GridFilterResidual<T> res{nullptr, p.scale, p.keep, p.b2, d.dscale};
  grid_filter_bwd<T>(g, idx, plan, weight, p.w1, p.w2, cells, s, grid, nullptr, dr, d.dw1, d.db1, d.dw2, d.db2, res,
                     p.b1);
  batch_norm_bwd<T>(x, dr, p.bn_weight, save_mean, save_invstd, d.dx, d.dbn_weight, d.dbn_bias,
                    batch_norm_training(s.B, s.C, s.N, p.momentum, p.eps));
  if (d.dx) binary_fwd<T>(BinaryOp::Add, d.dx, g, d.dx, s.B * s.C * s.N);  // the residual's path (autograd's add)
}

#define WAFFLE_INSTANTIATE(T)                                                                                      \
  template void spatial_mix_train_fwd<T>(const T*, const int32_t*, const ScatterPlanView&, const T*,               \
                                         const SpatialMixTrainParams<T>&, const GridCells&, const GridFilterShape&, \
                                         T*, T*, T*, T*, T*, T*);                                                  \
  template void spatial_mix_train_bwd<T>(const T*, const T*, const int32_t*, const ScatterPlanView&, const T*,     \
                                         const SpatialMixTrainParams<T>&, const GridCells&, const GridFilterShape&, \
                                         const T*, const T*, const T*, const SpatialMixTrainGrads<T>&, T*);
WAFFLE_INSTANTIATE(float)
WAFFLE_INSTANTIATE(double)

}  // namespace waffle::kernels::cpu
