// CPU pointwise kernels (see kernels/elementwise.h). Reductions accumulate in double.
#include "kernels/elementwise.h"

#include <cmath>

#include "kernels/cpu/lane_sum.h"

namespace waffle::kernels::cpu {

#define WAFFLE_PARALLEL_FOR _Pragma("omp parallel for if (n > 32768)")

template <class T> void relu_fwd(const T* x, T* y, int64_t n) {
  WAFFLE_PARALLEL_FOR
  for (int64_t i = 0; i < n; ++i) y[i] = x[i] > T(0) ? x[i] : T(0);
}
template <class T> void relu_bwd(const T* y, const T* dy, T* dx, int64_t n) {
  WAFFLE_PARALLEL_FOR
  for (int64_t i = 0; i < n; ++i) dx[i] = y[i] > T(0) ? dy[i] : T(0);
}
template <class T> void gelu_fwd(const T* x, T* y, int64_t n) {
  WAFFLE_PARALLEL_FOR
  for (int64_t i = 0; i < n; ++i) y[i] = T(0.5) * x[i] * (T(1) + std::erf(x[i] * T(M_SQRT1_2)));
}
template <class T> void gelu_bwd(const T* x, const T* dy, T* dx, int64_t n) {
  const T inv_sqrt_2pi = T(0.3989422804014327);
  WAFFLE_PARALLEL_FOR
  for (int64_t i = 0; i < n; ++i) {
    T cdf = T(0.5) * (T(1) + std::erf(x[i] * T(M_SQRT1_2)));
    T pdf = inv_sqrt_2pi * std::exp(T(-0.5) * x[i] * x[i]);
    dx[i] = dy[i] * (cdf + x[i] * pdf);
  }
}
template <class T> void binary_fwd(BinaryOp op, const T* a, const T* b, T* y, int64_t n) {
  switch (op) {
    case BinaryOp::Add: { WAFFLE_PARALLEL_FOR for (int64_t i = 0; i < n; ++i) y[i] = a[i] + b[i]; break; }
    case BinaryOp::Sub: { WAFFLE_PARALLEL_FOR for (int64_t i = 0; i < n; ++i) y[i] = a[i] - b[i]; break; }
    case BinaryOp::Mul: { WAFFLE_PARALLEL_FOR for (int64_t i = 0; i < n; ++i) y[i] = a[i] * b[i]; break; }
  }
}
template <class T> void scale_fwd(const T* x, double s, T* y, int64_t n) {
  const T ts = static_cast<T>(s);
  WAFFLE_PARALLEL_FOR
  for (int64_t i = 0; i < n; ++i) y[i] = ts * x[i];
}
template <class T> void channel_scale_fwd(const T* x, const T* w, T* y, ChannelShape sh) {
#pragma omp parallel for collapse(2) if (sh.B * sh.C * sh.S > 32768)
  for (int64_t b = 0; b < sh.B; ++b)
    for (int64_t c = 0; c < sh.C; ++c) {
      const int64_t base = (b * sh.C + c) * sh.S;
      for (int64_t s = 0; s < sh.S; ++s) y[base + s] = w[c] * x[base + s];
    }
}
template <class T> void channel_scale_bwd_weight(const T* x, const T* dy, T* dw, ChannelShape sh, const T* keep) {
#pragma omp parallel for if (sh.B * sh.C * sh.S > 32768)
  for (int64_t c = 0; c < sh.C; ++c) {
    double acc = 0;
    for (int64_t b = 0; b < sh.B; ++b) {
      if (keep && keep[b] == T(0)) continue;  // a dropped sample adds nothing
      const T* xr = x + (b * sh.C + c) * sh.S;
      const T* g = dy + (b * sh.C + c) * sh.S;
      const double part = lane_sum(sh.S, [&](int64_t s) { return double(xr[s]) * double(g[s]); });
      acc += keep ? double(keep[b]) * part : part;
    }
    dw[c] = static_cast<T>(acc);
  }
}
template <class T> void sample_scale_fwd(const T* x, const T* s, T* y, int64_t B, int64_t S) {
#pragma omp parallel for collapse(2) if (B * S > 32768)
  for (int64_t b = 0; b < B; ++b)
    for (int64_t i = 0; i < S; ++i) y[b * S + i] = s[b] * x[b * S + i];
}
template <class T>
void scaled_residual_fwd(const T* x, const T* h, const T* w, const T* keep, T* y, ChannelShape sh) {
#pragma omp parallel for collapse(2) if (sh.B * sh.C * sh.S > 32768)
  for (int64_t b = 0; b < sh.B; ++b)
    for (int64_t c = 0; c < sh.C; ++c) {
      const T f = keep ? keep[b] : T(1), wc = w[c];
      const int64_t base = (b * sh.C + c) * sh.S;
      // The unfused ops' roundings: w h, then the sample's factor, then the sum.
      if (x)
        for (int64_t s = 0; s < sh.S; ++s) y[base + s] = x[base + s] + f * (wc * h[base + s]);
      else
        for (int64_t s = 0; s < sh.S; ++s) y[base + s] = f * (wc * h[base + s]);
    }
}

#define WAFFLE_INSTANTIATE(T)                                                  \
  template void relu_fwd<T>(const T*, T*, int64_t);                            \
  template void relu_bwd<T>(const T*, const T*, T*, int64_t);                  \
  template void gelu_fwd<T>(const T*, T*, int64_t);                            \
  template void gelu_bwd<T>(const T*, const T*, T*, int64_t);                  \
  template void binary_fwd<T>(BinaryOp, const T*, const T*, T*, int64_t);      \
  template void scale_fwd<T>(const T*, double, T*, int64_t);                   \
  template void channel_scale_fwd<T>(const T*, const T*, T*, ChannelShape);    \
  template void channel_scale_bwd_weight<T>(const T*, const T*, T*, ChannelShape, const T*); \
  template void sample_scale_fwd<T>(const T*, const T*, T*, int64_t, int64_t); \
  template void scaled_residual_fwd<T>(const T*, const T*, const T*, const T*, T*, ChannelShape);
WAFFLE_INSTANTIATE(float)
WAFFLE_INSTANTIATE(double)

}  // namespace waffle::kernels::cpu
