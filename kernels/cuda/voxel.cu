// CUDA voxel down-sampling (see kernels/voxel.h).
#include <cub/device/device_radix_sort.cuh>
#include <cub/device/device_select.cuh>

#include <cfloat>

#include "kernels/cuda/check.cuh"
#include "kernels/cuda/scratch.cuh"
#include "kernels/device.h"
#include "kernels/voxel.h"

namespace waffle::kernels::cuda {
namespace {

constexpr int kThreads = 256, kMinBlocks = 256;

// Per-block minima of x, y, z (fminf is exact and order-free), then one block folds them.
__global__ void block_min_k(const float* __restrict__ p, int64_t n, int64_t stride, float* __restrict__ part) {
  __shared__ float red[3][kThreads];
  float m[3] = {FLT_MAX, FLT_MAX, FLT_MAX};
  for (int64_t i = blockIdx.x * (int64_t)kThreads + threadIdx.x; i < n; i += (int64_t)gridDim.x * kThreads)
    for (int a = 0; a < 3; ++a) m[a] = fminf(m[a], p[i * stride + a]);
  for (int a = 0; a < 3; ++a) red[a][threadIdx.x] = m[a];
  __syncthreads();
  for (int h = kThreads / 2; h > 0; h /= 2) {
    if (threadIdx.x < h)
      for (int a = 0; a < 3; ++a) red[a][threadIdx.x] = fminf(red[a][threadIdx.x], red[a][threadIdx.x + h]);
    __syncthreads();
  }
  if (threadIdx.x < 3) part[blockIdx.x * 3 + threadIdx.x] = red[threadIdx.x][0];
}

// One block of kMinBlocks threads, a partial each, reduced in shared memory (three threads
// walking the 256 partials in turn took 25 us, H100, session 19, ncu).
__global__ void fold_min_k(float* part) {
  __shared__ float red[3][kMinBlocks];
  for (int a = 0; a < 3; ++a) red[a][threadIdx.x] = part[threadIdx.x * 3 + a];
  __syncthreads();
  for (int h = kMinBlocks / 2; h > 0; h /= 2) {
    if (threadIdx.x < h)
      for (int a = 0; a < 3; ++a) red[a][threadIdx.x] = fminf(red[a][threadIdx.x], red[a][threadIdx.x + h]);
    __syncthreads();
  }
  if (threadIdx.x < 3) part[threadIdx.x] = red[threadIdx.x][0];  // part[0..2] = the minima
}

// key = qx << 42 | qy << 21 | qz with q = int((p - min) / voxel) (float32, truncated: d >= 0).
__global__ void voxel_keys_k(const float* __restrict__ p, int64_t n, int64_t stride, float voxel,
                             const float* __restrict__ mn, uint64_t* __restrict__ keys, int32_t* __restrict__ vals,
                             unsigned long long* qmax) {
  unsigned long long local = 0;
  for (int64_t i = blockIdx.x * (int64_t)blockDim.x + threadIdx.x; i < n; i += (int64_t)gridDim.x * blockDim.x) {
    uint64_t key = 0;
    for (int a = 0; a < 3; ++a) {
      const uint64_t q = static_cast<uint64_t>(static_cast<int64_t>((p[i * stride + a] - mn[a]) / voxel));
      local = q > local ? q : local;
      key = key << 21 | (q & ((uint64_t(1) << 21) - 1));
    }
    keys[i] = key;
    vals[i] = static_cast<int32_t>(i);
  }
  // The warp's largest, then one atomic a warp (an atomic a thread on the one word took 95 us
  // for 124,668 points, H100, session 19, ncu). Integers: the same value on every run.
  for (int o = 16; o > 0; o /= 2) {
    const unsigned long long other = __shfl_xor_sync(0xffffffffu, local, o);
    local = other > local ? other : local;
  }
  if ((threadIdx.x & 31) == 0) atomicMax(qmax, local);
}

__global__ void run_heads_k(const uint64_t* __restrict__ sorted, int64_t n, uint8_t* __restrict__ head) {
  for (int64_t j = blockIdx.x * (int64_t)blockDim.x + threadIdx.x; j < n; j += (int64_t)gridDim.x * blockDim.x)
    head[j] = j == 0 || sorted[j] != sorted[j - 1];
}

size_t align_up(size_t b) { return (b + 255) & ~size_t(255); }

}  // namespace

int64_t voxelize(const float* pts, int64_t n, int64_t stride, float voxel, int32_t* out, Stream st) {
  if (n == 0) return 0;
  WAFFLE_CHECK(n < (int64_t(1) << 31), "voxelize (CUDA): ", n, " points exceed the int32 index");
  cudaStream_t s = as_cuda(st);
  const int n32 = static_cast<int>(n);
  size_t sort_bytes = 0, select_bytes = 0;
  WAFFLE_CUDA_CHECK(cub::DeviceRadixSort::SortPairs(nullptr, sort_bytes, (const uint64_t*)nullptr, (uint64_t*)nullptr,
                                                    (const int32_t*)nullptr, (int32_t*)nullptr, n32, 0, 63, s));
  WAFFLE_CUDA_CHECK(cub::DeviceSelect::Flagged(nullptr, select_bytes, (const int32_t*)nullptr, (const uint8_t*)nullptr,
                                               (int32_t*)nullptr, (int64_t*)nullptr, n32, s));
  // One scratch block: minima, qmax + count, keys in/out, values in/out, head flags, cub temp.
  const size_t kb = align_up(n * sizeof(uint64_t)), vb = align_up(n * sizeof(int32_t)), fb = align_up(n);
  const size_t small = align_up(kMinBlocks * 3 * sizeof(float)) + align_up(2 * sizeof(int64_t));
  const size_t temp = sort_bytes > select_bytes ? sort_bytes : select_bytes;
  const Scratch block(small + 2 * kb + 2 * vb + fb + temp, st);
  char* base = block.as<char>();
  float* part = reinterpret_cast<float*>(base);
  int64_t* counters = reinterpret_cast<int64_t*>(base + align_up(kMinBlocks * 3 * sizeof(float)));
  char* c = base + small;
  uint64_t* keys_in = reinterpret_cast<uint64_t*>(c), *keys_out = reinterpret_cast<uint64_t*>(c + kb);
  int32_t* vals_in = reinterpret_cast<int32_t*>(c + 2 * kb), *vals_out = reinterpret_cast<int32_t*>(c + 2 * kb + vb);
  uint8_t* head = reinterpret_cast<uint8_t*>(c + 2 * kb + 2 * vb);
  void* cub_temp = c + 2 * kb + 2 * vb + fb;

  int64_t host[2] = {0, 0};
  WAFFLE_CUDA_CHECK(cudaMemsetAsync(counters, 0, 2 * sizeof(int64_t), s));
  block_min_k<<<kMinBlocks, kThreads, 0, s>>>(pts, n, stride, part);
  WAFFLE_CUDA_LAUNCH_CHECK("voxelize_min");
  fold_min_k<<<1, kMinBlocks, 0, s>>>(part);
  WAFFLE_CUDA_LAUNCH_CHECK("voxelize_min_fold");
  voxel_keys_k<<<grid_for(n, kThreads), kThreads, 0, s>>>(pts, n, stride, voxel, part, keys_in, vals_in,
                                                          reinterpret_cast<unsigned long long*>(counters));
  WAFFLE_CUDA_LAUNCH_CHECK("voxelize_keys");
  WAFFLE_CUDA_CHECK(cub::DeviceRadixSort::SortPairs(cub_temp, sort_bytes, keys_in, keys_out, vals_in, vals_out, n32,
                                                    0, 63, s));
  run_heads_k<<<grid_for(n, kThreads), kThreads, 0, s>>>(keys_out, n, head);
  WAFFLE_CUDA_LAUNCH_CHECK("voxelize_heads");
  WAFFLE_CUDA_CHECK(cub::DeviceSelect::Flagged(cub_temp, select_bytes, vals_out, head, out, counters + 1, n32, s));
  memcpy_d2h(host, counters, sizeof host, st);
  return host[0] >= (int64_t(1) << 21) ? -1 : host[1];
}

}  // namespace waffle::kernels::cuda
