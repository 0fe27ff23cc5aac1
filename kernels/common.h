// What every kernel header shares. Kernels take raw pointers, a small params struct and a
// stream; they know nothing of tensors, so they can be tested and benchmarked alone.
// `Stream` is an opaque cudaStream_t so that CPU-only code never includes CUDA headers.
#pragma once
#include <cstdint>

namespace waffle::kernels {
using Stream = void*;
}  // namespace waffle::kernels
