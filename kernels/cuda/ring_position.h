// A position in a ring of kStages buffers guarded by full / empty mbarriers (the wgmma channel
// mixes' weight slices, kernels/cuda/tma.cuh): the buffer and the parity of its current use,
// advanced a slice at a time in 32-bit arithmetic -- after i advances, stage i % kStages and
// parity (i / kStages) % 2 (tests/test_ring_position.cpp). (The kernels first computed those
// from a 64-bit slice index: a division by 6, ~15 dependent instructions a slice on the
// products' issue path, where ncu's warp samples found them; session 22.)
// Plain C++ apart from the qualifiers, so the CPU-only build tests it too.
#pragma once
#include <cstdint>

#if defined(__CUDACC__)
#define WAFFLE_RING_HD __host__ __device__ __forceinline__
#else
#define WAFFLE_RING_HD inline
#endif

namespace waffle::kernels::cuda {

template <int kStages>
struct RingPosition {
  uint32_t stage = 0, parity = 0;
  WAFFLE_RING_HD void advance() {
    if (++stage == kStages) stage = 0, parity ^= 1;
  }
};

}  // namespace waffle::kernels::cuda

#undef WAFFLE_RING_HD
