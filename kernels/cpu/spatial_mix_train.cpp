// CPU spatial mix of a training layer (see kernels/spatial_mix_train.h): the reference, the
// separate kernels in sequence, so its values are those of batch_norm, grid_filter with the
// residual folded in, and autograd's sum of x's two gradients.
#include "kernels/spatial_mix_train.h"

#include "kernels/norm.h"

namespace waffle::kernels::cpu {
namespace {

BatchNormParams bn_params(const GridFilterShape& s, double momentum, double eps) {
  BatchNormParams p;
  p.B = s.B, p.C = s.C, p.S = s.N, p.training = true, p.momentum = momentum, p.eps = eps;
  return p;
}

}  // namespace

int64_t spatial_mix_train_scratch(const GridFilterShape& s, const GridCells& cells) {
  return s.B * s.C * s.N + s.C * cells.n_need;
}

template <class T>
void spatial_mix_train_fwd(const T* x, const int32_t* idx, const ScatterPlanView& plan, const T* weight,
                           const SpatialMixTrainParams<T>& p, const GridCells& cells, const GridFilterShape& s,
                           T* grid, T* hidden, T* y, T* save_mean, T* save_invstd, T* scratch) {
  T* r = scratch;  // the normalized tokens
  batch_norm_fwd<T>(x, p.bn_weight, p.bn_bias, p.running_mean, p.running_var, r, save_mean, save_invstd,
                    bn_params(s, p.momentum, p.eps));
  grid_filter_fwd<T>(r, idx, plan, weight, p.w1, p.b1, p.w2, p.b2, cells, s, grid, hidden, y,
                     GridFilterResidual<T>{x, p.scale, p.keep});
}

template <class T>
void spatial_mix_train_bwd(const T* g, const T* x, const int32_t* idx, const ScatterPlanView& plan, const T* weight,
                           const SpatialMixTrainParams<T>& p, const GridCells& cells, const GridFilterShape& s,
                           const T* grid, const T* save_mean, const T* save_invstd, const SpatialMixTrainGrads<T>& d,
                           T* scratch) {
  T *dr = scratch, *hidden = scratch + s.B * s.C * s.N;  // the normalized tokens' gradient; the hidden layer
  grid_filter_hidden<T>(grid, p.w1, p.b1, cells, s, hidden);
  GridFilterResidual<T> res{nullptr, p.scale, p.keep, p.b2, d.dscale};
  grid_filter_bwd<T>(g, idx, plan, weight, p.w1, p.w2, cells, s, grid, hidden, dr, d.dw1, d.db1, d.dw2, d.db2, res);
  batch_norm_bwd<T>(x, dr, p.bn_weight, save_mean, save_invstd, d.dx, d.dbn_weight, d.dbn_bias,
                    bn_params(s, p.momentum, p.eps));
  if (!d.dx) return;
  const int64_t n = s.B * s.C * s.N;
#pragma omp parallel for if (n > 32768)
  for (int64_t i = 0; i < n; ++i) d.dx[i] = d.dx[i] + g[i];  // the residual's path (autograd's add)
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
