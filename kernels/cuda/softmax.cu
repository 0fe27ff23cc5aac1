// CUDA softmax, log-softmax, label statistics and cross-entropy (see kernels/softmax.h).
// One thread per point (b, n) loops over the C channels: consecutive threads read consecutive
// n of the same channel row, so loads and stores are coalesced. The loss is reduced with a
// fixed partition (one double partial per block, then one block over the partials).
#include <climits>

#include "kernels/cuda/check.cuh"
#include "kernels/cuda/reduce_util.cuh"
#include "kernels/softmax.h"

namespace waffle::kernels::cuda {
namespace {

constexpr int kThreads = 128;  // small blocks: 58k points still fill every SM
constexpr int kStatsThreads = 1024;

#define POINT_LOOP(p, sh)                                                                  \
  for (int64_t p = blockIdx.x * (int64_t)blockDim.x + threadIdx.x; p < (sh).points();      \
       p += (int64_t)gridDim.x * blockDim.x)

// Offset of channel 0 of point p; channel c is at + c * N.
__device__ inline int64_t point_base(int64_t p, const SoftmaxShape& sh) {
  const int64_t b = p / sh.N, n = p - b * sh.N;
  return b * sh.C * sh.N + n;
}

__device__ inline void max_sumexp(const float* x, const SoftmaxShape& sh, float& mx, float& s) {
  mx = -INFINITY;
  for (int64_t c = 0; c < sh.C; ++c) mx = fmaxf(mx, x[c * sh.N]);
  s = 0.f;
  for (int64_t c = 0; c < sh.C; ++c) s += expf(x[c * sh.N] - mx);
}

__global__ void softmax_fwd_k(const float* x, float* y, SoftmaxShape sh) {
  POINT_LOOP(p, sh) {
    const int64_t o = point_base(p, sh);
    float mx, s;
    max_sumexp(x + o, sh, mx, s);
    const float inv = 1.f / s;
    for (int64_t c = 0; c < sh.C; ++c) y[o + c * sh.N] = expf(x[o + c * sh.N] - mx) * inv;
  }
}
__global__ void log_softmax_fwd_k(const float* x, float* y, SoftmaxShape sh) {
  POINT_LOOP(p, sh) {
    const int64_t o = point_base(p, sh);
    float mx, s;
    max_sumexp(x + o, sh, mx, s);
    const float lse = mx + logf(s);
    for (int64_t c = 0; c < sh.C; ++c) y[o + c * sh.N] = x[o + c * sh.N] - lse;
  }
}
__global__ void softmax_bwd_k(const float* y, const float* dy, float* dx, SoftmaxShape sh) {
  POINT_LOOP(p, sh) {
    const int64_t o = point_base(p, sh);
    float dot = 0.f;
    for (int64_t c = 0; c < sh.C; ++c) dot += y[o + c * sh.N] * dy[o + c * sh.N];
    for (int64_t c = 0; c < sh.C; ++c) dx[o + c * sh.N] = y[o + c * sh.N] * (dy[o + c * sh.N] - dot);
  }
}
__global__ void log_softmax_bwd_k(const float* y, const float* dy, float* dx, SoftmaxShape sh) {
  POINT_LOOP(p, sh) {
    const int64_t o = point_base(p, sh);
    float sg = 0.f;
    for (int64_t c = 0; c < sh.C; ++c) sg += dy[o + c * sh.N];
    for (int64_t c = 0; c < sh.C; ++c) dx[o + c * sh.N] = dy[o + c * sh.N] - expf(y[o + c * sh.N]) * sg;
  }
}

// One block; the histogram lives in shared memory. Integer atomics: exact in any order.
__global__ void label_stats_k(const int32_t* labels, int64_t points, int64_t classes, int ignore,
                              int32_t* stats) {
  extern __shared__ int32_t sh_stats[];
  const int64_t size = kLabelHeader + classes;
  for (int64_t i = threadIdx.x; i < size; i += blockDim.x) sh_stats[i] = 0;
  __syncthreads();
  if (threadIdx.x == 0) sh_stats[kLabelFirstBad] = INT_MAX;
  __syncthreads();
  for (int64_t i = threadIdx.x; i < points; i += blockDim.x) {
    const int32_t l = labels[i];
    if (l == ignore) continue;
    if (l < 0 || l >= classes) {
      atomicAdd(&sh_stats[kLabelBad], 1);
      atomicMin(&sh_stats[kLabelFirstBad], static_cast<int32_t>(i));
      continue;
    }
    atomicAdd(&sh_stats[kLabelValid], 1);
    atomicAdd(&sh_stats[kLabelHeader + l], 1);
  }
  __syncthreads();
  if (threadIdx.x == 0) {
    const int32_t first = sh_stats[kLabelFirstBad];
    sh_stats[kLabelFirstBad] = first == INT_MAX ? -1 : first;
    sh_stats[kLabelFirstBadValue] = first == INT_MAX ? 0 : labels[first];
  }
  __syncthreads();
  for (int64_t i = threadIdx.x; i < size; i += blockDim.x) stats[i] = sh_stats[i];
}

// Exactly one thread per point (no grid-stride), so block b's partial covers a fixed range.
__global__ void cross_entropy_fwd_k(const float* x, const int32_t* labels, SoftmaxShape sh, int ignore,
                                    float* lse, double* partial) {
  const int64_t p = blockIdx.x * (int64_t)blockDim.x + threadIdx.x;
  double contrib = 0;
  if (p < sh.points()) {
    const int64_t o = point_base(p, sh);
    float mx, s;
    max_sumexp(x + o, sh, mx, s);
    const float l = mx + logf(s);
    lse[p] = l;
    const int32_t lab = labels[p];
    if (lab != ignore) contrib = double(l) - double(x[o + lab * sh.N]);
  }
  contrib = block_sum(contrib);
  if (threadIdx.x == 0) partial[blockIdx.x] = contrib;
}
__global__ void cross_entropy_final_k(const double* partial, int64_t m, int64_t valid, float* loss) {
  double acc = 0;
  for (int64_t i = threadIdx.x; i < m; i += blockDim.x) acc += partial[i];
  acc = block_sum(acc);
  if (threadIdx.x == 0) *loss = valid > 0 ? static_cast<float>(acc / double(valid)) : 0.f;
}
__global__ void cross_entropy_bwd_k(const float* x, const int32_t* labels, const float* lse, const float* g,
                                    SoftmaxShape sh, int ignore, int64_t valid, float* dx) {
  const float scale = valid > 0 ? static_cast<float>(double(*g) / double(valid)) : 0.f;
  POINT_LOOP(p, sh) {
    const int64_t o = point_base(p, sh);
    const int32_t lab = labels[p];
    if (lab == ignore) {
      for (int64_t c = 0; c < sh.C; ++c) dx[o + c * sh.N] = 0.f;
      continue;
    }
    const float l = lse[p];
    for (int64_t c = 0; c < sh.C; ++c)
      dx[o + c * sh.N] = scale * (expf(x[o + c * sh.N] - l) - (c == lab ? 1.f : 0.f));
  }
}

int64_t ce_blocks(SoftmaxShape sh) { return (sh.points() + kThreads - 1) / kThreads; }

}  // namespace

#define POINT_LAUNCH(kernel, sh, ...)                                                        \
  do {                                                                                       \
    if ((sh).points() == 0 || (sh).C == 0) return;                                           \
    kernel<<<grid_for((sh).points(), kThreads), kThreads, 0, as_cuda(s)>>>(__VA_ARGS__);     \
    WAFFLE_CUDA_LAUNCH_CHECK(#kernel);                                                       \
  } while (0)

void softmax_fwd(const float* x, float* y, SoftmaxShape sh, Stream s) { POINT_LAUNCH(softmax_fwd_k, sh, x, y, sh); }
void softmax_bwd(const float* y, const float* dy, float* dx, SoftmaxShape sh, Stream s) {
  POINT_LAUNCH(softmax_bwd_k, sh, y, dy, dx, sh);
}
void log_softmax_fwd(const float* x, float* y, SoftmaxShape sh, Stream s) {
  POINT_LAUNCH(log_softmax_fwd_k, sh, x, y, sh);
}
void log_softmax_bwd(const float* y, const float* dy, float* dx, SoftmaxShape sh, Stream s) {
  POINT_LAUNCH(log_softmax_bwd_k, sh, y, dy, dx, sh);
}

void label_stats(const int32_t* labels, int64_t points, int64_t classes, int ignore, int32_t* stats,
                 Stream s) {
  const size_t shmem = sizeof(int32_t) * static_cast<size_t>(label_stats_size(classes));
  label_stats_k<<<1, kStatsThreads, shmem, as_cuda(s)>>>(labels, points, classes, ignore, stats);
  WAFFLE_CUDA_LAUNCH_CHECK("label_stats");
}

size_t cross_entropy_workspace_bytes(SoftmaxShape sh) {
  return sizeof(double) * static_cast<size_t>(ce_blocks(sh) + 1);
}

void cross_entropy_fwd(const float* x, const int32_t* labels, SoftmaxShape sh, int ignore, int64_t valid,
                       float* lse, float* loss, void* workspace, Stream s) {
  const int64_t blocks = ce_blocks(sh);
  double* partial = static_cast<double*>(workspace);
  if (blocks > 0 && sh.C > 0) {
    cross_entropy_fwd_k<<<static_cast<unsigned>(blocks), kThreads, 0, as_cuda(s)>>>(x, labels, sh, ignore, lse,
                                                                                     partial);
    WAFFLE_CUDA_LAUNCH_CHECK("cross_entropy_fwd");
  }
  cross_entropy_final_k<<<1, 512, 0, as_cuda(s)>>>(partial, sh.C > 0 ? blocks : 0, valid, loss);
  WAFFLE_CUDA_LAUNCH_CHECK("cross_entropy_final");
}

void cross_entropy_bwd(const float* x, const int32_t* labels, const float* lse, const float* g,
                       SoftmaxShape sh, int ignore, int64_t valid, float* dx, Stream s) {
  POINT_LAUNCH(cross_entropy_bwd_k, sh, x, labels, lse, g, sh, ignore, valid, dx);
}

}  // namespace waffle::kernels::cuda
