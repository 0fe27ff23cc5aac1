// CUDA channels-last spatial mix (see kernels/fused_last.h): four bandwidth-bound passes over
// x [B, N, C] and the grids [B, H, W, C], consecutive threads on consecutive channels (16-byte
// vectors when C allows: 4 floats or 8 halves), so every access is a coalesced row segment:
//   1. scatter_affine_last: a warp per cell sums its plan segment of w * (x * scale + shift);
//   2. dw3x3_last (twice): a thread per cell and V channels, its 9 taps read from L1/L2;
//   3. gather_add_last: a thread per point and V channels, y = x + filtered[cell].
// Storage is float or half (Storage::F16: tokens and grids rounded to fp16 once per pass);
// arithmetic is fp32. Every output element is summed by one thread in a fixed order: bitwise
// reproducible.
#include <cuda_fp16.h>

#include "kernels/cuda/check.cuh"
#include "kernels/fused_last.h"
#include "kernels/index.h"

namespace waffle::kernels::cuda {
namespace {

constexpr int kThreads = 256;
constexpr int64_t kMaxBlocks = 4096;  // grid-stride beyond: a thread keeps its channels (see dw3x3)

// V consecutive elements of storage type T to and from fp32 registers; p is V-aligned when V > 1.
template <class T, int V>
__device__ __forceinline__ void load(const T* p, float (&v)[V]) {
  if constexpr (V == 1) {
    v[0] = static_cast<float>(p[0]);
  } else if constexpr (sizeof(T) == 4) {
    static_assert(V == 4);
    const float4 q = *reinterpret_cast<const float4*>(p);
    v[0] = q.x, v[1] = q.y, v[2] = q.z, v[3] = q.w;
  } else {
    static_assert(V == 8);
    const uint4 q = *reinterpret_cast<const uint4*>(p);
    const __half2* h = reinterpret_cast<const __half2*>(&q);
#pragma unroll
    for (int i = 0; i < 4; ++i) {
      const float2 f = __half22float2(h[i]);
      v[2 * i] = f.x, v[2 * i + 1] = f.y;
    }
  }
}
template <class T, int V>
__device__ __forceinline__ void store(T* p, const float (&v)[V]) {
  if constexpr (V == 1) {
    p[0] = static_cast<T>(v[0]);
  } else if constexpr (sizeof(T) == 4) {
    *reinterpret_cast<float4*>(p) = make_float4(v[0], v[1], v[2], v[3]);
  } else {
    uint4 q;
    __half2* h = reinterpret_cast<__half2*>(&q);
#pragma unroll
    for (int i = 0; i < 4; ++i) h[i] = __floats2half2_rn(v[2 * i], v[2 * i + 1]);
    *reinterpret_cast<uint4*>(p) = q;
  }
}

template <class T, int V>
__global__ void __launch_bounds__(kThreads) scatter_affine_last_k(const T* __restrict__ x, ScatterPlanView plan,
                                                                  const float* __restrict__ w,
                                                                  const float* __restrict__ scale,
                                                                  const float* __restrict__ shift,
                                                                  T* __restrict__ grid, int64_t C) {
  const int lane = threadIdx.x & 31;
  const int64_t keys = plan.B * plan.cells, warps = (int64_t)gridDim.x * (kThreads / 32);
  for (int64_t key = (blockIdx.x * (int64_t)kThreads + threadIdx.x) / 32; key < keys; key += warps) {
    const int64_t b = key / plan.cells;
    const int32_t beg = plan.offsets[key], end = plan.offsets[key + 1];
    const T* xb = x + b * plan.N * C;
    const float* wb = w + b * plan.N;
    for (int64_t c = lane * V; c < C; c += 32 * V) {
      float sc[V], sh[V], acc[V] = {}, v[V];
#pragma unroll
      for (int i = 0; i < V; ++i) sc[i] = scale[c + i], sh[i] = shift[c + i];
      for (int32_t k = beg; k < end; ++k) {
        const int32_t n = plan.order[k];
        const float wt = wb[n];
        load<T, V>(xb + n * C + c, v);
#pragma unroll
        for (int i = 0; i < V; ++i) acc[i] += wt * (v[i] * sc[i] + sh[i]);
      }
      store<T, V>(grid + key * C + c, acc);
    }
  }
}

// A thread per (cell, V channels). The grid-stride step is a multiple of C / V whenever C / V
// divides kThreads (C = 256: 64 or 32), so a thread keeps its channels and loads their taps once.
template <bool kRelu, class T, int V>
__global__ void __launch_bounds__(kThreads) dw3x3_last_k(const T* __restrict__ in, const float* __restrict__ w,
                                                         const float* __restrict__ bias, T* __restrict__ out,
                                                         int64_t B, int64_t H, int64_t W, int64_t C) {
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
    float acc[V], tap[V];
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
          load<T, V>(in + (cell + (r - 1) * W + (q - 1)) * C + c, tap);
#pragma unroll
          for (int i = 0; i < V; ++i) row[i] += k[r * 3 + q][i] * tap[i];
        }
      }
#pragma unroll
      for (int i = 0; i < V; ++i) acc[i] += row[i];
    }
    if (kRelu) {
#pragma unroll
      for (int i = 0; i < V; ++i) acc[i] = fmaxf(acc[i], 0.f);
    }
    store<T, V>(out + cell * C + c, acc);
  }
}

template <class T, int V>
__global__ void __launch_bounds__(kThreads) gather_add_last_k(const T* __restrict__ filtered,
                                                              const int32_t* __restrict__ idx,
                                                              const T* __restrict__ x, T* __restrict__ y,
                                                              int64_t B, int64_t N, int64_t cells, int64_t C) {
  const int64_t CV = C / V, total = B * N * CV;
  for (int64_t e = blockIdx.x * (int64_t)kThreads + threadIdx.x; e < total; e += (int64_t)gridDim.x * kThreads) {
    const int64_t p = e / CV, c = (e % CV) * V, b = p / N;
    float f[V], xv[V];
    load<T, V>(filtered + (b * cells + idx[p]) * C + c, f);
    load<T, V>(x + p * C + c, xv);
#pragma unroll
    for (int i = 0; i < V; ++i) xv[i] += f[i];
    store<T, V>(y + p * C + c, xv);
  }
}

bool aligned16(const void* p) { return reinterpret_cast<uintptr_t>(p) % 16 == 0; }

template <class T, int V>
void launch(const T* x, const int32_t* idx, const ScatterPlanView& plan, const float* weight, const float* scale,
            const float* shift, const float* w1, const float* b1, const float* w2, const float* b2, T* y, T* grid,
            T* filtered, const SpatialMixShape& s, cudaStream_t st) {
  const int64_t cells = s.H * s.W, CV = s.C / V;
  scatter_affine_last_k<T, V><<<grid_for(s.B * cells * 32, kThreads, kMaxBlocks), kThreads, 0, st>>>(
      x, plan, weight, scale, shift, grid, s.C);
  WAFFLE_CUDA_LAUNCH_CHECK("scatter_affine_last");
  const unsigned conv_blocks = grid_for(s.B * cells * CV, kThreads, kMaxBlocks);
  // The second convolution writes back over `grid` (free by then): `filtered` holds the hidden layer.
  dw3x3_last_k<true, T, V><<<conv_blocks, kThreads, 0, st>>>(grid, w1, b1, filtered, s.B, s.H, s.W, s.C);
  WAFFLE_CUDA_LAUNCH_CHECK("dw3x3_last");
  dw3x3_last_k<false, T, V><<<conv_blocks, kThreads, 0, st>>>(filtered, w2, b2, grid, s.B, s.H, s.W, s.C);
  WAFFLE_CUDA_LAUNCH_CHECK("dw3x3_last");
  gather_add_last_k<T, V><<<grid_for(s.B * s.N * CV, kThreads, kMaxBlocks), kThreads, 0, st>>>(grid, idx, x, y, s.B,
                                                                                                s.N, cells, s.C);
  WAFFLE_CUDA_LAUNCH_CHECK("gather_add_last");
}

template <class T>
void dispatch(const T* x, const int32_t* idx, const ScatterPlanView& plan, const float* weight, const float* scale,
              const float* shift, const float* w1, const float* b1, const float* w2, const float* b2, T* y, T* grid,
              T* filtered, const SpatialMixShape& s, cudaStream_t st) {
  constexpr int V = 16 / sizeof(T);
  const bool vec = s.C % V == 0 && aligned16(x) && aligned16(y) && aligned16(grid) && aligned16(filtered);
  if (vec)
    launch<T, V>(x, idx, plan, weight, scale, shift, w1, b1, w2, b2, y, grid, filtered, s, st);
  else
    launch<T, 1>(x, idx, plan, weight, scale, shift, w1, b1, w2, b2, y, grid, filtered, s, st);
}

}  // namespace

void spatial_mix_last_fwd(const float* x, const int32_t* idx, const ScatterPlanView& plan, const float* weight,
                          const float* scale, const float* shift, const float* w1, const float* b1,
                          const float* w2, const float* b2, float* y, float* grid, float* filtered,
                          const SpatialMixShape& s, Stream st) {
  if (s.B * s.N * s.C == 0) return;
  dispatch(x, idx, plan, weight, scale, shift, w1, b1, w2, b2, y, grid, filtered, s, as_cuda(st));
}

void spatial_mix_last_fwd_f16(const void* x, const int32_t* idx, const ScatterPlanView& plan, const float* weight,
                              const float* scale, const float* shift, const float* w1, const float* b1,
                              const float* w2, const float* b2, void* y, void* grid, void* filtered,
                              const SpatialMixShape& s, Stream st) {
  if (s.B * s.N * s.C == 0) return;
  dispatch(static_cast<const __half*>(x), idx, plan, weight, scale, shift, w1, b1, w2, b2, static_cast<__half*>(y),
           static_cast<__half*>(grid), static_cast<__half*>(filtered), s, as_cuda(st));
}

}  // namespace waffle::kernels::cuda
