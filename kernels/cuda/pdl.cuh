// Programmatic dependent launch (Hopper; the CUDA programming guide, "Programmatic Dependent
// Launch and Synchronization"): the trunk's kernels, one after another on a stream, each launched
// so that it may start while the kernel before it finishes. A kernel so launched tells the
// runtime at its start that the next may be scheduled (pdl_launch_dependents), runs what needs
// only data made before the chain (the plan's order and cells, a pair tile's cells, the channel
// mixes' barrier set-up) and waits (pdl_wait) before it reads or writes anything a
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

bool chained_launches();  // the setting (WAFFLE_PDL; off after a refusal, below) on sm_90 or later
// A chained launch the runtime turned away (`err`): said once on stderr, and the setting goes
// off, so that every later launch runs unchained rather than failing.
void chained_launch_refused(cudaError_t err);

// cudaLaunchKernelEx(cfg, kernel, args...) with the chain's attribute after cfg's own
// (cfg.attrs must have room for one more) when chained_launches().
template <class... Params, class... Args>
void launch_chained(cudaLaunchConfig_t cfg, void (*kernel)(Params...), Args&&... args) {
  const unsigned own = cfg.numAttrs;
  if (chained_launches()) {
    cfg.attrs[own].id = cudaLaunchAttributeProgrammaticStreamSerialization;
    cfg.attrs[own].val.programmaticStreamSerializationAllowed = 1;
    cfg.numAttrs = own + 1;
  }
  cudaError_t err = cudaLaunchKernelEx(&cfg, kernel, args...);
  if (err != cudaSuccess && cfg.numAttrs > own) {
    chained_launch_refused(err);
    cfg.numAttrs = own;
    err = cudaLaunchKernelEx(&cfg, kernel, std::forward<Args>(args)...);
  }
  WAFFLE_CUDA_CHECK(err);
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
  cfg.numAttrs = 0;
  launch_chained(cfg, kernel, std::forward<Args>(args)...);
}

}  // namespace waffle::kernels::cuda
