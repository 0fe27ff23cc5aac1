// CUDA Lovasz-softmax (see kernels/lovasz.h). With Q = C * B * N (every class, every point):
//  1. keys_k: key[c*M + j] = class << 33 | ignored << 32 | ~bits(error), value = j. Errors are
//     >= 0, so ~bits orders them descending; ignored points go to the end of their class.
//  2. one cub::DeviceRadixSort::SortPairs over the low 33 + bits(C-1) bits: stable, so ties
//     keep index order (as std::stable_sort on the CPU) and the result is deterministic.
//  3. fg_k + cub::DeviceScan::InclusiveSum: integer cumulative foreground counts (exact).
//  4. weight_k: one thread per sorted position: the Lovasz gradient weight (kernels/lovasz.h,
//     int64 products then one double division), scattered back to weight[c, j]; the loss
//     terms reduce to one double partial per block, then final_k sums the partials.
#include <cub/device/device_radix_sort.cuh>
#include <cub/device/device_scan.cuh>

#include "kernels/cuda/check.cuh"
#include "kernels/cuda/reduce_util.cuh"
#include "kernels/lovasz.h"

namespace waffle::kernels::cuda {
namespace {

constexpr int kThreads = 256;
constexpr size_t kAlign = 256;

size_t align_up(size_t v) { return (v + kAlign - 1) / kAlign * kAlign; }

// Workspace carve-up, the same for the size query and the run.
struct Layout {
  size_t keys_in, keys_out, vals_in, vals_out, cum, partial, temp, temp_bytes, total;
};

int end_bit_for(int64_t classes) {
  int bits = 0;
  while ((int64_t(1) << bits) < classes) ++bits;
  return 33 + bits;
}

Layout layout(SoftmaxShape sh) {
  const int64_t Q = sh.C * sh.points();
  const int64_t blocks = (Q + kThreads - 1) / kThreads;
  size_t sort_bytes = 0, scan_bytes = 0;
  WAFFLE_CUDA_CHECK(cub::DeviceRadixSort::SortPairs(nullptr, sort_bytes, static_cast<const uint64_t*>(nullptr),
                                                    static_cast<uint64_t*>(nullptr),
                                                    static_cast<const int32_t*>(nullptr),
                                                    static_cast<int32_t*>(nullptr), static_cast<int>(Q), 0,
                                                    end_bit_for(sh.C)));
  WAFFLE_CUDA_CHECK(cub::DeviceScan::InclusiveSum(nullptr, scan_bytes, static_cast<int32_t*>(nullptr),
                                                  static_cast<int32_t*>(nullptr), static_cast<int>(Q)));
  Layout l{};
  size_t at = 0;
  auto take = [&](size_t bytes) { size_t r = at; at += align_up(bytes); return r; };
  l.keys_in = take(sizeof(uint64_t) * Q);
  l.keys_out = take(sizeof(uint64_t) * Q);
  l.vals_in = take(sizeof(int32_t) * Q);
  l.vals_out = take(sizeof(int32_t) * Q);
  l.cum = take(sizeof(int32_t) * Q);
  l.partial = take(sizeof(double) * (blocks + 1));
  l.temp_bytes = sort_bytes > scan_bytes ? sort_bytes : scan_bytes;
  l.temp = take(l.temp_bytes);
  l.total = at;
  return l;
}

__global__ void keys_k(const float* probs, const int32_t* labels, LovaszParams lp, uint64_t* keys, int32_t* vals) {
  const SoftmaxShape sh = lp.sh;
  const int64_t M = sh.points(), Q = sh.C * M;
  for (int64_t q = blockIdx.x * (int64_t)blockDim.x + threadIdx.x; q < Q; q += (int64_t)gridDim.x * blockDim.x) {
    const int64_t c = q / M, j = q - c * M, b = j / sh.N, n = j - b * sh.N;
    const int32_t l = labels[j];
    uint64_t key = static_cast<uint64_t>(c) << 33;
    if (l == lp.ignore) {
      key |= uint64_t(1) << 32;
    } else {
      const float err = fabsf((l == c ? 1.f : 0.f) - probs[(b * sh.C + c) * sh.N + n]);
      key |= static_cast<uint64_t>(~__float_as_uint(err));
    }
    keys[q] = key;
    vals[q] = static_cast<int32_t>(j);
  }
}

// Foreground flag at each sorted position (0 past the valid points of a class).
__global__ void fg_k(const int32_t* labels, const int32_t* vals, LovaszParams lp, int32_t* fg) {
  const int64_t M = lp.sh.points(), Q = lp.sh.C * M;
  for (int64_t q = blockIdx.x * (int64_t)blockDim.x + threadIdx.x; q < Q; q += (int64_t)gridDim.x * blockDim.x) {
    const int64_t c = q / M, i = q - c * M;
    fg[q] = (i < lp.valid && labels[vals[q]] == c) ? 1 : 0;
  }
}

// Exactly one thread per sorted position (fixed partition for the partial sums).
__global__ void weight_k(const uint64_t* keys, const int32_t* vals, const int32_t* cum, const int32_t* class_counts,
                         LovaszParams lp, float* weight, double* partial) {
  const int64_t M = lp.sh.points(), Q = lp.sh.C * M;
  const int64_t q = blockIdx.x * (int64_t)blockDim.x + threadIdx.x;
  double contrib = 0;
  if (q < Q) {
    const int64_t c = q / M, i = q - c * M, j = vals[q];
    double w = 0;
    const int64_t gts = class_counts[c];
    if (i < lp.valid && gts > 0) {
      const int64_t off = c > 0 ? cum[c * M - 1] : 0;
      const int64_t cf = cum[q] - off, cf_prev = i > 0 ? cum[q - 1] - off : 0;
      w = lovasz_grad_at(i, gts, cf, cf_prev) / double(lp.present);
      const float err = __uint_as_float(~static_cast<uint32_t>(keys[q]));
      contrib = double(err) * w;
    }
    weight[c * M + j] = static_cast<float>(w);
  }
  contrib = block_sum(contrib);
  if (threadIdx.x == 0) partial[blockIdx.x] = contrib;
}

__global__ void final_k(const double* partial, int64_t m, float* loss) {
  double acc = 0;
  for (int64_t i = threadIdx.x; i < m; i += blockDim.x) acc += partial[i];
  acc = block_sum(acc);
  if (threadIdx.x == 0) *loss = static_cast<float>(acc);
}

__global__ void lovasz_bwd_k(const float* probs, const int32_t* labels, const float* weight, const float* g,
                             LovaszParams lp, float* dprobs) {
  const SoftmaxShape sh = lp.sh;
  const int64_t M = sh.points(), total = sh.C * M;
  const float gs = *g;
  for (int64_t i = blockIdx.x * (int64_t)blockDim.x + threadIdx.x; i < total; i += (int64_t)gridDim.x * blockDim.x) {
    const int64_t n = i % sh.N, bc = i / sh.N, c = bc % sh.C, b = bc / sh.C, j = b * sh.N + n;
    const float fg = labels[j] == c ? 1.f : 0.f, p = probs[i];
    const float sign = p > fg ? 1.f : (p < fg ? -1.f : 0.f);
    dprobs[i] = gs * sign * weight[c * M + j];
  }
}

}  // namespace

size_t lovasz_workspace_bytes(SoftmaxShape sh) { return layout(sh).total; }

void lovasz_fwd(const float* probs, const int32_t* labels, const int32_t* class_counts, const LovaszParams& lp,
                float* weight, float* loss, void* workspace, Stream s) {
  const SoftmaxShape sh = lp.sh;
  const int64_t Q = sh.C * sh.points();
  cudaStream_t st = as_cuda(s);
  if (Q == 0 || lp.valid == 0 || lp.present == 0) {
    if (Q > 0) WAFFLE_CUDA_CHECK(cudaMemsetAsync(weight, 0, sizeof(float) * Q, st));
    WAFFLE_CUDA_CHECK(cudaMemsetAsync(loss, 0, sizeof(float), st));  // +0.0f is all zero bits
    return;
  }
  const Layout l = layout(sh);
  char* ws = static_cast<char*>(workspace);
  auto* keys_in = reinterpret_cast<uint64_t*>(ws + l.keys_in);
  auto* keys_out = reinterpret_cast<uint64_t*>(ws + l.keys_out);
  auto* vals_in = reinterpret_cast<int32_t*>(ws + l.vals_in);
  auto* vals_out = reinterpret_cast<int32_t*>(ws + l.vals_out);
  auto* cum = reinterpret_cast<int32_t*>(ws + l.cum);
  auto* partial = reinterpret_cast<double*>(ws + l.partial);
  void* temp = ws + l.temp;

  keys_k<<<grid_for(Q, kThreads), kThreads, 0, st>>>(probs, labels, lp, keys_in, vals_in);
  WAFFLE_CUDA_LAUNCH_CHECK("lovasz keys");
  size_t temp_bytes = l.temp_bytes;
  WAFFLE_CUDA_CHECK(cub::DeviceRadixSort::SortPairs(temp, temp_bytes, keys_in, keys_out, vals_in, vals_out,
                                                    static_cast<int>(Q), 0, end_bit_for(sh.C), st));
  fg_k<<<grid_for(Q, kThreads), kThreads, 0, st>>>(labels, vals_out, lp, cum);
  WAFFLE_CUDA_LAUNCH_CHECK("lovasz fg");
  temp_bytes = l.temp_bytes;
  WAFFLE_CUDA_CHECK(cub::DeviceScan::InclusiveSum(temp, temp_bytes, cum, cum, static_cast<int>(Q), st));
  const int64_t blocks = (Q + kThreads - 1) / kThreads;
  weight_k<<<static_cast<unsigned>(blocks), kThreads, 0, st>>>(keys_out, vals_out, cum, class_counts, lp, weight,
                                                               partial);
  WAFFLE_CUDA_LAUNCH_CHECK("lovasz weight");
  final_k<<<1, 512, 0, st>>>(partial, blocks, loss);
  WAFFLE_CUDA_LAUNCH_CHECK("lovasz final");
}

void lovasz_bwd(const float* probs, const int32_t* labels, const float* weight, const float* g,
                const LovaszParams& lp, float* dprobs, Stream s) {
  const int64_t total = lp.sh.C * lp.sh.points();
  if (total == 0) return;
  lovasz_bwd_k<<<grid_for(total, kThreads), kThreads, 0, as_cuda(s)>>>(probs, labels, weight, g, lp, dprobs);
  WAFFLE_CUDA_LAUNCH_CHECK("lovasz_bwd");
}

}  // namespace waffle::kernels::cuda
