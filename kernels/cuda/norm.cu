// CUDA batch norm and layer norm (see kernels/norm.h). No atomics: per-channel sums go
// through channel_partial_k (one block per (chunk, channel), double accumulators, a fixed
// block tree) and a finalize kernel that adds the chunk partials in order, so every run gives
// the same bits. The number of chunks depends only on the shape.
#include <algorithm>

#include "kernels/cuda/check.cuh"
#include "kernels/cuda/reduce_util.cuh"
#include "kernels/norm.h"

namespace waffle::kernels::cuda {
namespace {

constexpr int kThreads = 256;
constexpr int64_t kChunk = 8192;    // target elements per partial-sum block
constexpr int64_t kMaxParts = 128;  // chunks per channel at most
constexpr int kCoef = 4;            // per-channel coefficients kept in the workspace

int64_t parts_for(int64_t M) { return std::clamp<int64_t>((M + kChunk - 1) / kChunk, 1, kMaxParts); }

// ---- per-channel partial sums of two terms over x [B, C, S] ----
// Term::setup(c) runs once per thread; Term::add(i, col, a0, a1) adds element i (flat index)
// at column col = b*S + s.
template <class Term>
__global__ void channel_partial_k(Term term, int64_t B, int64_t C, int64_t S, int64_t parts,
                                  double* partial) {
  const int64_t p = blockIdx.x, c = blockIdx.y, M = B * S;
  const int64_t chunk = (M + parts - 1) / parts;
  const int64_t start = p * chunk, end = min(start + chunk, M);
  double a0 = 0, a1 = 0;
  term.setup(c);
  if (start < end) {
    for (int64_t b = start / S; b < B && b * S < end; ++b) {
      const int64_t lo = max(start, b * S) - b * S, hi = min(end, (b + 1) * S) - b * S;
      const int64_t base = (b * C + c) * S;
#pragma unroll 4  // loads in flight: the pass ran at ~45 % of HBM's rate
      for (int64_t s = lo + threadIdx.x; s < hi; s += blockDim.x) term.add(base + s, b * S + s, a0, a1);
    }
  }
  a0 = block_sum(a0);
  a1 = block_sum(a1);
  if (threadIdx.x == 0) {
    partial[(c * parts + p) * 2] = a0;
    partial[(c * parts + p) * 2 + 1] = a1;
  }
}

// Batch statistics, shifted by the channel's first element so that E[d^2] - E[d]^2 does not
// cancel when the data sit far from zero.
struct StatsTerm {
  const float* x;
  int64_t S;
  double shift;
  __device__ void setup(int64_t c) { shift = x[c * S]; }
  __device__ void add(int64_t i, int64_t, double& a0, double& a1) const {
    const double d = double(x[i]) - shift;
    a0 += d;
    a1 += d * d;
  }
};
// sum dy and sum dy (x - mean) for batch norm backward.
struct BnGradTerm {
  const float* x;
  const float* dy;
  const float* mean;
  double m;
  __device__ void setup(int64_t c) { m = mean[c]; }
  __device__ void add(int64_t i, int64_t, double& a0, double& a1) const {
    const double g = dy[i];
    a0 += g;
    a1 += g * (double(x[i]) - m);
  }
};
// sum dy and sum dy xhat for layer norm's weight and bias, xhat with per-column statistics.
struct LnGradTerm {
  const float* x;
  const float* dy;
  const float* mean;
  const float* rstd;
  __device__ void setup(int64_t) {}
  __device__ void add(int64_t i, int64_t col, double& a0, double& a1) const {
    const double g = dy[i];
    a0 += g;
    a1 += g * (double(x[i]) - double(mean[col])) * double(rstd[col]);
  }
};

template <class Term>
void launch_partial(const Term& t, int64_t B, int64_t C, int64_t S, int64_t parts, double* partial,
                    Stream st) {
  dim3 grid(static_cast<unsigned>(parts), static_cast<unsigned>(C));
  channel_partial_k<<<grid, kThreads, 0, as_cuda(st)>>>(t, B, C, S, parts, partial);
  WAFFLE_CUDA_LAUNCH_CHECK("channel_partial");
}

__device__ inline void sum_parts(const double* partial, int64_t c, int64_t parts, double& a0, double& a1) {
  a0 = 0;
  a1 = 0;
  for (int64_t p = 0; p < parts; ++p) {
    a0 += partial[(c * parts + p) * 2];
    a1 += partial[(c * parts + p) * 2 + 1];
  }
}

// ---- batch norm ----
// One thread per channel: statistics, running-stat update, and coef = (mean, scale, shift).
__global__ void bn_fwd_finalize_k(const double* partial, int64_t parts, const float* x,
                                  const float* weight, const float* bias, float* running_mean,
                                  float* running_var, float* save_mean, float* save_invstd,
                                  double* coef, BatchNormParams p) {
  const int64_t c = blockIdx.x * (int64_t)blockDim.x + threadIdx.x;
  if (c >= p.C) return;
  const double M = double(p.B * p.S);
  double mean, invstd;
  if (p.training) {
    double s1, s2;
    sum_parts(partial, c, parts, s1, s2);
    const double dm = s1 / M;
    const double var = fmax(s2 / M - dm * dm, 0.0);
    mean = double(x[c * p.S]) + dm;
    invstd = 1.0 / sqrt(var + p.eps);
    if (running_mean) running_mean[c] = float((1 - p.momentum) * double(running_mean[c]) + p.momentum * mean);
    if (running_var && M > 1)
      running_var[c] = float((1 - p.momentum) * double(running_var[c]) + p.momentum * var * M / (M - 1));
  } else {
    mean = running_mean[c];
    invstd = 1.0 / sqrt(double(running_var[c]) + p.eps);
  }
  save_mean[c] = float(mean);
  save_invstd[c] = float(invstd);
  coef[c * kCoef + 0] = float(mean);
  coef[c * kCoef + 1] = (weight ? double(weight[c]) : 1.0) * invstd;
  coef[c * kCoef + 2] = bias ? double(bias[c]) : 0.0;
}

__global__ void bn_fwd_apply_k(const float* x, const double* coef, float* y, int64_t C, int64_t S, int64_t rows) {
  for (int64_t r = blockIdx.y; r < rows; r += gridDim.y) {
    const int64_t c = r % C;
    const float mean = float(coef[c * kCoef]), scale = float(coef[c * kCoef + 1]), shift = float(coef[c * kCoef + 2]);
    const float* xr = x + r * S;
    float* yr = y + r * S;
#pragma unroll 4
    for (int64_t s = blockIdx.x * (int64_t)blockDim.x + threadIdx.x; s < S; s += (int64_t)gridDim.x * blockDim.x)
      yr[s] = fmaf(xr[s] - mean, scale, shift);
  }
}

// One thread per channel: dweight, dbias and coef = (mean, k, a, q) for
// dx = k (dy - a - (x - mean) q).
__global__ void bn_bwd_finalize_k(const double* partial, int64_t parts, bool have_sums,
                                  const float* weight, const float* save_mean,
                                  const float* save_invstd, float* dweight, float* dbias,
                                  double* coef, BatchNormParams p) {
  const int64_t c = blockIdx.x * (int64_t)blockDim.x + threadIdx.x;
  if (c >= p.C) return;
  const double M = double(p.B * p.S), invstd = save_invstd[c];
  double sdy = 0, sdy_xc = 0;
  if (have_sums) sum_parts(partial, c, parts, sdy, sdy_xc);
  const double sdy_xhat = sdy_xc * invstd;
  if (dweight) dweight[c] = float(sdy_xhat);
  if (dbias) dbias[c] = float(sdy);
  coef[c * kCoef + 0] = save_mean[c];
  coef[c * kCoef + 1] = (weight ? double(weight[c]) : 1.0) * invstd;
  coef[c * kCoef + 2] = p.training ? sdy / M : 0.0;
  coef[c * kCoef + 3] = p.training ? sdy_xhat / M * invstd : 0.0;
}

__global__ void bn_bwd_apply_k(const float* x, const float* dy, const double* coef, float* dx, int64_t C,
                               int64_t S, int64_t rows) {
  for (int64_t r = blockIdx.y; r < rows; r += gridDim.y) {
    const int64_t c = r % C;
    const float mean = float(coef[c * kCoef]), k = float(coef[c * kCoef + 1]);
    const float a = float(coef[c * kCoef + 2]), q = float(coef[c * kCoef + 3]);
    const int64_t off = r * S;
#pragma unroll 4
    for (int64_t s = blockIdx.x * (int64_t)blockDim.x + threadIdx.x; s < S; s += (int64_t)gridDim.x * blockDim.x)
      dx[off + s] = k * (dy[off + s] - a - (x[off + s] - mean) * q);
  }
}

// Rows along y, ~8 elements a thread along x: the row's coefficients and the index arithmetic
// paid once for several elements (one element a thread ran at half the bandwidth).
dim3 rows_grid(int64_t S, int64_t rows) {
  const int64_t gx = std::clamp<int64_t>((S + 8 * kThreads - 1) / (8 * kThreads), 1, 1024);
  const int64_t gy = std::clamp<int64_t>(rows, 1, 65535);
  return dim3(static_cast<unsigned>(gx), static_cast<unsigned>(gy));
}

void check_channels(const char* op, int64_t C) {
  if (C > 65535)
    throw Error(str(op, ": ", C, " channels exceed the CUDA kernel's limit of 65535 (grid y)"));
}

// ---- layer norm ----
// A block covers 32 consecutive columns (b, n) (lanes: coalesced rows) with 8 warps, warp g
// taking channels g, g + 8, ...; the 8 partial sums of a column are added in order through
// shared memory, so the result is fixed for a given shape.
constexpr int kLnCols = 32, kLnGroups = kThreads / kLnCols;

__global__ void __launch_bounds__(kThreads) ln_fwd_k(const float* x, const float* weight, const float* bias,
                                                      float* y, float* save_mean, float* save_rstd, LayerNormParams p) {
  __shared__ double red[2][kLnGroups][kLnCols];
  __shared__ float stat[2][kLnCols];
  const int tx = threadIdx.x % kLnCols, ty = threadIdx.x / kLnCols;
  const int64_t cols = p.B * p.N;
  for (int64_t col0 = blockIdx.x * (int64_t)kLnCols; col0 < cols; col0 += (int64_t)gridDim.x * kLnCols) {
    const int64_t i = col0 + tx;
    const bool valid = i < cols;
    const int64_t b = valid ? i / p.N : 0, base = valid ? b * p.C * p.N + (i - b * p.N) : 0;
    // Shifted by the column's first channel so that E[d^2] - E[d]^2 does not cancel.
    const double shift = valid ? x[base] : 0.0;
    double s1 = 0, s2 = 0;
    if (valid)
      for (int64_t c = ty; c < p.C; c += kLnGroups) {
        const double d = double(x[base + c * p.N]) - shift;
        s1 += d;
        s2 += d * d;
      }
    red[0][ty][tx] = s1;
    red[1][ty][tx] = s2;
    __syncthreads();
    if (ty == 0 && valid) {
      double t1 = 0, t2 = 0;
      for (int g = 0; g < kLnGroups; ++g) {
        t1 += red[0][g][tx];
        t2 += red[1][g][tx];
      }
      const double dm = t1 / double(p.C), var = fmax(t2 / double(p.C) - dm * dm, 0.0);
      const float mean = float(shift + dm), rstd = float(1.0 / sqrt(var + p.eps));
      stat[0][tx] = mean;
      stat[1][tx] = rstd;
      save_mean[i] = mean;
      save_rstd[i] = rstd;
    }
    __syncthreads();
    if (valid) {
      const float mean = stat[0][tx], rstd = stat[1][tx];
      for (int64_t c = ty; c < p.C; c += kLnGroups) {
        const float w = weight ? weight[c] : 1.f, sh = bias ? bias[c] : 0.f;
        y[base + c * p.N] = fmaf((x[base + c * p.N] - mean) * rstd, w, sh);
      }
    }
    __syncthreads();  // red and stat are reused by the next columns
  }
}

// dx = rstd (g - mean_c(g) - xhat mean_c(g xhat)), g = dy * weight; same block layout.
__global__ void __launch_bounds__(kThreads) ln_bwd_input_k(const float* x, const float* dy, const float* weight,
                                                            const float* save_mean, const float* save_rstd, float* dx,
                                                            LayerNormParams p) {
  __shared__ double red[2][kLnGroups][kLnCols];
  __shared__ float stat[2][kLnCols];
  const int tx = threadIdx.x % kLnCols, ty = threadIdx.x / kLnCols;
  const int64_t cols = p.B * p.N;
  for (int64_t col0 = blockIdx.x * (int64_t)kLnCols; col0 < cols; col0 += (int64_t)gridDim.x * kLnCols) {
    const int64_t i = col0 + tx;
    const bool valid = i < cols;
    const int64_t b = valid ? i / p.N : 0, base = valid ? b * p.C * p.N + (i - b * p.N) : 0;
    const float mean = valid ? save_mean[i] : 0.f, rstd = valid ? save_rstd[i] : 0.f;
    double sg = 0, sgx = 0;
    if (valid)
      for (int64_t c = ty; c < p.C; c += kLnGroups) {
        const float g = dy[base + c * p.N] * (weight ? weight[c] : 1.f);
        sg += g;
        sgx += double(g) * double((x[base + c * p.N] - mean) * rstd);
      }
    red[0][ty][tx] = sg;
    red[1][ty][tx] = sgx;
    __syncthreads();
    if (ty == 0 && valid) {
      double t1 = 0, t2 = 0;
      for (int g = 0; g < kLnGroups; ++g) {
        t1 += red[0][g][tx];
        t2 += red[1][g][tx];
      }
      stat[0][tx] = float(t1 / double(p.C));
      stat[1][tx] = float(t2 / double(p.C));
    }
    __syncthreads();
    if (valid) {
      const float mg = stat[0][tx], mgx = stat[1][tx];
      for (int64_t c = ty; c < p.C; c += kLnGroups) {
        const float g = dy[base + c * p.N] * (weight ? weight[c] : 1.f);
        const float xhat = (x[base + c * p.N] - mean) * rstd;
        dx[base + c * p.N] = rstd * (g - mg - xhat * mgx);
      }
    }
    __syncthreads();
  }
}

__global__ void ln_bwd_weight_finalize_k(const double* partial, int64_t parts, int64_t C, float* dweight,
                                         float* dbias) {
  const int64_t c = blockIdx.x * (int64_t)blockDim.x + threadIdx.x;
  if (c >= C) return;
  double sdy, sdy_xhat;
  sum_parts(partial, c, parts, sdy, sdy_xhat);
  if (dweight) dweight[c] = float(sdy_xhat);
  if (dbias) dbias[c] = float(sdy);
}

unsigned channel_blocks(int64_t C) { return static_cast<unsigned>((C + kThreads - 1) / kThreads); }

}  // namespace

int64_t batch_norm_workspace_doubles(const BatchNormParams& p) {
  return p.C * parts_for(p.B * p.S) * 2 + p.C * kCoef;
}

void batch_norm_fwd(const float* x, const float* weight, const float* bias, float* running_mean,
                    float* running_var, float* y, float* save_mean, float* save_invstd,
                    const BatchNormParams& p, double* workspace, Stream st) {
  if (p.C == 0) return;
  check_channels("batch_norm", p.C);
  const int64_t M = p.B * p.S, parts = parts_for(M);
  double* partial = workspace;
  double* coef = workspace + p.C * parts * 2;
  if (p.training) {
    if (M == 0) return;
    launch_partial(StatsTerm{x, p.S, 0.0}, p.B, p.C, p.S, parts, partial, st);
  }
  bn_fwd_finalize_k<<<channel_blocks(p.C), kThreads, 0, as_cuda(st)>>>(
      partial, parts, x, weight, bias, running_mean, running_var, save_mean, save_invstd, coef, p);
  WAFFLE_CUDA_LAUNCH_CHECK("batch_norm_fwd_finalize");
  if (M == 0 || !y) return;
  bn_fwd_apply_k<<<rows_grid(p.S, p.B * p.C), kThreads, 0, as_cuda(st)>>>(x, coef, y, p.C, p.S, p.B * p.C);
  WAFFLE_CUDA_LAUNCH_CHECK("batch_norm_fwd_apply");
}

void batch_norm_bwd(const float* x, const float* dy, const float* weight, const float* save_mean,
                    const float* save_invstd, float* dx, float* dweight, float* dbias,
                    const BatchNormParams& p, double* workspace, Stream st) {
  if (p.C == 0) return;
  check_channels("batch_norm", p.C);
  const int64_t M = p.B * p.S, parts = parts_for(M);
  double* partial = workspace;
  double* coef = workspace + p.C * parts * 2;
  const bool have_sums = M > 0 && (dweight || dbias || (dx && p.training));
  if (have_sums) launch_partial(BnGradTerm{x, dy, save_mean, 0.0}, p.B, p.C, p.S, parts, partial, st);
  bn_bwd_finalize_k<<<channel_blocks(p.C), kThreads, 0, as_cuda(st)>>>(
      partial, parts, have_sums, weight, save_mean, save_invstd, dweight, dbias, coef, p);
  WAFFLE_CUDA_LAUNCH_CHECK("batch_norm_bwd_finalize");
  if (!dx || M == 0) return;
  bn_bwd_apply_k<<<rows_grid(p.S, p.B * p.C), kThreads, 0, as_cuda(st)>>>(x, dy, coef, dx, p.C, p.S, p.B * p.C);
  WAFFLE_CUDA_LAUNCH_CHECK("batch_norm_bwd_apply");
}

int64_t layer_norm_workspace_doubles(const LayerNormParams& p) { return p.C * parts_for(p.B * p.N) * 2; }

void layer_norm_fwd(const float* x, const float* weight, const float* bias, float* y,
                    float* save_mean, float* save_rstd, const LayerNormParams& p, Stream st) {
  const int64_t cols = p.B * p.N;
  if (cols == 0 || p.C == 0) return;
  ln_fwd_k<<<grid_for(cols, kLnCols), kThreads, 0, as_cuda(st)>>>(x, weight, bias, y, save_mean, save_rstd, p);
  WAFFLE_CUDA_LAUNCH_CHECK("layer_norm_fwd");
}

void layer_norm_bwd(const float* x, const float* dy, const float* weight, const float* save_mean,
                    const float* save_rstd, float* dx, float* dweight, float* dbias,
                    const LayerNormParams& p, double* workspace, Stream st) {
  const int64_t cols = p.B * p.N;
  if (p.C == 0) return;
  if (dx && cols > 0) {
    ln_bwd_input_k<<<grid_for(cols, kLnCols), kThreads, 0, as_cuda(st)>>>(x, dy, weight, save_mean, save_rstd,
                                                                           dx, p);
    WAFFLE_CUDA_LAUNCH_CHECK("layer_norm_bwd_input");
  }
  if (!dweight && !dbias) return;
  check_channels("layer_norm", p.C);
  const int64_t parts = parts_for(cols);
  if (cols > 0) launch_partial(LnGradTerm{x, dy, save_mean, save_rstd}, p.B, p.C, p.N, parts, workspace, st);
  else WAFFLE_CUDA_CHECK(cudaMemsetAsync(workspace, 0, sizeof(double) * p.C * parts * 2, as_cuda(st)));
  ln_bwd_weight_finalize_k<<<channel_blocks(p.C), kThreads, 0, as_cuda(st)>>>(workspace, parts, p.C, dweight, dbias);
  WAFFLE_CUDA_LAUNCH_CHECK("layer_norm_bwd_weight");
}

}  // namespace waffle::kernels::cuda
