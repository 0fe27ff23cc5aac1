// Ampere-style asynchronous copies from global into shared memory (cp.async), shared by the
// kernels that stage tiles with them (sm_80 and up).
#pragma once

namespace waffle::kernels::cuda {

#if defined(__CUDA_ARCH__) && __CUDA_ARCH__ >= 800
// 16 bytes of which the first `bytes` (0 or 16, or a multiple of 4) come from src, the rest zero;
// src must be a readable address even when bytes is 0. Bypasses L1 (.cg).
__device__ __forceinline__ void cp_async16(void* dst, const void* src, int bytes) {
  asm volatile("cp.async.cg.shared.global [%0], [%1], 16, %2;\n" ::"r"(
                   static_cast<unsigned>(__cvta_generic_to_shared(dst))),
               "l"(__cvta_generic_to_global(src)), "r"(bytes)
               : "memory");
}
__device__ __forceinline__ void cp_commit() { asm volatile("cp.async.commit_group;\n" ::: "memory"); }
// Until at most kPending of this thread's committed groups are still in flight.
template <int kPending>
__device__ __forceinline__ void cp_wait() {
  asm volatile("cp.async.wait_group %0;\n" ::"n"(kPending) : "memory");
}
#endif

}  // namespace waffle::kernels::cuda
