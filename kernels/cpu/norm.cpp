// CPU batch norm and layer norm (see kernels/norm.h): the reference. Statistics are computed
// in double with two passes (mean, then centred squares), so the result does not depend on
// how far the data sit from zero. Batch norm runs one OpenMP iteration per channel; layer
// norm one per (b, block of 64 columns), walking channels outer so rows stay contiguous.
#include "kernels/norm.h"

#include <algorithm>
#include <cmath>

#include "kernels/cpu/lane_sum.h"

namespace waffle::kernels::cpu {

template <class T>
void batch_norm_fwd(const T* x, const T* weight, const T* bias, T* running_mean, T* running_var,
                    T* y, T* save_mean, T* save_invstd, const BatchNormParams& p) {
  const int64_t B = p.B, C = p.C, S = p.S;
  const double M = static_cast<double>(B * S);
#pragma omp parallel for if (B * C * S > 32768)
  for (int64_t c = 0; c < C; ++c) {
    double mean, invstd;
    if (p.training) {
      double s1 = 0;
      for (int64_t b = 0; b < B; ++b) {
        const T* row = x + (b * C + c) * S;
        s1 += lane_sum(S, [&](int64_t s) { return double(row[s]); });
      }
      mean = s1 / M;
      double s2 = 0;
      for (int64_t b = 0; b < B; ++b) {
        const T* row = x + (b * C + c) * S;
        s2 += lane_sum(S, [&](int64_t s) {
          const double d = double(row[s]) - mean;
          return d * d;
        });
      }
      const double var = s2 / M;
      invstd = 1.0 / std::sqrt(var + p.eps);
      if (running_mean)
        running_mean[c] = static_cast<T>((1 - p.momentum) * double(running_mean[c]) + p.momentum * mean);
      if (running_var && M > 1)
        running_var[c] = static_cast<T>((1 - p.momentum) * double(running_var[c]) +
                                        p.momentum * var * M / (M - 1));
    } else {
      mean = running_mean[c];
      invstd = 1.0 / std::sqrt(double(running_var[c]) + p.eps);
    }
    save_mean[c] = static_cast<T>(mean);
    save_invstd[c] = static_cast<T>(invstd);
    const double scale = (weight ? double(weight[c]) : 1.0) * invstd;
    const double shift = bias ? double(bias[c]) : 0.0;
    for (int64_t b = 0; b < B; ++b) {
      const T* row = x + (b * C + c) * S;
      T* out = y + (b * C + c) * S;
      for (int64_t s = 0; s < S; ++s) out[s] = static_cast<T>((double(row[s]) - mean) * scale + shift);
    }
  }
}

template <class T>
void batch_norm_bwd(const T* x, const T* dy, const T* weight, const T* save_mean,
                    const T* save_invstd, T* dx, T* dweight, T* dbias, const BatchNormParams& p) {
  const int64_t B = p.B, C = p.C, S = p.S;
  const double M = static_cast<double>(B * S);
  const bool need_sums = dweight || dbias || (dx && p.training);
#pragma omp parallel for if (B * C * S > 32768)
  for (int64_t c = 0; c < C; ++c) {
    const double mean = save_mean[c], invstd = save_invstd[c];
    const double w = weight ? double(weight[c]) : 1.0;
    double sdy = 0, sdy_xhat = 0;
    if (need_sums) {
      double sdy_xc = 0;
      for (int64_t b = 0; b < B; ++b) {
        const T* g = dy + (b * C + c) * S;
        const T* xr = x + (b * C + c) * S;
        sdy += lane_sum(S, [&](int64_t s) { return double(g[s]); });
        sdy_xc += lane_sum(S, [&](int64_t s) { return double(g[s]) * (double(xr[s]) - mean); });
      }
      sdy_xhat = sdy_xc * invstd;
    }
    if (dweight) dweight[c] = static_cast<T>(sdy_xhat);
    if (dbias) dbias[c] = static_cast<T>(sdy);
    if (!dx) continue;
    const double k = w * invstd;
    // In training, mean and variance depend on x: dx = k (dy - mean(dy) - xhat mean(dy xhat)).
    const double a = p.training ? sdy / M : 0.0;
    const double q = p.training ? sdy_xhat / M * invstd : 0.0;
    for (int64_t b = 0; b < B; ++b) {
      const int64_t base = (b * C + c) * S;
      for (int64_t s = 0; s < S; ++s)
        dx[base + s] = static_cast<T>(k * (double(dy[base + s]) - a - (double(x[base + s]) - mean) * q));
    }
  }
}

namespace {
constexpr int64_t kCols = 64;  // columns per OpenMP iteration of layer norm
}

template <class T>
void layer_norm_fwd(const T* x, const T* weight, const T* bias, T* y, T* save_mean, T* save_rstd,
                    const LayerNormParams& p) {
  const int64_t B = p.B, C = p.C, N = p.N, blocks = (N + kCols - 1) / kCols;
#pragma omp parallel for collapse(2) if (B * C * N > 32768)
  for (int64_t b = 0; b < B; ++b)
    for (int64_t blk = 0; blk < blocks; ++blk) {
      const int64_t n0 = blk * kCols, cnt = std::min(kCols, N - n0);
      double mean[kCols] = {}, m2[kCols] = {};
      for (int64_t c = 0; c < C; ++c) {
        const T* row = x + (b * C + c) * N + n0;
        for (int64_t j = 0; j < cnt; ++j) mean[j] += row[j];
      }
      for (int64_t j = 0; j < cnt; ++j) mean[j] /= double(C);
      for (int64_t c = 0; c < C; ++c) {
        const T* row = x + (b * C + c) * N + n0;
        for (int64_t j = 0; j < cnt; ++j) {
          const double d = double(row[j]) - mean[j];
          m2[j] += d * d;
        }
      }
      double rstd[kCols];
      for (int64_t j = 0; j < cnt; ++j) {
        rstd[j] = 1.0 / std::sqrt(m2[j] / double(C) + p.eps);
        save_mean[b * N + n0 + j] = static_cast<T>(mean[j]);
        save_rstd[b * N + n0 + j] = static_cast<T>(rstd[j]);
      }
      for (int64_t c = 0; c < C; ++c) {
        const T* row = x + (b * C + c) * N + n0;
        T* out = y + (b * C + c) * N + n0;
        const double w = weight ? double(weight[c]) : 1.0, sh = bias ? double(bias[c]) : 0.0;
        for (int64_t j = 0; j < cnt; ++j) out[j] = static_cast<T>((double(row[j]) - mean[j]) * rstd[j] * w + sh);
      }
    }
}

template <class T>
void layer_norm_bwd(const T* x, const T* dy, const T* weight, const T* save_mean,
                    const T* save_rstd, T* dx, T* dweight, T* dbias, const LayerNormParams& p) {
  const int64_t B = p.B, C = p.C, N = p.N, blocks = (N + kCols - 1) / kCols;
  if (dx) {
    // dx = rstd (g - mean_c(g) - xhat mean_c(g xhat)), g = dy * weight.
#pragma omp parallel for collapse(2) if (B * C * N > 32768)
    for (int64_t b = 0; b < B; ++b)
      for (int64_t blk = 0; blk < blocks; ++blk) {
        const int64_t n0 = blk * kCols, cnt = std::min(kCols, N - n0);
        double sg[kCols] = {}, sgx[kCols] = {};
        const T* mean = save_mean + b * N + n0;
        const T* rstd = save_rstd + b * N + n0;
        for (int64_t c = 0; c < C; ++c) {
          const int64_t base = (b * C + c) * N + n0;
          const double w = weight ? double(weight[c]) : 1.0;
          for (int64_t j = 0; j < cnt; ++j) {
            const double g = double(dy[base + j]) * w;
            sg[j] += g;
            sgx[j] += g * (double(x[base + j]) - double(mean[j])) * double(rstd[j]);
          }
        }
        for (int64_t c = 0; c < C; ++c) {
          const int64_t base = (b * C + c) * N + n0;
          const double w = weight ? double(weight[c]) : 1.0;
          for (int64_t j = 0; j < cnt; ++j) {
            const double g = double(dy[base + j]) * w;
            const double xhat = (double(x[base + j]) - double(mean[j])) * double(rstd[j]);
            dx[base + j] = static_cast<T>(double(rstd[j]) * (g - sg[j] / double(C) - xhat * sgx[j] / double(C)));
          }
        }
      }
  }
  if (dweight || dbias) {
#pragma omp parallel for if (B * C * N > 32768)
    for (int64_t c = 0; c < C; ++c) {
      double sw = 0, sb = 0;
      for (int64_t b = 0; b < B; ++b) {
        const int64_t base = (b * C + c) * N;
        for (int64_t n = 0; n < N; ++n) {
          const double d = dy[base + n];
          sb += d;
          sw += d * (double(x[base + n]) - double(save_mean[b * N + n])) * double(save_rstd[b * N + n]);
        }
      }
      if (dweight) dweight[c] = static_cast<T>(sw);
      if (dbias) dbias[c] = static_cast<T>(sb);
    }
  }
}

#define WAFFLE_INSTANTIATE(T)                                                                     \
  template void batch_norm_fwd<T>(const T*, const T*, const T*, T*, T*, T*, T*, T*,              \
                                  const BatchNormParams&);                                       \
  template void batch_norm_bwd<T>(const T*, const T*, const T*, const T*, const T*, T*, T*, T*,  \
                                  const BatchNormParams&);                                       \
  template void layer_norm_fwd<T>(const T*, const T*, const T*, T*, T*, T*, const LayerNormParams&); \
  template void layer_norm_bwd<T>(const T*, const T*, const T*, const T*, const T*, T*, T*, T*,  \
                                  const LayerNormParams&);
WAFFLE_INSTANTIATE(float)
WAFFLE_INSTANTIATE(double)

}  // namespace waffle::kernels::cpu
