// Copies, casts and fills: the data movement behind contiguous(), transpose, narrow, concat,
// dtype casts and Tensor::fill_. Element types are handled by size (1, 2, 4 or 8 bytes) for
// copies; casts convert between f32, f64, f16 and bf16.
// cpu: OpenMP over output elements. cuda: one thread per output element, grid-stride.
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

namespace cpu {
void strided_copy(const void* src, void* dst, const StridedCopyParams& p);
void cast(const void* src, CastType from, void* dst, CastType to, int64_t n);
void fill(void* dst, size_t elem_size, const void* value, int64_t n);
}  // namespace cpu

namespace cuda {
void strided_copy(const void* src, void* dst, const StridedCopyParams& p, Stream s);
void cast(const void* src, CastType from, void* dst, CastType to, int64_t n, Stream s);
void fill(void* dst, size_t elem_size, const void* value, int64_t n, Stream s);
}  // namespace cuda

}  // namespace waffle::kernels
