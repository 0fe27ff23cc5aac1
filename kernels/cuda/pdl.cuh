// Programmatic dependent launch (Hopper; the CUDA programming guide, "Programmatic Dependent
// Launch and Synchronization"): the trunk's kernels, one after another on a stream, each launched
// so that it may start while the kernel before it finishes. A kernel so launched tells the
// runtime at its start that the next may be scheduled (pdl_launch_dependents), runs what reads
// only data made before the chain (the plans, the weights: shared-memory barriers, its tile's
// cells, the first weight slices) and waits (pdl_wait) before it reads or writes anything a
// kernel of the chain reads or writes: there the kernel before it has completed and its writes
// are visible, and so, one wait after another, has every kernel before that. Both are no-ops in
// a kernel launched without it. set_chained_launches (kernels/fused_last.h) switches it.
#pragma once
#include <cuda_runtime.h>

#include <utility>

#include "kernels/cuda/check.cuh"

namespace waffle::kernels::cuda {

__device__ __forceinline__ void pdl_launch_dependents() {
#if defined(__CUDA_ARCH__) && __CUDA_ARCH__ >= 900
  asm volatile("griddepcontrol.launch_dependents;");
#endif
}
__device__ __forceinline__ void pdl_wait() {
#if defined(__CUDA_ARCH__) && __CUDA_ARCH__ >= 900
  asm volatile("griddepcontrol.wait;" ::: "memory");  // ("memory": no load is moved above it)
#endif
}

bool chained_launches();  // the setting (WAFFLE_PDL), off after refused()
// A chained launch the runtime turned away (`err`): said once on stderr, and the setting goes
// off, so that every later launch runs unchained rather than failing.
void chained_launch_refused(cudaError_t err);

// The launch attribute for `cfg`'s next slot when chained_launches(), else nothing; returns the
// attribute count.
inline unsigned chain_attribute(cudaLaunchAttribute* attrs, unsigned n) {
  if (!chained_launches()) return n;
  attrs[n].id = cudaLaunchAttributeProgrammaticStreamSerialization;
  attrs[n].val.programmaticStreamSerializationAllowed = 1;
  return n + 1;
}

// kernel<<<grid, block, smem, st>>>(args...), chained when chained_launches().
template <class... Params, class... Args>
void launch_chained(void (*kernel)(Params...), dim3 grid, dim3 block, size_t smem, cudaStream_t st,
                    Args&&... args) {
  cudaLaunchAttribute attrs[1];
  cudaLaunchConfig_t cfg{};
  cfg.gridDim = grid;
  cfg.blockDim = block;
  cfg.dynamicSmemBytes = smem;
  cfg.stream = st;
  cfg.attrs = attrs;
  cfg.numAttrs = chain_attribute(attrs, 0);
  cudaError_t err = cudaLaunchKernelEx(&cfg, kernel, args...);
  if (err != cudaSuccess && cfg.numAttrs > 0) {
    chained_launch_refused(err);
    cfg.numAttrs = 0;
    err = cudaLaunchKernelEx(&cfg, kernel, std::forward<Args>(args)...);
  }
  WAFFLE_CUDA_CHECK(err);
}

}  // namespace waffle::kernels::cuda
