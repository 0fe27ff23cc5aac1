// The pieces of Hopper's tensor memory accelerator (TMA: cp.async.bulk.tensor) and mbarriers
// that the wgmma channel-mix kernels share (kernels/cuda/channel_mlp_last_wgmma.cu, fp16;
// kernels/cuda/channel_mlp_last_tf32_wgmma.cu, TF32), and the host's 2-d tensor maps of
// row-major token matrices with 128-byte swizzled boxes.
#pragma once
#include <cuda.h>  // CUtensorMap (the header only: the encoder comes through the runtime)
#include <cudaTypedefs.h>

#include <cstdint>

#include "kernels/cuda/check.cuh"
#include "kernels/cuda/ring_position.h"
#include "kernels/cuda/wgmma.cuh"

namespace waffle::kernels::cuda::tma {

#if defined(__CUDA_ARCH_FEAT_SM90_ALL)

// The mbarriers (PTX ISA "Parallel synchronization and communication: mbarrier").
__device__ __forceinline__ void barrier_init(uint64_t* bar, uint32_t count) {
  asm volatile("mbarrier.init.shared::cta.b64 [%0], %1;" ::"r"(wgmma::smem_address(bar)), "r"(count) : "memory");
}
// The inits visible to the cluster's other blocks (with the cluster barrier after it).
__device__ __forceinline__ void fence_barrier_init() {
  asm volatile("fence.mbarrier_init.release.cluster;" ::: "memory");
}
// This thread's arrival, expecting `bytes` more of bulk copies in the barrier's current phase.
__device__ __forceinline__ void arrive_expect(uint64_t* bar, uint32_t bytes) {
  asm volatile("mbarrier.arrive.expect_tx.release.cta.shared::cta.b64 _, [%0], %1;" ::"r"(wgmma::smem_address(bar)),
               "r"(bytes)
               : "memory");
}
// One arrival on the mbarrier at `bar`'s offset in the shared memory of the cluster's block `rank`.
// The default (CTA-scope) semantics, as CUTLASS's cluster barriers: what it orders are the
// products' reads, complete at the wgmma wait before it; cluster-scope release and acquire
// cost a memory barrier a slice (ncu's "membar" stalls, session 16).
__device__ __forceinline__ void arrive_in(uint64_t* bar, uint32_t rank) {
  asm volatile(
      "{\n .reg .b32 remote;\n mapa.shared::cluster.u32 remote, %0, %1;\n"
      " mbarrier.arrive.shared::cluster.b64 _, [remote];\n}" ::"r"(wgmma::smem_address(bar)),
      "r"(rank)
      : "memory");
}
// Until the barrier's phase of this parity completed.
__device__ __forceinline__ void wait_parity(uint64_t* bar, uint32_t parity) {
  asm volatile(
      "{\n .reg .pred done;\n waiting:\n"
      " mbarrier.try_wait.parity.shared::cta.b64 done, [%0], %1;\n"
      " @!done bra waiting;\n}" ::"r"(wgmma::smem_address(bar)),
      "r"(parity)
      : "memory");
}
__device__ __forceinline__ uint32_t cluster_rank() {
  uint32_t r;
  asm volatile("mov.u32 %0, %%cluster_ctarank;" : "=r"(r));
  return r;
}
__device__ __forceinline__ void cluster_sync() {
  asm volatile("barrier.cluster.arrive.release.aligned;\nbarrier.cluster.wait.acquire.aligned;" ::: "memory");
}
// Named barrier `id` of `count` threads (0 is __syncthreads'): wait for it, or only arrive.
__device__ __forceinline__ void named_sync(int id, int count) {
  asm volatile("bar.sync %0, %1;" ::"r"(id), "r"(count) : "memory");
}
__device__ __forceinline__ void named_arrive(int id, int count) {
  asm volatile("bar.arrive %0, %1;" ::"r"(id), "r"(count) : "memory");
}
// One arrival on an mbarrier of this block.
__device__ __forceinline__ void arrive(uint64_t* bar) {
  asm volatile("mbarrier.arrive.shared::cta.b64 _, [%0];" ::"r"(wgmma::smem_address(bar)) : "memory");
}

// The box at column c, row r of `map` into dst (this block's shared memory; with kCluster > 1,
// the same place in every block of the cluster), completing on the mbarrier bar (there too).
template <int kCluster>
__device__ __forceinline__ void tma_load(void* dst, const CUtensorMap* map, int c, int r, uint64_t* bar) {
  if (kCluster == 1) {
    asm volatile(
        "cp.async.bulk.tensor.2d.shared::cluster.global.tile.mbarrier::complete_tx::bytes [%0], [%1, {%2, %3}], "
        "[%4];" ::"r"(wgmma::smem_address(dst)),
        "l"(map), "r"(c), "r"(r), "r"(wgmma::smem_address(bar))
        : "memory");
  } else {
    const uint16_t mask = (1u << kCluster) - 1;
    asm volatile(
        "cp.async.bulk.tensor.2d.shared::cluster.global.tile.mbarrier::complete_tx::bytes.multicast::cluster [%0], "
        "[%1, "
        "{%2, %3}], [%4], %5;" ::"r"(wgmma::smem_address(dst)),
        "l"(map), "r"(c), "r"(r), "r"(wgmma::smem_address(bar)), "h"(mask)
        : "memory");
  }
}
// The box at column c, row r of `map` from src (rows past the tensor are not written).
__device__ __forceinline__ void tma_store(const CUtensorMap* map, int c, int r, const void* src) {
  asm volatile("cp.async.bulk.tensor.2d.global.shared::cta.tile.bulk_group [%0, {%1, %2}], [%3];" ::"l"(map), "r"(c),
               "r"(r), "r"(wgmma::smem_address(src))
               : "memory");
}
// The box at column c, row r of `map` fetched into L2 ahead of a tma_load of it (a hint: no
// completion to wait on).
__device__ __forceinline__ void tma_prefetch(const CUtensorMap* map, int c, int r) {
  asm volatile("cp.async.bulk.prefetch.tensor.2d.L2.global.tile [%0, {%1, %2}];" ::"l"(map), "r"(c), "r"(r) : "memory");
}
__device__ __forceinline__ void tma_commit() { asm volatile("cp.async.bulk.commit_group;" ::: "memory"); }
// Until this thread's stores have read their shared memory (kRead) or completed.
template <bool kRead>
__device__ __forceinline__ void tma_wait_stores() {
  if (kRead)
    asm volatile("cp.async.bulk.wait_group.read 0;" ::: "memory");
  else
    asm volatile("cp.async.bulk.wait_group 0;" ::: "memory");
}

#endif  // __CUDA_ARCH_FEAT_SM90_ALL

// A 2-d tensor map of a row-major [rows, cols] matrix of `type` (element_bytes each) at `base`,
// boxes of box_cols (128 bytes) x box_rows, 128-byte swizzled in shared memory; reads past the
// rows give zeros. `who` names the kernel in errors.
inline CUtensorMap row_tensor_map(const void* base, CUtensorMapDataType type, int element_bytes, int64_t rows,
                                  int64_t cols, int box_cols, int box_rows, const char* who) {
  static const PFN_cuTensorMapEncodeTiled_v12000 encode = [who] {
    void* fn = nullptr;
    cudaDriverEntryPointQueryResult found{};
    WAFFLE_CUDA_CHECK(
        cudaGetDriverEntryPointByVersion("cuTensorMapEncodeTiled", &fn, 12000, cudaEnableDefault, &found));
    WAFFLE_CHECK(found == cudaDriverEntryPointSuccess && fn, who,
                 ": the driver has no cuTensorMapEncodeTiled (CUDA 12 or later needed)");
    return reinterpret_cast<PFN_cuTensorMapEncodeTiled_v12000>(fn);
  }();
  CUtensorMap map;
  const cuuint64_t dims[2] = {static_cast<cuuint64_t>(cols), static_cast<cuuint64_t>(rows)},
                   strides[1] = {static_cast<cuuint64_t>(cols * element_bytes)};
  const cuuint32_t box[2] = {static_cast<cuuint32_t>(box_cols), static_cast<cuuint32_t>(box_rows)}, steps[2] = {1, 1};
  const CUresult r = encode(&map, type, 2, const_cast<void*>(base), dims, strides, box, steps,
                            CU_TENSOR_MAP_INTERLEAVE_NONE, CU_TENSOR_MAP_SWIZZLE_128B, CU_TENSOR_MAP_L2_PROMOTION_L2_256B,
                            CU_TENSOR_MAP_FLOAT_OOB_FILL_NONE);
  WAFFLE_CHECK(r == CUDA_SUCCESS, who, ": cuTensorMapEncodeTiled failed (CUresult ", int(r), ") for ", rows, " rows");
  return map;
}

}  // namespace waffle::kernels::cuda::tma
