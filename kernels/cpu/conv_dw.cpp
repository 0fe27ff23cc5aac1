// CPU depth-wise 3x3 convolution (see kernels/conv_dw.h): the reference. Planes are
// independent, so forward and bwd_input run one OpenMP iteration per (b, c) plane;
// bwd_weight runs one per channel and accumulates its 10 sums in double (lane_sum per row).
#include "kernels/conv_dw.h"
#include "kernels/cpu/lane_sum.h"

namespace waffle::kernels::cpu {
namespace {

// y = b + correlation of plane x with the row-major 3x3 kernel k (zero padding 1).
template <class T>
void correlate_plane(const T* x, const T* k, T b, T* y, int64_t H, int64_t W) {
  for (int64_t h = 0; h < H; ++h) {
    T* yr = y + h * W;
    for (int64_t v = 0; v < W; ++v) yr[v] = b;
    for (int i = 0; i < 3; ++i) {
      const int64_t r = h + i - 1;
      if (r < 0 || r >= H) continue;
      const T* xr = x + r * W;
      const T k0 = k[3 * i], k1 = k[3 * i + 1], k2 = k[3 * i + 2];
      if (W == 1) {
        yr[0] += k1 * xr[0];
        continue;
      }
      yr[0] += k1 * xr[0] + k2 * xr[1];
      for (int64_t v = 1; v + 1 < W; ++v) yr[v] += k0 * xr[v - 1] + k1 * xr[v] + k2 * xr[v + 1];
      yr[W - 1] += k0 * xr[W - 2] + k1 * xr[W - 1];
    }
  }
}

// sum over v < n of a[v] b[v] in double (a float product is exact there).
template <class T> double dot(const T* a, const T* b, int64_t n) {
  return lane_sum(n, [&](int64_t v) { return double(a[v]) * double(b[v]); });
}

}  // namespace

template <class T> void conv_dw3x3_fwd(const T* x, const T* w, const T* bias, T* y, const ConvDwShape& sh) {
  const int64_t planes = sh.B * sh.C, hw = sh.H * sh.W;
#pragma omp parallel for if (planes * hw > 32768)
  for (int64_t p = 0; p < planes; ++p) {
    const int64_t c = p % sh.C;
    correlate_plane(x + p * hw, w + c * 9, bias ? bias[c] : T(0), y + p * hw, sh.H, sh.W);
  }
}

template <class T> void conv_dw3x3_bwd_input(const T* dy, const T* w, T* dx, const ConvDwShape& sh) {
  const int64_t planes = sh.B * sh.C, hw = sh.H * sh.W;
#pragma omp parallel for if (planes * hw > 32768)
  for (int64_t p = 0; p < planes; ++p) {
    const int64_t c = p % sh.C;
    T flipped[9];
    for (int k = 0; k < 9; ++k) flipped[k] = w[c * 9 + 8 - k];
    correlate_plane(dy + p * hw, flipped, T(0), dx + p * hw, sh.H, sh.W);
  }
}

template <class T>
void conv_dw3x3_bwd_weight(const T* x, const T* dy, T* dw, T* dbias, const ConvDwShape& sh) {
  const int64_t H = sh.H, W = sh.W, hw = H * W;
#pragma omp parallel for if (sh.B * sh.C * hw > 32768)
  for (int64_t c = 0; c < sh.C; ++c) {
    double acc[9] = {}, accb = 0;
    for (int64_t b = 0; b < sh.B; ++b) {
      const T* xp = x + (b * sh.C + c) * hw;
      const T* gp = dy + (b * sh.C + c) * hw;
      for (int64_t h = 0; h < H; ++h) {
        const T* g = gp + h * W;
        accb += lane_sum(W, [&](int64_t v) { return double(g[v]); });
        for (int i = 0; i < 3; ++i) {
          const int64_t r = h + i - 1;
          if (r < 0 || r >= H) continue;
          const T* xr = xp + r * W;
          // taps j = 0, 1, 2 read x[v - 1], x[v], x[v + 1]
          acc[3 * i] += dot(g + 1, xr, W - 1);
          acc[3 * i + 1] += dot(g, xr, W);
          acc[3 * i + 2] += dot(g, xr + 1, W - 1);
        }
      }
    }
    for (int k = 0; k < 9; ++k) dw[c * 9 + k] = static_cast<T>(acc[k]);
    if (dbias) dbias[c] = static_cast<T>(accb);
  }
}

#define WAFFLE_INSTANTIATE(T)                                                                 \
  template void conv_dw3x3_fwd<T>(const T*, const T*, const T*, T*, const ConvDwShape&);     \
  template void conv_dw3x3_bwd_input<T>(const T*, const T*, T*, const ConvDwShape&);         \
  template void conv_dw3x3_bwd_weight<T>(const T*, const T*, T*, T*, const ConvDwShape&);
WAFFLE_INSTANTIATE(float)
WAFFLE_INSTANTIATE(double)

}  // namespace waffle::kernels::cpu
