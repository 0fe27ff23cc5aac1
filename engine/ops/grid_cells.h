// What grid_filter and spatial_mix_train share (engine/ops/grid_filter_ops.cpp): a plan's
// occupied and needed cells, kept in the plan's cache, the checks of the filter's arguments,
// and the compact per-cell buffers the backward keeps.
#pragma once
#include <memory>

#include "engine/ops.h"
#include "kernels/grid_filter.h"

namespace waffle::ops {

// The plan's occupied and needed cells, as tensors on the plan's device (kept by the backward);
// on CUDA also their neighbour tables and the tokens' cell positions (view's table pointers).
struct GridCellLists {
  Tensor occ, need, at_occ, at_need, tables;
  kernels::GridCells view;
};

namespace detail {
// Made once a plan (a plan's cells belong to one grid; W tells two grids of the same size apart).
std::shared_ptr<const GridCellLists> cell_lists(const ScatterPlan& plan, int64_t B, int64_t H, int64_t W);
// Checks x [B, C, N], the plan over H x W cells and the filter's weights; returns the shape.
kernels::GridFilterShape check_filter_args(const char* op, const Tensor& x, const ScatterPlan& plan,
                                           const Tensor& weight, const Tensor& w1, const Tensor& b1,
                                           const Tensor& w2, const Tensor& b2, int64_t H, int64_t W);
// [C, n] values of n cells, in blocks of a size that varies little from scan to scan (n rounded
// up to a 16th of the grid), so later scans reuse them (engine/storage.cpp's host cache).
Tensor compact_cells(const Tensor& like, const kernels::GridFilterShape& s, int64_t n);
}  // namespace detail

}  // namespace waffle::ops
