// CUDA full sum (see kernels/reduce.h): pass 1 writes one partial per block (fixed chunk per
// block), pass 2 sums the partials in one block. No atomics, so runs are bitwise identical.
#include "kernels/cuda/check.cuh"
#include "kernels/cuda/reduce_util.cuh"
#include "kernels/reduce.h"

namespace waffle::kernels::cuda {
namespace {
constexpr int kThreads = 512;
constexpr int64_t kPerBlock = kThreads * 16;

__global__ void partial_sum_k(const float* x, int64_t n, float* partial) {
  const int64_t begin = blockIdx.x * kPerBlock;
  double acc = 0;
  for (int64_t i = begin + threadIdx.x; i < n && i < begin + kPerBlock; i += blockDim.x) acc += x[i];
  acc = block_sum(acc);
  if (threadIdx.x == 0) partial[blockIdx.x] = static_cast<float>(acc);
}
__global__ void final_sum_k(const float* partial, int64_t m, float* out) {
  double acc = 0;
  for (int64_t i = threadIdx.x; i < m; i += blockDim.x) acc += partial[i];
  acc = block_sum(acc);
  if (threadIdx.x == 0) *out = static_cast<float>(acc);
}
}  // namespace

int64_t sum_workspace_floats(int64_t n) { return (n + kPerBlock - 1) / kPerBlock + 1; }

void sum_fwd(const float* x, int64_t n, float* out, float* workspace, Stream s) {
  const int64_t blocks = (n + kPerBlock - 1) / kPerBlock;
  if (blocks > 0) {
    partial_sum_k<<<static_cast<unsigned>(blocks), kThreads, 0, as_cuda(s)>>>(x, n, workspace);
    WAFFLE_CUDA_LAUNCH_CHECK("partial_sum");
  }
  final_sum_k<<<1, kThreads, 0, as_cuda(s)>>>(workspace, blocks, out);
  WAFFLE_CUDA_LAUNCH_CHECK("final_sum");
}

}  // namespace waffle::kernels::cuda
