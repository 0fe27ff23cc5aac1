// CUDA depth-wise 3x3 convolution (see kernels/conv_dw.h). A block owns one TW x (TY*RPT)
// output tile of one plane: it stages the tile and a one-pixel zero-padded halo in shared
// memory, then each of its TW*TY threads computes RPT vertically adjacent outputs of one
// column, reading (RPT + 2) x 3 staged values. bwd_weight reduces per tile with warp
// shuffles in a fixed order and adds the tile partials per channel in double.
#include <algorithm>

#include "kernels/conv_dw.h"
#include "kernels/cuda/check.cuh"
#include "kernels/cuda/reduce_util.cuh"

namespace waffle::kernels::cuda {
namespace {

struct Tiling {
  int tiles_x, tiles_y;
  int tiles() const { return tiles_x * tiles_y; }
};

// Stages rows h0-HALO .. h0+TH+HALO-1 and columns v0-HALO .. v0+TW+HALO-1 of plane xp (zeros
// outside the plane).
template <int TW, int TH, int NT, int HALO = 1>
__device__ inline void stage_tile(float (&tile)[TH + 2 * HALO][TW + 2 * HALO], const float* xp, int H, int W, int h0,
                                  int v0) {
  for (int e = threadIdx.x; e < (TH + 2 * HALO) * (TW + 2 * HALO); e += NT) {
    const int r = e / (TW + 2 * HALO), q = e % (TW + 2 * HALO);
    const int h = h0 + r - HALO, v = v0 + q - HALO;
    tile[r][q] = (h >= 0 && h < H && v >= 0 && v < W) ? xp[(int64_t)h * W + v] : 0.f;
  }
}

// The RPT vertically adjacent outputs of thread (tx, ty): b + the 3x3 correlation of a staged
// tile with its one-pixel border, reading (RPT + 2) x 3 staged values.
template <int TW, int TH, int RPT>
__device__ inline void correlate_column(const float (&tile)[TH + 2][TW + 2], const float (&k)[9], float b, int tx,
                                        int ty, float (&acc)[RPT]) {
#pragma unroll
  for (int r = 0; r < RPT; ++r) acc[r] = b;
#pragma unroll
  for (int i = 0; i < RPT + 2; ++i) {
    const float a0 = tile[ty * RPT + i][tx], a1 = tile[ty * RPT + i][tx + 1], a2 = tile[ty * RPT + i][tx + 2];
#pragma unroll
    for (int r = 0; r < RPT; ++r) {
      const int ki = i - r;  // kernel row that input row i contributes to output row r
      if (ki >= 0 && ki < 3) acc[r] += k[3 * ki] * a0 + k[3 * ki + 1] * a1 + k[3 * ki + 2] * a2;
    }
  }
}

// Writes those outputs into plane yp where they fall inside it.
template <int RPT>
__device__ inline void store_column(float* yp, const float (&acc)[RPT], int H, int W, int h0, int v0, int tx, int ty) {
  const int v = v0 + tx;
  if (v >= W) return;
#pragma unroll
  for (int r = 0; r < RPT; ++r) {
    const int h = h0 + ty * RPT + r;
    if (h < H) yp[(int64_t)h * W + v] = acc[r];
  }
}

// y = bias + x correlated with w (flip: with w rotated by 180 degrees, for bwd_input).
template <int TW, int TY, int RPT>
__global__ void __launch_bounds__(TW * TY) dw3x3_k(const float* x, const float* w, const float* bias, float* y,
                                                   int64_t planes, int C, int H, int W, int tiles_x, bool flip) {
  constexpr int TH = TY * RPT, NT = TW * TY;
  __shared__ float tile[TH + 2][TW + 2];
  const int tx = threadIdx.x % TW, ty = threadIdx.x / TW;
  const int h0 = (blockIdx.x / tiles_x) * TH, v0 = (blockIdx.x % tiles_x) * TW;
  const int64_t hw = (int64_t)H * W;
  for (int64_t pl = blockIdx.y; pl < planes; pl += gridDim.y) {
    const int c = static_cast<int>(pl % C);
    float k[9];
#pragma unroll
    for (int i = 0; i < 9; ++i) k[i] = w[c * 9 + (flip ? 8 - i : i)];
    const float b = bias ? bias[c] : 0.f;
    __syncthreads();  // the previous plane's tile has been read
    stage_tile<TW, TH, NT>(tile, x + pl * hw, H, W, h0, v0);
    __syncthreads();
    float acc[RPT];
    correlate_column<TW, TH, RPT>(tile, k, b, tx, ty, acc);
    store_column<RPT>(y + pl * hw, acc, H, W, h0, v0, tx, ty);
  }
}

// The spatial mix's filter pair y = dw(relu(dw(x, w1, b1)), w2, b2) in one pass: the tile with
// a two-pixel halo is staged, the hidden layer over the tile plus a one-pixel border is computed
// into shared memory (0 outside the plane: the second convolution's zero padding), and the
// outputs are taken from it exactly as dw3x3_k takes them from its staged tile.
template <int TW, int TY, int RPT>
__global__ void __launch_bounds__(TW * TY) dw3x3_pair_k(const float* x, const float* w1, const float* b1,
                                                        const float* w2, const float* b2, float* y, int64_t planes,
                                                        int C, int H, int W, int tiles_x) {
  constexpr int TH = TY * RPT, NT = TW * TY;
  __shared__ float in[TH + 4][TW + 4];
  __shared__ float mid[TH + 2][TW + 2];
  const int tx = threadIdx.x % TW, ty = threadIdx.x / TW;
  const int h0 = (blockIdx.x / tiles_x) * TH, v0 = (blockIdx.x % tiles_x) * TW;
  const int64_t hw = (int64_t)H * W;
  for (int64_t pl = blockIdx.y; pl < planes; pl += gridDim.y) {
    const int c = static_cast<int>(pl % C);
    float k1[9], k2[9];
#pragma unroll
    for (int i = 0; i < 9; ++i) {
      k1[i] = w1[c * 9 + i];
      k2[i] = w2[c * 9 + i];
    }
    const float bias1 = b1[c];
    __syncthreads();  // the previous plane's tiles have been read
    stage_tile<TW, TH, NT, 2>(in, x + pl * hw, H, W, h0, v0);
    __syncthreads();
    for (int e = threadIdx.x; e < (TH + 2) * (TW + 2); e += NT) {
      const int r = e / (TW + 2), q = e % (TW + 2);
      const int h = h0 + r - 1, v = v0 + q - 1;
      float acc = bias1;
#pragma unroll
      for (int i = 0; i < 3; ++i)
        acc += k1[3 * i] * in[r + i][q] + k1[3 * i + 1] * in[r + i][q + 1] + k1[3 * i + 2] * in[r + i][q + 2];
      mid[r][q] = (h >= 0 && h < H && v >= 0 && v < W) ? fmaxf(acc, 0.f) : 0.f;
    }
    __syncthreads();
    float acc[RPT];
    correlate_column<TW, TH, RPT>(mid, k2, b2[c], tx, ty, acc);
    store_column<RPT>(y + pl * hw, acc, H, W, h0, v0, tx, ty);
  }
}

// Per tile: the 9 tap sums  sum dy[h, v] x[h + i - 1, v + j - 1]  and sum dy, written to
// partial[(c * 10 + t) * P + (b * tiles + tile)], P = B * tiles.
template <int TW, int TY, int RPT>
__global__ void __launch_bounds__(TW * TY) dw3x3_bwd_weight_k(const float* x, const float* dy, double* partial,
                                                              int64_t B, int C, int H, int W, int tiles_x, int tiles) {
  constexpr int TH = TY * RPT, NT = TW * TY, NW = NT / 32;
  __shared__ float tile[TH + 2][TW + 2];
  __shared__ float red[10][NW];
  const int tx = threadIdx.x % TW, ty = threadIdx.x / TW, lane = threadIdx.x & 31, warp = threadIdx.x >> 5;
  const int h0 = (blockIdx.x / tiles_x) * TH, v0 = (blockIdx.x % tiles_x) * TW;
  const int64_t hw = (int64_t)H * W, planes = B * C, P = B * tiles;
  for (int64_t pl = blockIdx.y; pl < planes; pl += gridDim.y) {
    const int64_t b = pl / C;
    const int c = static_cast<int>(pl % C);
    __syncthreads();
    stage_tile<TW, TH, NT>(tile, x + pl * hw, H, W, h0, v0);
    __syncthreads();
    float acc[10];
#pragma unroll
    for (int t = 0; t < 10; ++t) acc[t] = 0.f;
    const int v = v0 + tx;
#pragma unroll
    for (int r = 0; r < RPT; ++r) {
      const int h = h0 + ty * RPT + r;
      const float g = (v < W && h < H) ? dy[pl * hw + (int64_t)h * W + v] : 0.f;
#pragma unroll
      for (int i = 0; i < 3; ++i)
#pragma unroll
        for (int j = 0; j < 3; ++j) acc[3 * i + j] += g * tile[ty * RPT + r + i][tx + j];
      acc[9] += g;
    }
#pragma unroll
    for (int t = 0; t < 10; ++t) {
      const float s = warp_sum(acc[t]);
      if (lane == 0) red[t][warp] = s;
    }
    __syncthreads();
    if (threadIdx.x < 10) {
      float s = 0.f;
      for (int wi = 0; wi < NW; ++wi) s += red[threadIdx.x][wi];
      partial[((int64_t)c * 10 + threadIdx.x) * P + b * tiles + blockIdx.x] = s;
    }
  }
}

// One thread per (channel, tap): the tile partials in order, in double.
__global__ void dw3x3_bwd_weight_finalize_k(const double* partial, int64_t P, int C, float* dw, float* dbias) {
  const int64_t i = blockIdx.x * (int64_t)blockDim.x + threadIdx.x;
  if (i >= (int64_t)C * 10) return;
  const int64_t c = i / 10, t = i % 10;
  double s = 0;
  for (int64_t p = 0; p < P; ++p) s += partial[i * P + p];
  if (t < 9) dw[c * 9 + t] = float(s);
  else if (dbias) dbias[c] = float(s);
}

// Narrow planes (the 250 x 12 grids) get 16-wide tiles so fewer lanes idle.
bool narrow(const ConvDwShape& sh) { return sh.W <= 16; }
constexpr int kWideTW = 32, kWideTY = 8, kWideRPT = 4;     // 32 x 32 tiles
constexpr int kNarrowTW = 16, kNarrowTY = 16, kNarrowRPT = 2;  // 16 x 32 tiles

Tiling tiling(const ConvDwShape& sh) {
  const int tw = narrow(sh) ? kNarrowTW : kWideTW;
  const int th = narrow(sh) ? kNarrowTY * kNarrowRPT : kWideTY * kWideRPT;
  return {static_cast<int>((sh.W + tw - 1) / tw), static_cast<int>((sh.H + th - 1) / th)};
}

void check_shape(const char* op, const ConvDwShape& sh) {
  if (sh.H > (1 << 20) || sh.W > (1 << 20) || sh.C > (1 << 30))
    throw Error(str(op, ": plane ", sh.H, " x ", sh.W, " with ", sh.C,
                    " channels exceeds the CUDA kernel's 32-bit per-plane indexing"));
  const Tiling t = tiling(sh);
  if ((int64_t)t.tiles_x * t.tiles_y > 0x7fffffffLL)
    throw Error(str(op, ": ", sh.H, " x ", sh.W, " needs too many tiles for one grid"));
}

dim3 grid(const ConvDwShape& sh) {
  const Tiling t = tiling(sh);
  return dim3(static_cast<unsigned>(t.tiles()), static_cast<unsigned>(std::min<int64_t>(sh.B * sh.C, 65535)));
}

void correlate(const char* name, const float* x, const float* w, const float* bias, float* y,
               const ConvDwShape& sh, bool flip, Stream s) {
  if (sh.B * sh.C * sh.H * sh.W == 0) return;
  check_shape(name, sh);
  const Tiling t = tiling(sh);
  const int C = (int)sh.C, H = (int)sh.H, W = (int)sh.W;
  if (narrow(sh))
    dw3x3_k<kNarrowTW, kNarrowTY, kNarrowRPT><<<grid(sh), kNarrowTW * kNarrowTY, 0, as_cuda(s)>>>(
        x, w, bias, y, sh.B * sh.C, C, H, W, t.tiles_x, flip);
  else
    dw3x3_k<kWideTW, kWideTY, kWideRPT><<<grid(sh), kWideTW * kWideTY, 0, as_cuda(s)>>>(
        x, w, bias, y, sh.B * sh.C, C, H, W, t.tiles_x, flip);
  WAFFLE_CUDA_LAUNCH_CHECK(name);
}

}  // namespace

void conv_dw3x3_fwd(const float* x, const float* w, const float* bias, float* y, const ConvDwShape& sh, Stream s) {
  correlate("conv_dw3x3_fwd", x, w, bias, y, sh, false, s);
}

void conv_dw3x3_bwd_input(const float* dy, const float* w, float* dx, const ConvDwShape& sh, Stream s) {
  correlate("conv_dw3x3_bwd_input", dy, w, nullptr, dx, sh, true, s);
}

void conv_dw3x3_pair_fwd(const float* x, const float* w1, const float* b1, const float* w2, const float* b2,
                         float* y, const ConvDwShape& sh, Stream s) {
  if (sh.B * sh.C * sh.H * sh.W == 0) return;
  check_shape("conv_dw3x3_pair_fwd", sh);
  const Tiling t = tiling(sh);
  const int C = (int)sh.C, H = (int)sh.H, W = (int)sh.W;
  if (narrow(sh))
    dw3x3_pair_k<kNarrowTW, kNarrowTY, kNarrowRPT><<<grid(sh), kNarrowTW * kNarrowTY, 0, as_cuda(s)>>>(
        x, w1, b1, w2, b2, y, sh.B * sh.C, C, H, W, t.tiles_x);
  else
    dw3x3_pair_k<kWideTW, kWideTY, kWideRPT><<<grid(sh), kWideTW * kWideTY, 0, as_cuda(s)>>>(
        x, w1, b1, w2, b2, y, sh.B * sh.C, C, H, W, t.tiles_x);
  WAFFLE_CUDA_LAUNCH_CHECK("conv_dw3x3_pair_fwd");
}

int64_t conv_dw3x3_workspace_doubles(const ConvDwShape& sh) {
  return sh.C * 10 * sh.B * static_cast<int64_t>(tiling(sh).tiles());
}

void conv_dw3x3_bwd_weight(const float* x, const float* dy, float* dw, float* dbias, const ConvDwShape& sh,
                           double* workspace, Stream s) {
  if (sh.C == 0) return;
  const Tiling t = tiling(sh);
  const int64_t P = sh.B * t.tiles();
  if (P == 0) {  // no positions: the sums are empty
    WAFFLE_CUDA_CHECK(cudaMemsetAsync(dw, 0, sizeof(float) * sh.C * 9, as_cuda(s)));
    if (dbias) WAFFLE_CUDA_CHECK(cudaMemsetAsync(dbias, 0, sizeof(float) * sh.C, as_cuda(s)));
    return;
  }
  check_shape("conv_dw3x3_bwd_weight", sh);
  const int C = (int)sh.C, H = (int)sh.H, W = (int)sh.W;
  if (narrow(sh))
    dw3x3_bwd_weight_k<kNarrowTW, kNarrowTY, kNarrowRPT><<<grid(sh), kNarrowTW * kNarrowTY, 0, as_cuda(s)>>>(
        x, dy, workspace, sh.B, C, H, W, t.tiles_x, t.tiles());
  else
    dw3x3_bwd_weight_k<kWideTW, kWideTY, kWideRPT><<<grid(sh), kWideTW * kWideTY, 0, as_cuda(s)>>>(
        x, dy, workspace, sh.B, C, H, W, t.tiles_x, t.tiles());
  WAFFLE_CUDA_LAUNCH_CHECK("conv_dw3x3_bwd_weight");
  dw3x3_bwd_weight_finalize_k<<<grid_for(sh.C * 10, 256), 256, 0, as_cuda(s)>>>(workspace, P, C, dw, dbias);
  WAFFLE_CUDA_LAUNCH_CHECK("conv_dw3x3_bwd_weight_finalize");
}

}  // namespace waffle::kernels::cuda
