// Copies, casts and fills: the data movement behind contiguous(), transpose, narrow, concat,
// dtype casts and Tensor::fill_. Element types are handled by size (1, 2, 4 or 8 bytes) for
// copies; casts convert between f32, f64, f16 and bf16.
// cpu: OpenMP over output elements. cuda: one thread per output element, grid-stride, or
// tiles for plane turns (as_plane_turn).
#pragma once
#include <cstddef>
#include <cstdint>

#include "kernels/common.h"

namespace waffle::kernels {

constexpr int kMaxDims = 8;
// dst[i] (contiguous, in row-major order of `shape`) = src[sum_d idx_d * src_strides[d]],
// or into a strided destination when dst_strides is given. Strides are in elements.
struct StridedCopyParams {
  int ndim = 0;
  int64_t shape[kMaxDims] = {};
  int64_t src_strides[kMaxDims] = {};
  int64_t dst_strides[kMaxDims] = {};
  size_t elem_size = 4;
};

enum class CastType { F32, F64, F16, BF16 };

// A copy that turns planes: dst contiguous [B, R, C], dst[b][r][c] = src[b * sb + r + c * sc]
// (the transposed view of a [B, C, R] tensor made contiguous, any batch stride).
struct TurnShape {
  int64_t B = 1, R = 1, C = 1, sb = 0, sc = 0;
};
// Whether p is such a turn (its size-1 dims dropped and runs of dims that stay in order in
// both src and dst merged), and which. Host only.
inline bool as_plane_turn(const StridedCopyParams& p, TurnShape& t) {
  int64_t shape[kMaxDims], ss[kMaxDims], ds[kMaxDims];
  int n = 0;
  for (int d = 0; d < p.ndim; ++d) {
    if (p.shape[d] == 1) continue;
    if (n > 0 && ss[n - 1] == p.src_strides[d] * p.shape[d] && ds[n - 1] == p.dst_strides[d] * p.shape[d]) {
      shape[n - 1] *= p.shape[d], ss[n - 1] = p.src_strides[d], ds[n - 1] = p.dst_strides[d];
      continue;
    }
    shape[n] = p.shape[d], ss[n] = p.src_strides[d], ds[n] = p.dst_strides[d];
    ++n;
  }
  if (n < 2 || n > 3) return false;
  for (int64_t d = n - 1, want = 1; d >= 0; want *= shape[d], --d)  // dst contiguous
    if (ds[d] != want) return false;
  const int r = n - 2;
  if (ss[r] != 1) return false;
  t.B = n == 3 ? shape[0] : 1;
  t.sb = n == 3 ? ss[0] : 0;
  t.R = shape[r], t.C = shape[r + 1], t.sc = ss[r + 1];
  return true;
}

namespace cpu {
void strided_copy(const void* src, void* dst, const StridedCopyParams& p);
void cast(const void* src, CastType from, void* dst, CastType to, int64_t n);
void fill(void* dst, size_t elem_size, const void* value, int64_t n);
}  // namespace cpu

namespace cuda {
void strided_copy(const void* src, void* dst, const StridedCopyParams& p, Stream s);
void cast(const void* src, CastType from, void* dst, CastType to, int64_t n, Stream s);
// A cast of a strided source into a contiguous dst in one pass where p is a plane turn
// (as_plane_turn) between f32 and f16 / bf16; false (nothing done) otherwise.
bool cast_turn(const void* src, CastType from, void* dst, CastType to, const StridedCopyParams& p, Stream s);
void fill(void* dst, size_t elem_size, const void* value, int64_t n, Stream s);
}  // namespace cuda

}  // namespace waffle::kernels
