// The spatial mix's grid branch for training, on the cells it touches only:
//   y = gather(dw2(relu(dw1(scatter_add(x, plan, weight)))), plan)
// with dw the depth-wise 3x3 convolution (zero padding 1, bias). The BatchNorm before it is on
// the points, so nothing needs the grid's empty cells: the scattered grid is non-zero only at
// occupied cells, the gather reads dw2 only there, and dw2 reads the hidden layer only at the
// in-plane cells next to an occupied one ("needed" cells). Forward and backward run over those
// two lists, not over the B x C x H x W grids (13 % of the XY plane is occupied on scan
// 00/000000, less in a training crop), and keep the grid and the hidden layer compact.
// The sums are the dense ops' (kernels/cpu/conv_dw.cpp, index.cpp) in the same order, absent
// cells adding nothing: scatter and weight sums in double, the taps by rows.
//   x, y, g [B, C, N]; weight [B, N] (no gradient); w1, w2 [C, 3, 3]; b1, b2 [C];
//   grid [C, n_occ], hidden [C, n_need]; keys b * H * W + cell, ascending.
// GridFilterResidual (optional): the block's LayerScale, DropPath and residual add folded into
// the gather, y = res + keep[b] (scale[c] filtered) with scaled_residual's roundings (res null:
// no residual; keep null: all 1). Backward then takes the gather's gradient keep[b] scale[c] g
// and writes dscale = scaled_residual's weight gradient (filtered again from hidden and b2), so
// nothing of [B, C, N] is kept between the passes. The CPU forms both as scaled_residual does,
// bit for bit; CUDA sums keep[b] g over each cell's points once and takes dscale over the cells
// (sum_o filtered sum keep g: the same sum regrouped, no pass over [B, C, N]).
#pragma once
#include <cstdint>
#include <vector>

#include "kernels/common.h"
#include "kernels/index.h"

namespace waffle::kernels {

struct GridFilterShape {
  int64_t B = 1, C = 1, N = 1, H = 1, W = 1;
};

// The lists (device pointers for CUDA): occ / need the keys of the occupied / needed cells,
// at_occ / at_need [B * H * W] a key's position in them, or -1.
struct GridCells {
  const int32_t *occ = nullptr, *need = nullptr, *at_occ = nullptr, *at_need = nullptr;
  int64_t n_occ = 0, n_need = 0;
  // CUDA, made once a plan by cuda::grid_tables (the CUDA filter needs them): each
  // needed / occupied cell's 9 neighbours' positions in the other list [n][9], each token's
  // cell's position in occ [B * N], each sorted plan entry's cell's position in occ [B * N].
  const int32_t *need_nb = nullptr, *occ_nb = nullptr, *pos = nullptr, *ent_o = nullptr;
};

template <class T>
struct GridFilterResidual {
  const T *res = nullptr, *scale = nullptr, *keep = nullptr;  // keep: device memory on CUDA
  const T* b2 = nullptr;  // backward: dw2's bias (in scale's gradient)
  T* dscale = nullptr;    // backward: scale's gradient, [C]
  bool on() const { return scale != nullptr; }
};

namespace cpu {
// From a plan's offsets [B * H * W + 1]; at_occ and at_need are sized B * H * W.
void grid_cells(const int32_t* offsets, int64_t B, int64_t H, int64_t W, std::vector<int32_t>& occ,
                std::vector<int32_t>& need, std::vector<int32_t>& at_occ, std::vector<int32_t>& at_need);
// idx [B, N]: each point's cell (the plan's). grid and hidden are kept for the backward.
template <class T>
void grid_filter_fwd(const T* x, const int32_t* idx, const ScatterPlanView& plan, const T* weight, const T* w1,
                     const T* b1, const T* w2, const T* b2, const GridCells& cells, const GridFilterShape& s,
                     T* grid, T* hidden, T* y, const GridFilterResidual<T>& out = {});
// Any of gx, gw1, gb1, gw2, gb2 may be null (not wanted). hidden null: each channel's hidden row
// is made again from grid with w1 and b1, bit for bit the forward's (a backward that kept none).
template <class T>
void grid_filter_bwd(const T* g, const int32_t* idx, const ScatterPlanView& plan, const T* weight, const T* w1,
                     const T* w2, const GridCells& cells, const GridFilterShape& s, const T* grid, const T* hidden,
                     T* gx, T* gw1, T* gb1, T* gw2, T* gb2, const GridFilterResidual<T>& out = {},
                     const T* b1 = nullptr);
}  // namespace cpu

namespace cuda {
// Device lists into at_occ / at_need [B * H * W] and occ / need [B * H * W] (the first n_occ /
// n_need entries used); returns the counts. Synchronizes (one small readback).
GridCells grid_cells(const int32_t* offsets, int64_t B, int64_t H, int64_t W, int32_t* occ, int32_t* need,
                     int32_t* at_occ, int32_t* at_need, Stream st);
// Fills cells' tables into `tables` (grid_tables_ints(cells, B, N) int32) from the plan's idx
// [B, N] (each token's cell) and the plan itself.
int64_t grid_tables_ints(const GridCells& cells, int64_t B, int64_t N);
void grid_tables(GridCells& cells, const int32_t* idx, const ScatterPlanView& plan, int64_t B, int64_t N, int64_t H,
                 int64_t W, int32_t* tables, Stream st);
// scratch: grid_filter_scratch_floats(s, cells) floats.
int64_t grid_filter_scratch_floats(const GridFilterShape& s, const GridCells& cells);
void grid_filter_fwd(const float* x, const int32_t* idx, const ScatterPlanView& plan, const float* weight,
                     const float* w1, const float* b1, const float* w2, const float* b2, const GridCells& cells,
                     const GridFilterShape& s, float* grid, float* hidden, float* y, float* scratch, Stream st,
                     const GridFilterResidual<float>& out = {});
void grid_filter_bwd(const float* g, const int32_t* idx, const ScatterPlanView& plan, const float* weight,
                     const float* w1, const float* w2, const GridCells& cells, const GridFilterShape& s,
                     const float* grid, const float* hidden, float* gx, float* gw1, float* gb1, float* gw2,
                     float* gb2, float* scratch, Stream st, const GridFilterResidual<float>& out = {});
}  // namespace cuda

}  // namespace waffle::kernels
