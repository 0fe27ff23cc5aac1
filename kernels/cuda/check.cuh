// CUDA error checks shared by every .cu file: each runtime call and launch is checked and a
// failure becomes a waffle::Error naming the call.
#pragma once
#include <cuda_runtime.h>

#include <cstdint>

#include "engine/error.h"
#include "kernels/common.h"

#define WAFFLE_CUDA_CHECK(call)                                                         \
  do {                                                                                  \
    cudaError_t err_ = (call);                                                          \
    if (err_ != cudaSuccess)                                                            \
      throw ::waffle::Error(::waffle::str(#call, " failed: ", cudaGetErrorString(err_))); \
  } while (0)

// After a <<<...>>> launch: reports bad launch configurations at once (asynchronous faults
// surface at the next synchronizing call, which is checked too).
#define WAFFLE_CUDA_LAUNCH_CHECK(name)                                                   \
  do {                                                                                   \
    cudaError_t err_ = cudaGetLastError();                                               \
    if (err_ != cudaSuccess)                                                             \
      throw ::waffle::Error(::waffle::str("CUDA kernel ", name, " failed to launch: ",    \
                                          cudaGetErrorString(err_)));                    \
  } while (0)

namespace waffle::kernels::cuda {
inline cudaStream_t as_cuda(Stream s) { return static_cast<cudaStream_t>(s); }
// Enough blocks of `threads` to cover n elements, capped (grid-stride loops cover the rest).
inline unsigned grid_for(int64_t n, int threads, int64_t cap = 65535LL * 8) {
  int64_t g = (n + threads - 1) / threads;
  if (g < 1) g = 1;
  return static_cast<unsigned>(g < cap ? g : cap);
}
// Whether a pointer allows 16-byte vector accesses (float4, 8 halves).
inline bool aligned16(const void* p) { return reinterpret_cast<uintptr_t>(p) % 16 == 0; }
// An attribute of the current device, asked once per process and attribute, like the memory
// pool (kernels/cuda/device.cu): one device.
template <cudaDeviceAttr kAttr>
int device_attribute() {
  static const int value = [] {
    int dev = 0, v = 0;
    WAFFLE_CUDA_CHECK(cudaGetDevice(&dev));
    WAFFLE_CUDA_CHECK(cudaDeviceGetAttribute(&v, kAttr, dev));
    return v;
  }();
  return value;
}
// The compute capability major (8 and up: TF32 tensor cores).
inline int device_major() { return device_attribute<cudaDevAttrComputeCapabilityMajor>(); }
}  // namespace waffle::kernels::cuda
