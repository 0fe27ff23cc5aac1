// CUDA copies, casts and fills (see kernels/copy.h): one thread per element, grid-stride;
// a copy or cast that transposes a plane (the channels-first <-> channels-last turns of the
// network: [B, F, N] -> [B, N, F]) goes through 32 x 32 tiles in shared memory, so both its
// reads and its writes are coalesced (the per-element form ran a 60 MB turn in 154 us on an
// H100, 0.8 TB/s).
#include <cuda_bf16.h>
#include <cuda_fp16.h>

#include <type_traits>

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

// The element conversions of a cast (f64 only by the per-element kernel).
__device__ inline float to_float(float v) { return v; }
__device__ inline float to_float(__half v) { return __half2float(v); }
__device__ inline float to_float(__nv_bfloat16 v) { return __bfloat162float(v); }
template <class E>
__device__ inline E from_float(float v);
template <>
__device__ inline float from_float<float>(float v) { return v; }
template <>
__device__ inline __half from_float<__half>(float v) { return __float2half_rn(v); }
template <>
__device__ inline __nv_bfloat16 from_float<__nv_bfloat16>(float v) { return __float2bfloat16_rn(v); }
template <class In, class Out>
__device__ inline Out convert(In v) {
  if constexpr (std::is_same_v<In, Out>) return v;  // a copy: the bits as they are
  else return from_float<Out>(to_float(v));
}

// The typed cast of four elements a thread in one vector access each side, where n and the
// pointers allow it (the same conversions as cast_kernel's, bit for bit). cast_kernel, with its
// runtime types and 2-byte stores, moved the network's f32 -> f16 tokens (90 MB) in 55 us on
// an H100 (session 18, ncu's clocks).
template <class T>
struct alignas(4 * sizeof(T)) Four {
  T e[4];
};
template <class In, class Out>
__global__ void cast_four_k(const Four<In>* __restrict__ src, Four<Out>* __restrict__ dst, int64_t n4) {
  for (int64_t i = blockIdx.x * (int64_t)blockDim.x + threadIdx.x; i < n4; i += (int64_t)gridDim.x * blockDim.x) {
    const Four<In> v = src[i];
    Four<Out> o;
#pragma unroll
    for (int k = 0; k < 4; ++k) o.e[k] = convert<In, Out>(v.e[k]);
    dst[i] = o;
  }
}
template <class In, class Out>
bool launch_cast_four(const void* src, void* dst, int64_t n, Stream s) {
  if (n % 4 != 0 || reinterpret_cast<uintptr_t>(src) % sizeof(Four<In>) != 0 ||
      reinterpret_cast<uintptr_t>(dst) % sizeof(Four<Out>) != 0)
    return false;
  cast_four_k<In, Out><<<grid_for(n / 4, 256), 256, 0, as_cuda(s)>>>(static_cast<const Four<In>*>(src),
                                                                     static_cast<Four<Out>*>(dst), n / 4);
  WAFFLE_CUDA_LAUNCH_CHECK("cast (four a thread)");
  return true;
}

// A plane turn: dst[b][r][c] (contiguous [B, R, C]) = src[b * sb + r + c * sc]. A block moves
// a 32 x 32 tile: reads along r (stride 1 in src), writes along c (stride 1 in dst).
constexpr int kTile = 32, kTileRows = 8;
template <class In, class Out>
__global__ void transpose_tiles_k(const In* __restrict__ src, Out* __restrict__ dst, TurnShape t) {
  __shared__ In tile[kTile][kTile + 1];  // +1: the column reads hit 32 banks
  const int64_t b = blockIdx.z;
  const int64_t r0 = int64_t(blockIdx.y) * kTile, c0 = int64_t(blockIdx.x) * kTile;
  const In* sp = src + b * t.sb;
  for (int i = threadIdx.y; i < kTile; i += kTileRows) {  // tile[c][r]
    const int64_t r = r0 + threadIdx.x, c = c0 + i;
    if (r < t.R && c < t.C) tile[i][threadIdx.x] = sp[r + c * t.sc];
  }
  __syncthreads();
  Out* dp = dst + b * t.R * t.C;
  for (int i = threadIdx.y; i < kTile; i += kTileRows) {
    const int64_t r = r0 + i, c = c0 + threadIdx.x;
    if (r < t.R && c < t.C) dp[r * t.C + c] = convert<In, Out>(tile[threadIdx.x][i]);
  }
}

// A turn the tile grid can cover (grid y and z stop at 65,535).
bool tiles_fit(const StridedCopyParams& p, TurnShape& t) {
  return as_plane_turn(p, t) && (t.R + kTile - 1) / kTile <= 65535 && t.B <= 65535;
}

template <class In, class Out>
void launch_turn(const void* src, void* dst, const TurnShape& t, Stream s) {
  const dim3 grid(unsigned((t.C + kTile - 1) / kTile), unsigned((t.R + kTile - 1) / kTile), unsigned(t.B));
  transpose_tiles_k<In, Out><<<grid, dim3(kTile, kTileRows), 0, as_cuda(s)>>>(static_cast<const In*>(src),
                                                                          static_cast<Out*>(dst), t);
  WAFFLE_CUDA_LAUNCH_CHECK("transpose_tiles");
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
  TurnShape t;
  if (tiles_fit(p, t)) {
    switch (p.elem_size) {
      case 1: return launch_turn<uint8_t, uint8_t>(src, dst, t, s);
      case 2: return launch_turn<uint16_t, uint16_t>(src, dst, t, s);
      case 4: return launch_turn<uint32_t, uint32_t>(src, dst, t, s);
      default: return launch_turn<unsigned long long, unsigned long long>(src, dst, t, s);
    }
  }
  switch (p.elem_size) {
    case 1: launch_copy<uint8_t>(src, dst, p, s); break;
    case 2: launch_copy<uint16_t>(src, dst, p, s); break;
    case 4: launch_copy<uint32_t>(src, dst, p, s); break;
    default: launch_copy<unsigned long long>(src, dst, p, s); break;
  }
}

void cast(const void* src, CastType from, void* dst, CastType to, int64_t n, Stream s) {
  if (n == 0) return;
  using F = CastType;
  if (from == F::F32 && to == F::F16 && launch_cast_four<float, __half>(src, dst, n, s)) return;
  if (from == F::F16 && to == F::F32 && launch_cast_four<__half, float>(src, dst, n, s)) return;
  if (from == F::F32 && to == F::BF16 && launch_cast_four<float, __nv_bfloat16>(src, dst, n, s)) return;
  if (from == F::BF16 && to == F::F32 && launch_cast_four<__nv_bfloat16, float>(src, dst, n, s)) return;
  cast_kernel<<<grid_for(n, 256), 256, 0, as_cuda(s)>>>(src, from, dst, to, n);
  WAFFLE_CUDA_LAUNCH_CHECK("cast");
}

bool cast_turn(const void* src, CastType from, void* dst, CastType to, const StridedCopyParams& p, Stream s) {
  TurnShape t;
  if (!tiles_fit(p, t)) return false;
  using F = CastType;
  if (from == F::F32 && to == F::F16) launch_turn<float, __half>(src, dst, t, s);
  else if (from == F::F16 && to == F::F32) launch_turn<__half, float>(src, dst, t, s);
  else if (from == F::F32 && to == F::BF16) launch_turn<float, __nv_bfloat16>(src, dst, t, s);
  else if (from == F::BF16 && to == F::F32) launch_turn<__nv_bfloat16, float>(src, dst, t, s);
  else return false;
  return true;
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
