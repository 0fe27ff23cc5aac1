// CUDA copies, casts and fills (see kernels/copy.h): one thread per element, grid-stride.
#include <cuda_bf16.h>
#include <cuda_fp16.h>

#include "kernels/copy.h"
#include "kernels/cuda/check.cuh"

namespace waffle::kernels::cuda {
namespace {

template <class E>
__global__ void strided_copy_kernel(const E* src, E* dst, StridedCopyParams p, int64_t n) {
  for (int64_t i = blockIdx.x * (int64_t)blockDim.x + threadIdx.x; i < n;
       i += (int64_t)gridDim.x * blockDim.x) {
    int64_t rem = i, so = 0, dso = 0;
    for (int d = p.ndim - 1; d >= 0; --d) {
      int64_t idx = rem % p.shape[d];
      rem /= p.shape[d];
      so += idx * p.src_strides[d];
      dso += idx * p.dst_strides[d];
    }
    dst[dso] = src[so];
  }
}

__device__ float load(const void* src, CastType t, int64_t i) {
  switch (t) {
    case CastType::F32: return static_cast<const float*>(src)[i];
    case CastType::F64: return static_cast<float>(static_cast<const double*>(src)[i]);
    case CastType::F16: return __half2float(static_cast<const __half*>(src)[i]);
    case CastType::BF16: return __bfloat162float(static_cast<const __nv_bfloat16*>(src)[i]);
  }
  return 0.f;
}

__global__ void cast_kernel(const void* src, CastType from, void* dst, CastType to, int64_t n) {
  for (int64_t i = blockIdx.x * (int64_t)blockDim.x + threadIdx.x; i < n;
       i += (int64_t)gridDim.x * blockDim.x) {
    if (from == CastType::F64 && to == CastType::F64) {
      static_cast<double*>(dst)[i] = static_cast<const double*>(src)[i];
      continue;
    }
    if (to == CastType::F64) {
      static_cast<double*>(dst)[i] = from == CastType::F64 ? static_cast<const double*>(src)[i]
                                                           : static_cast<double>(load(src, from, i));
      continue;
    }
    float v = load(src, from, i);
    switch (to) {
      case CastType::F32: static_cast<float*>(dst)[i] = v; break;
      case CastType::F16: static_cast<__half*>(dst)[i] = __float2half_rn(v); break;
      case CastType::BF16: static_cast<__nv_bfloat16*>(dst)[i] = __float2bfloat16_rn(v); break;
      default: break;
    }
  }
}

template <class E>
__global__ void fill_kernel(E* dst, E value, int64_t n) {
  for (int64_t i = blockIdx.x * (int64_t)blockDim.x + threadIdx.x; i < n;
       i += (int64_t)gridDim.x * blockDim.x)
    dst[i] = value;
}

template <class E>
void launch_copy(const void* src, void* dst, const StridedCopyParams& p, Stream s) {
  int64_t n = 1;
  for (int d = 0; d < p.ndim; ++d) n *= p.shape[d];
  if (n == 0) return;
  strided_copy_kernel<<<grid_for(n, 256), 256, 0, as_cuda(s)>>>(static_cast<const E*>(src),
                                                                static_cast<E*>(dst), p, n);
  WAFFLE_CUDA_LAUNCH_CHECK("strided_copy");
}

template <class E>
void launch_fill(void* dst, const void* value, int64_t n, Stream s) {
  E v;
  memcpy(&v, value, sizeof(E));
  fill_kernel<<<grid_for(n, 256), 256, 0, as_cuda(s)>>>(static_cast<E*>(dst), v, n);
  WAFFLE_CUDA_LAUNCH_CHECK("fill");
}

}  // namespace

void strided_copy(const void* src, void* dst, const StridedCopyParams& p, Stream s) {
  switch (p.elem_size) {
    case 1: launch_copy<uint8_t>(src, dst, p, s); break;
    case 2: launch_copy<uint16_t>(src, dst, p, s); break;
    case 4: launch_copy<uint32_t>(src, dst, p, s); break;
    default: launch_copy<unsigned long long>(src, dst, p, s); break;
  }
}

void cast(const void* src, CastType from, void* dst, CastType to, int64_t n, Stream s) {
  if (n == 0) return;
  cast_kernel<<<grid_for(n, 256), 256, 0, as_cuda(s)>>>(src, from, dst, to, n);
  WAFFLE_CUDA_LAUNCH_CHECK("cast");
}

void fill(void* dst, size_t elem_size, const void* value, int64_t n, Stream s) {
  if (n == 0) return;
  switch (elem_size) {
    case 1: launch_fill<uint8_t>(dst, value, n, s); break;
    case 2: launch_fill<uint16_t>(dst, value, n, s); break;
    case 4: launch_fill<uint32_t>(dst, value, n, s); break;
    default: launch_fill<unsigned long long>(dst, value, n, s); break;
  }
}

}  // namespace waffle::kernels::cuda
