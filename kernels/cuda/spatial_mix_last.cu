// CUDA channels-last spatial mix (see kernels/fused_last.h): four bandwidth-bound passes over
// x [B, N, C] and the grids [B, H, W, C], consecutive threads on consecutive channels (float4
// when C % 4 == 0), so every access is a coalesced row segment:
//   1. scatter_affine_last: a warp per cell sums its plan segment of w * (x * scale + shift);
//   2. dw3x3_last (twice): a thread per cell and 4 channels, its 9 taps read from L1/L2;
//   3. gather_add_last: a thread per point and 4 channels, y = x + filtered[cell].
// Every output element is summed by one thread in a fixed order: bitwise reproducible.
#include "kernels/cuda/check.cuh"
#include "kernels/fused_last.h"
#include "kernels/index.h"

namespace waffle::kernels::cuda {
namespace {

constexpr int kThreads = 256;
constexpr int64_t kMaxBlocks = 4096;  // grid-stride beyond: a thread keeps its channels (see dw3x3)

template <int V>
struct Vec;
template <>
struct Vec<1> {
  using T = float;
  __device__ static T zero() { return 0.f; }
  __device__ static T load(const float* p) { return *p; }
  __device__ static void store(float* p, T v) { *p = v; }
};
template <>
struct Vec<4> {
  using T = float4;
  __device__ static T zero() { return make_float4(0.f, 0.f, 0.f, 0.f); }
  __device__ static T load(const float* p) { return *reinterpret_cast<const float4*>(p); }
  __device__ static void store(float* p, T v) { *reinterpret_cast<float4*>(p) = v; }
};

__device__ __forceinline__ float get(const float& v, int) { return v; }
__device__ __forceinline__ float get(const float4& v, int i) { return i == 0 ? v.x : i == 1 ? v.y : i == 2 ? v.z : v.w; }
__device__ __forceinline__ void set(float& v, int, float f) { v = f; }
__device__ __forceinline__ void set(float4& v, int i, float f) {
  if (i == 0) v.x = f; else if (i == 1) v.y = f; else if (i == 2) v.z = f; else v.w = f;
}

template <int V>
__global__ void __launch_bounds__(kThreads) scatter_affine_last_k(const float* __restrict__ x, ScatterPlanView plan,
                                                                  const float* __restrict__ w,
                                                                  const float* __restrict__ scale,
                                                                  const float* __restrict__ shift,
                                                                  float* __restrict__ grid, int64_t C) {
  using VT = typename Vec<V>::T;
  const int lane = threadIdx.x & 31;
  const int64_t keys = plan.B * plan.cells, warps = (int64_t)gridDim.x * (kThreads / 32);
  for (int64_t key = (blockIdx.x * (int64_t)kThreads + threadIdx.x) / 32; key < keys; key += warps) {
    const int64_t b = key / plan.cells;
    const int32_t beg = plan.offsets[key], end = plan.offsets[key + 1];
    const float* xb = x + b * plan.N * C;
    const float* wb = w + b * plan.N;
    for (int64_t c = lane * V; c < C; c += 32 * V) {
      const VT sc = Vec<V>::load(scale + c), sh = Vec<V>::load(shift + c);
      VT acc = Vec<V>::zero();
      for (int32_t k = beg; k < end; ++k) {
        const int32_t n = plan.order[k];
        const float wt = wb[n];
        const VT v = Vec<V>::load(xb + n * C + c);
#pragma unroll
        for (int i = 0; i < V; ++i) set(acc, i, get(acc, i) + wt * (get(v, i) * get(sc, i) + get(sh, i)));
      }
      Vec<V>::store(grid + key * C + c, acc);
    }
  }
}

// A thread per (cell, V channels). The grid-stride step is a multiple of C / V whenever C / V
// divides kThreads (C = 256: 64), so a thread keeps its channels and loads their taps once.
template <bool kRelu, int V>
__global__ void __launch_bounds__(kThreads) dw3x3_last_k(const float* __restrict__ in, const float* __restrict__ w,
                                                         const float* __restrict__ bias, float* __restrict__ out,
                                                         int64_t B, int64_t H, int64_t W, int64_t C) {
  using VT = typename Vec<V>::T;
  const int64_t CV = C / V, total = B * H * W * CV, step = (int64_t)gridDim.x * kThreads;
  int64_t have = -1;
  float k[9][V], b0[V];
  for (int64_t e = blockIdx.x * (int64_t)kThreads + threadIdx.x; e < total; e += step) {
    const int64_t cv = e % CV, cell = e / CV, v = cell % W, h = (cell / W) % H;
    const int64_t c = cv * V;
    if (cv != have) {
#pragma unroll
      for (int i = 0; i < V; ++i) {
        b0[i] = bias[c + i];
#pragma unroll
        for (int t = 0; t < 9; ++t) k[t][i] = w[(c + i) * 9 + t];
      }
      have = cv;
    }
    float acc[V];
#pragma unroll
    for (int i = 0; i < V; ++i) acc[i] = b0[i];
#pragma unroll
    for (int r = 0; r < 3; ++r) {
      const int64_t hh = h + r - 1;
      float row[V] = {};
#pragma unroll
      for (int q = 0; q < 3; ++q) {
        const int64_t vv = v + q - 1;
        if (hh >= 0 && hh < H && vv >= 0 && vv < W) {
          const VT tap = Vec<V>::load(in + (cell + (r - 1) * W + (q - 1)) * C + c);
#pragma unroll
          for (int i = 0; i < V; ++i) row[i] += k[r * 3 + q][i] * get(tap, i);
        }
      }
#pragma unroll
      for (int i = 0; i < V; ++i) acc[i] += row[i];
    }
    VT o = Vec<V>::zero();
#pragma unroll
    for (int i = 0; i < V; ++i) set(o, i, kRelu ? fmaxf(acc[i], 0.f) : acc[i]);
    Vec<V>::store(out + cell * C + c, o);
  }
}

template <int V>
__global__ void __launch_bounds__(kThreads) gather_add_last_k(const float* __restrict__ filtered,
                                                              const int32_t* __restrict__ idx,
                                                              const float* __restrict__ x, float* __restrict__ y,
                                                              int64_t B, int64_t N, int64_t cells, int64_t C) {
  using VT = typename Vec<V>::T;
  const int64_t CV = C / V, total = B * N * CV;
  for (int64_t e = blockIdx.x * (int64_t)kThreads + threadIdx.x; e < total; e += (int64_t)gridDim.x * kThreads) {
    const int64_t p = e / CV, c = (e % CV) * V, b = p / N;
    const VT f = Vec<V>::load(filtered + (b * cells + idx[p]) * C + c), xv = Vec<V>::load(x + p * C + c);
    VT o = Vec<V>::zero();
#pragma unroll
    for (int i = 0; i < V; ++i) set(o, i, get(xv, i) + get(f, i));
    Vec<V>::store(y + p * C + c, o);
  }
}

bool aligned16(const void* p) { return reinterpret_cast<uintptr_t>(p) % 16 == 0; }

template <int V>
void launch(const float* x, const int32_t* idx, const ScatterPlanView& plan, const float* weight,
            const float* scale, const float* shift, const float* w1, const float* b1, const float* w2,
            const float* b2, float* y, float* grid, float* filtered, const SpatialMixShape& s, cudaStream_t st) {
  const int64_t cells = s.H * s.W, CV = s.C / V;
  scatter_affine_last_k<V><<<grid_for(s.B * cells * 32, kThreads, kMaxBlocks), kThreads, 0, st>>>(
      x, plan, weight, scale, shift, grid, s.C);
  WAFFLE_CUDA_LAUNCH_CHECK("scatter_affine_last");
  const unsigned conv_blocks = grid_for(s.B * cells * CV, kThreads, kMaxBlocks);
  dw3x3_last_k<true, V><<<conv_blocks, kThreads, 0, st>>>(grid, w1, b1, filtered, s.B, s.H, s.W, s.C);
  WAFFLE_CUDA_LAUNCH_CHECK("dw3x3_last");
  dw3x3_last_k<false, V><<<conv_blocks, kThreads, 0, st>>>(filtered, w2, b2, grid, s.B, s.H, s.W, s.C);
  WAFFLE_CUDA_LAUNCH_CHECK("dw3x3_last");
  gather_add_last_k<V><<<grid_for(s.B * s.N * CV, kThreads, kMaxBlocks), kThreads, 0, st>>>(grid, idx, x, y, s.B,
                                                                                             s.N, cells, s.C);
  WAFFLE_CUDA_LAUNCH_CHECK("gather_add_last");
}

}  // namespace

void spatial_mix_last_fwd(const float* x, const int32_t* idx, const ScatterPlanView& plan, const float* weight,
                          const float* scale, const float* shift, const float* w1, const float* b1,
                          const float* w2, const float* b2, float* y, float* grid, float* filtered,
                          const SpatialMixShape& s, Stream st) {
  if (s.B * s.N * s.C == 0) return;
  // The second convolution writes back over `grid` (free by then): `filtered` holds the hidden layer.
  const bool vec = s.C % 4 == 0 && aligned16(x) && aligned16(y) && aligned16(grid) && aligned16(filtered) &&
                   aligned16(scale) && aligned16(shift);
  if (vec)
    launch<4>(x, idx, plan, weight, scale, shift, w1, b1, w2, b2, y, grid, filtered, s, as_cuda(st));
  else
    launch<1>(x, idx, plan, weight, scale, shift, w1, b1, w2, b2, y, grid, filtered, s, as_cuda(st));
}

}  // namespace waffle::kernels::cuda
