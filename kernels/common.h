// What every kernel header shares. Kernels take raw pointers, a small params struct and a
// stream; they know nothing of tensors, so they can be tested and benchmarked alone.
// `Stream` is an opaque cudaStream_t so that CPU-only code never includes CUDA headers.
#pragma once
#include <cstdint>

// Functions shared by host and device code (headers compiled by both g++ and nvcc).
#if defined(__CUDACC__)
#define WAFFLE_HD __host__ __device__
#else
#define WAFFLE_HD
#endif
// Loops over a register array in those headers: unrolled so its indices are fixed (no local
// memory on the device); g++ unrolls them by itself where it pays (and warns at the pragma).
#if defined(__CUDA_ARCH__)
#define WAFFLE_UNROLL _Pragma("unroll")
#else
#define WAFFLE_UNROLL
#endif

namespace waffle::kernels {
using Stream = void*;
}  // namespace waffle::kernels
