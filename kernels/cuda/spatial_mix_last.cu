// CUDA channels-last spatial mix (see kernels/fused_last.h): four bandwidth-bound passes over
// x [B, N, C] and the grids [B, H, W, C], consecutive threads on consecutive channels (16-byte
// vectors when C allows: 4 floats or 8 halves; 2 in the convolutions), so every access is a
// coalesced row segment:
//   1. scatter_affine_last: a warp per occupied cell sums its plan segment of w * (x * scale + shift);
//   2. dw3x3_pair_last: both convolutions and the ReLU, a sliding window along each row;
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
constexpr int64_t kMaxBlocks = 4096;  // grid-stride beyond

// V consecutive elements of storage type T to and from fp32 registers, in one access of
// V * sizeof(T) bytes (p aligned to it): float x 1, 2, 4 or half x 1, 2, 8.
template <class T, int V>
__device__ __forceinline__ void load(const T* p, float (&v)[V]) {
  if constexpr (V == 1) {
    v[0] = static_cast<float>(p[0]);
  } else if constexpr (sizeof(T) == 4 && V == 2) {
    const float2 q = *reinterpret_cast<const float2*>(p);
    v[0] = q.x, v[1] = q.y;
  } else if constexpr (sizeof(T) == 4) {
    static_assert(V == 4);
    const float4 q = *reinterpret_cast<const float4*>(p);
    v[0] = q.x, v[1] = q.y, v[2] = q.z, v[3] = q.w;
  } else if constexpr (V == 2) {
    const float2 f = __half22float2(*reinterpret_cast<const __half2*>(p));
    v[0] = f.x, v[1] = f.y;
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
  } else if constexpr (sizeof(T) == 4 && V == 2) {
    *reinterpret_cast<float2*>(p) = make_float2(v[0], v[1]);
  } else if constexpr (sizeof(T) == 4) {
    *reinterpret_cast<float4*>(p) = make_float4(v[0], v[1], v[2], v[3]);
  } else if constexpr (V == 2) {
    *reinterpret_cast<__half2*>(p) = __floats2half2_rn(v[0], v[1]);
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
    if (beg == end) continue;  // an empty cell is never read (see dw3x3_pair_last_k): not written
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

// Sparsity: the grid is zero at empty cells, and the gather reads the result only at occupied
// ones. So the scatter writes occupied cells only, this kernel reads an input cell only if it is
// occupied (else 0, from the plan's offsets, without touching memory), skips runs without an
// occupied cell and stores occupied cells only: both grids are touched in proportion to the
// occupied cells, and their other cells stay unwritten.
// Both depth-wise convolutions and the ReLU in one pass, out = dw(relu(dw(in, w1, b1)), w2, b2):
// a thread takes V channels of a run of cells along a row (pair_run) and slides a window along it,
// holding in registers the 5 input rows x 3 columns and the 3 hidden rows x 3 columns around
// the current column, so each step loads one new input column (5 cells) and computes one
// hidden column (3 cells, the hidden layer never stored) and one output cell. Zero padding:
// inputs outside the plane read 0; hidden cells outside it are 0 (the second convolution's
// padding), not relu(b1). Taps are summed by rows as the CPU kernels sum them.
constexpr int kPairThreads = 128;
// Cells per thread along a row: 16 (each step loads 5 cells, the run's start 10 more), or 4 where
// 16 would leave too few blocks to fill the GPU (the 250 x 12 planes: 250 blocks).
int pair_run(int64_t B, int64_t H, int64_t W) { return B * H * ((W + 15) / 16) >= 2048 ? 16 : 4; }

template <class T, int V>
__global__ void __launch_bounds__(kPairThreads, 4) dw3x3_pair_last_k(const T* __restrict__ in, const int32_t* __restrict__ offsets,
                                                                  const float* __restrict__ w1,
                                                                  const float* __restrict__ b1,
                                                                  const float* __restrict__ w2,
                                                                  const float* __restrict__ b2, T* __restrict__ out,
                                                                  int H, int W, int C, int run_len) {
  const int runs = (W + run_len - 1) / run_len, run = blockIdx.x % runs, h = (blockIdx.x / runs) % H;
  const int64_t b = blockIdx.x / (runs * H);
  const int v0 = run * run_len, v1 = min(v0 + run_len, W);
  const T* plane = in + b * H * W * C;
  T* oplane = out + b * H * W * C;
  const int32_t* occ = offsets + b * H * W;  // cell i holds points iff occ[i + 1] > occ[i]
  auto occupied = [&](int hh, int col) {
    const int i = hh * W + col;
    return occ[i + 1] > occ[i];
  };
  bool any = false;  // the gather reads only occupied cells: a run without one is not needed
  for (int v = v0; v < v1; ++v) any |= occupied(h, v);
  if (!any) return;
  for (int c = threadIdx.x * V; c < C; c += kPairThreads * V) {
    float k1[9][V], k2[9][V], c1[V], c2[V];
#pragma unroll
    for (int i = 0; i < V; ++i) {
      c1[i] = b1[c + i], c2[i] = b2[c + i];
#pragma unroll
      for (int t = 0; t < 9; ++t) k1[t][i] = w1[(c + i) * 9 + t], k2[t][i] = w2[(c + i) * 9 + t];
    }
    float x[5][3][V];        // input rows h-2..h+2 at columns q-1, q, q+1 (q: the hidden column)
    float next[5][V];         // column q+2, loaded a step ahead so its latency overlaps a step's math
    float hid[3][3][V] = {};  // hidden rows h-1..h+1 at columns q-2, q-1, q
    auto load_column = [&](int col, float (&dst)[5][V]) {
#pragma unroll
      for (int r = 0; r < 5; ++r) {
        const int hh = h - 2 + r;
        if (hh >= 0 && hh < H && col >= 0 && col < W && occupied(hh, col)) {
          load<T, V>(plane + (int64_t(hh) * W + col) * C + c, dst[r]);
        } else {
#pragma unroll
          for (int i = 0; i < V; ++i) dst[r][i] = 0.f;
        }
      }
    };
    load_column(v0 - 2, next);
#pragma unroll
    for (int r = 0; r < 5; ++r)
#pragma unroll
      for (int i = 0; i < V; ++i) x[r][0][i] = next[r][i];
    load_column(v0 - 1, next);
#pragma unroll
    for (int r = 0; r < 5; ++r)
#pragma unroll
      for (int i = 0; i < V; ++i) x[r][1][i] = next[r][i];
    load_column(v0, next);
    for (int q = v0 - 1; q <= v1; ++q) {
#pragma unroll
      for (int r = 0; r < 5; ++r)
#pragma unroll
        for (int i = 0; i < V; ++i) x[r][2][i] = next[r][i];
      if (q < v1) load_column(q + 2, next);  // the last step (q = v1) needs no column q + 2
#pragma unroll
      for (int r = 0; r < 3; ++r) {
        const int hr = h - 1 + r;
        const bool inside = hr >= 0 && hr < H && q >= 0 && q < W;
#pragma unroll
        for (int i = 0; i < V; ++i) {
          hid[r][0][i] = hid[r][1][i];
          hid[r][1][i] = hid[r][2][i];
          float acc = c1[i];
#pragma unroll
          for (int dr = 0; dr < 3; ++dr) {
            float row = 0.f;
#pragma unroll
            for (int dc = 0; dc < 3; ++dc) row += k1[dr * 3 + dc][i] * x[r + dr][dc][i];
            acc += row;
          }
          hid[r][2][i] = inside ? fmaxf(acc, 0.f) : 0.f;
        }
      }
      if (q - 1 >= v0 && occupied(h, q - 1)) {  // the output cell (h, q - 1): hidden columns q-2, q-1, q
        float o[V];
#pragma unroll
        for (int i = 0; i < V; ++i) {
          float acc = c2[i];
#pragma unroll
          for (int dr = 0; dr < 3; ++dr) {
            float row = 0.f;
#pragma unroll
            for (int dc = 0; dc < 3; ++dc) row += k2[dr * 3 + dc][i] * hid[dr][dc][i];
            acc += row;
          }
          o[i] = acc;
        }
        store<T, V>(oplane + (int64_t(h) * W + (q - 1)) * C + c, o);
      }
#pragma unroll
      for (int r = 0; r < 5; ++r)
#pragma unroll
        for (int i = 0; i < V; ++i) x[r][0][i] = x[r][1][i], x[r][1][i] = x[r][2][i];
    }
  }
}

// I: the index type of the flat loop (32-bit when B * N * C / V fits: cheaper divisions).
template <class T, int V, class I>
__global__ void __launch_bounds__(kThreads) gather_add_last_k(const T* __restrict__ filtered,
                                                              const int32_t* __restrict__ idx,
                                                              const T* __restrict__ x, T* __restrict__ y, I N,
                                                              I cells, I C, I total) {
  const I CV = C / V;
  for (I e = blockIdx.x * (I)kThreads + threadIdx.x; e < total; e += (I)gridDim.x * kThreads) {
    const I p = e / CV, c = (e - p * CV) * V, b = p / N;
    float f[V], xv[V];
    load<T, V>(filtered + (int64_t(b) * cells + idx[p]) * C + c, f);
    load<T, V>(x + int64_t(p) * C + c, xv);
#pragma unroll
    for (int i = 0; i < V; ++i) xv[i] += f[i];
    store<T, V>(y + int64_t(p) * C + c, xv);
  }
}

template <class T, int V>
void launch(const T* x, const int32_t* idx, const ScatterPlanView& plan, const float* weight, const float* scale,
            const float* shift, const float* w1, const float* b1, const float* w2, const float* b2, T* y, T* grid,
            T* filtered, const SpatialMixShape& s, cudaStream_t st) {
  const int64_t cells = s.H * s.W, total = s.B * s.N * (s.C / V);
  scatter_affine_last_k<T, V><<<grid_for(s.B * cells * 32, kThreads, kMaxBlocks), kThreads, 0, st>>>(
      x, plan, weight, scale, shift, grid, s.C);
  WAFFLE_CUDA_LAUNCH_CHECK("scatter_affine_last");
  // The pair kernel's vectors: 2 channels (its window of 33 vectors must stay in registers).
  constexpr int PV = V == 1 ? 1 : 2;
  const int run_len = pair_run(s.B, s.H, s.W);
  const int64_t pair_blocks = s.B * s.H * ((s.W + run_len - 1) / run_len);
  WAFFLE_CHECK(pair_blocks < (int64_t(1) << 31) && s.C < (int64_t(1) << 31) && s.W < (int64_t(1) << 30),
               "spatial_mix (CUDA, channels-last): a ", s.B, " x ", s.H, " x ", s.W, " x ", s.C, " grid exceeds the kernels' index range");
  dw3x3_pair_last_k<T, PV><<<static_cast<unsigned>(pair_blocks), kPairThreads, 0, st>>>(
      grid, plan.offsets, w1, b1, w2, b2, filtered, static_cast<int>(s.H), static_cast<int>(s.W), static_cast<int>(s.C), run_len);
  WAFFLE_CUDA_LAUNCH_CHECK("dw3x3_pair_last");
  const unsigned blocks = grid_for(total, kThreads, kMaxBlocks);
  if (total < (int64_t(1) << 31) && s.B * cells < (int64_t(1) << 31))
    gather_add_last_k<T, V, uint32_t><<<blocks, kThreads, 0, st>>>(filtered, idx, x, y, s.N, cells, s.C, total);
  else
    gather_add_last_k<T, V, int64_t><<<blocks, kThreads, 0, st>>>(filtered, idx, x, y, s.N, cells, s.C, total);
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
