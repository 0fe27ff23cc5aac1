// A scan's pre-processing after the voxel choice (SPEC 2.3-2.4), on CUDA: the non-finite check,
// the field-of-view crop of the voxel heads, and the kept points' rows, features and projection
// cells, so that a scan goes to the GPU once, as it was read, and only its labels come back.
// The arithmetic is the host's (model/preprocess.cpp) operation for operation, without fused
// multiply-adds: crop, features and plane cells are bit for bit the host's; the range image's
// yaw and pitch are computed in double and rounded (the host's atan2f / asinf are libm's), so a
// point lying within a rounding of a range cell's edge may fall in the next cell.
//   pts [n, stride] floats (x, y, z, intensity first); heads / kept int32 point indices;
//   xyz [N, 3]; features [5, N] (intensity, x, y, z, range); cells [P, N].
#pragma once
#include <cstdint>

#include "kernels/common.h"

namespace waffle::kernels {

// One projection's cell rule (SPEC 2.4) with its constants computed once (model::projection_rule
// fills it; the host and the GPU evaluate it).
struct ProjectionRule {
  bool plane = true;
  // Plane: the two axes kept, the grid and the cell sizes (double, as the authors' numpy).
  int a0 = 0, a1 = 1;
  int64_t g0 = 1, g1 = 1;
  double lo0 = 0, lo1 = 0, r0 = 1, r1 = 1;
  // Range image: its size and field of view (radians, float as the authors' code).
  int width = 1, height = 1;
  float fov = 1, adown = 0;
};

// The crop box with the host's margin already applied: strictly inside (lo, hi) on every axis.
struct CropBox {
  double lo[3], hi[3];
};

constexpr int kMaxProjections = 8;

}  // namespace waffle::kernels

namespace waffle::kernels::cuda {

// Index of the first row with a NaN or Inf among its first 4 values, or n. Synchronizes.
int64_t first_nonfinite(const float* pts, int64_t n, int64_t stride, Stream st);

struct CropResult {
  int64_t kept = 0;  // heads inside the box
  float box[6];      // the kept points' exact bounds (lo x, y, z, hi x, y, z) when kept > 0
};

// The heads [nv] whose point lies inside the box, in their order -> kept [nv] (the first
// `kept` entries), and those points' bounds. Synchronizes (one small readback).
CropResult crop_heads(const float* pts, int64_t stride, const int32_t* heads, int64_t nv, const CropBox& box,
                      int32_t* kept, Stream st);

// For the N kept points: their xyz rows, features and cells under `rules` [P <= kMaxProjections].
void kept_rows(const float* pts, int64_t stride, const int32_t* kept, int64_t N, const ProjectionRule* rules, int P,
               float* xyz, float* features, int32_t* cells, Stream st);

// x, y, z of every row -> xyz [n, 3] (the up-sampling search's queries).
void rows_xyz(const float* pts, int64_t n, int64_t stride, float* xyz, Stream st);

}  // namespace waffle::kernels::cuda
