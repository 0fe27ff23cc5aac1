// The spatial mix of a training layer in one op (SPEC section 3), BatchNorm with the batch's
// statistics:  y = x + keep[b] scale (grid_filter(bn(x))), grid_filter as kernels/grid_filter.h.
//   x, y [B, C, N]; bn_weight / bn_bias / scale [C]; keep [B] (null: all 1); save_mean /
//   save_invstd [C] the batch statistics; running_mean / running_var (null: not kept) updated as
//   kernels/norm.h's batch norm does. grid [C, n_occ] is kept for backward; hidden [C, n_need]
//   is the forward's only (backward makes it again from grid: one pass of taps, where keeping it
//   would hold more than x does on the large planes).
// Backward writes dx through both paths (the residual's and the norm's) and every gradient
// that is non-null.
// cpu: batch_norm, grid_filter with the folded residual and their backwards in sequence (bit for
//   bit the separate ops), with scratch of B*C*N elements for the normalized tokens and their
//   gradient.
// cuda: the cell sums normalize the tokens as they read them (r never formed); backward forms
//   the norm's input gradient dr = weight gcell[pos] on the fly in two passes over the points,
//   one for BatchNorm's sums and one for dx = g + k (dr - a - (x - mean) q), so neither dr,
//   BatchNorm's dx nor their sum is ever stored.
#pragma once
#include <cstdint>

#include "kernels/grid_filter.h"

namespace waffle::kernels {

template <class T>
struct SpatialMixTrainParams {
  const T *bn_weight = nullptr, *bn_bias = nullptr, *w1 = nullptr, *b1 = nullptr, *w2 = nullptr, *b2 = nullptr,
          *scale = nullptr;
  T *running_mean = nullptr, *running_var = nullptr;
  const T* keep = nullptr;  // [B] (device memory on CUDA) or null
  double momentum = 0.1, eps = 1e-5;
};

template <class T>
struct SpatialMixTrainGrads {
  T *dx = nullptr, *dbn_weight = nullptr, *dbn_bias = nullptr, *dw1 = nullptr, *db1 = nullptr, *dw2 = nullptr,
    *db2 = nullptr, *dscale = nullptr;
};

namespace cpu {
template <class T>
void spatial_mix_train_fwd(const T* x, const int32_t* idx, const ScatterPlanView& plan, const T* weight,
                           const SpatialMixTrainParams<T>& p, const GridCells& cells, const GridFilterShape& s,
                           T* grid, T* hidden, T* y, T* save_mean, T* save_invstd, T* scratch);
template <class T>
void spatial_mix_train_bwd(const T* g, const T* x, const int32_t* idx, const ScatterPlanView& plan, const T* weight,
                           const SpatialMixTrainParams<T>& p, const GridCells& cells, const GridFilterShape& s,
                           const T* grid, const T* save_mean, const T* save_invstd, const SpatialMixTrainGrads<T>& d,
                           T* scratch);
}  // namespace cpu

namespace cuda {
// scratch: grid_filter_scratch_floats(s, cells) floats, as grid_filter's (backward: plus
// C * n_need for the hidden layer).
void spatial_mix_train_fwd(const float* x, const int32_t* idx, const ScatterPlanView& plan, const float* weight,
                           const SpatialMixTrainParams<float>& p, const GridCells& cells, const GridFilterShape& s,
                           float* grid, float* hidden, float* y, float* save_mean, float* save_invstd, float* scratch,
                           Stream st);
void spatial_mix_train_bwd(const float* g, const float* x, const int32_t* idx, const ScatterPlanView& plan,
                           const float* weight, const SpatialMixTrainParams<float>& p, const GridCells& cells,
                           const GridFilterShape& s, const float* grid, const float* save_mean,
                           const float* save_invstd, const SpatialMixTrainGrads<float>& d, float* scratch, Stream st);
}  // namespace cuda

}  // namespace waffle::kernels
