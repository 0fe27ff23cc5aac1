// Voxel down-sampling on CUDA: the choice model::voxelize makes on the host (SPEC 2.2), the
// first point of every voxel in input order, voxels in (qx, qy, qz) order, where
// q = int((p - min) / voxel) in float32 like the authors' numpy code.
//   keys q packed in 63 bits (21 per axis), cub's stable radix sort of (key, point), the head
//   of every run of equal keys kept (cub::DeviceSelect). Integer keys and a stable sort: the
//   result is the host's, bit for bit, and the same on every run.
#pragma once
#include <cstdint>

#include "kernels/common.h"

namespace waffle::kernels::cuda {

// pts: device [n, stride] floats (x, y, z first), finite; out: device int32 [n]. Returns the
// number of kept points (their indices are out[0, count)), or -1 when some q needs more than
// 21 bits (a scan over 2^21 voxels wide: the caller uses the host's general sort). Synchronizes.
int64_t voxelize(const float* pts, int64_t n, int64_t stride, float voxel, int32_t* out, Stream st);

}  // namespace waffle::kernels::cuda
