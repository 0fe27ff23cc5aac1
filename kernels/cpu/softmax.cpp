// CPU softmax, log-softmax and cross-entropy over the channel dim (see kernels/softmax.h):
// the reference the CUDA kernels are checked against.
// Points are cut into blocks of kBlock consecutive n of one sample; a block reads its C rows
// one after another (sequential memory), keeping per-point running values in small arrays.
// The loss sums per-block partials in block order, so it does not depend on the thread count.
#include "kernels/softmax.h"

#include <algorithm>
#include <cmath>
#include <limits>
#include <vector>

namespace waffle::kernels::cpu {
namespace {

constexpr int64_t kBlock = 256;

// Calls f(block_id, b, n0, len) for every block of points, in parallel.
template <class F> void for_point_blocks(SoftmaxShape sh, F&& f) {
  const int64_t per_sample = (sh.N + kBlock - 1) / kBlock, blocks = sh.B * per_sample;
#pragma omp parallel for schedule(static) if (sh.B * sh.C * sh.N > 32768)
  for (int64_t t = 0; t < blocks; ++t) {
    const int64_t b = t / per_sample, n0 = (t % per_sample) * kBlock;
    f(t, b, n0, std::min(kBlock, sh.N - n0));
  }
}

// Row c of sample b, starting at point n0.
template <class T> T* row(T* base, SoftmaxShape sh, int64_t b, int64_t c, int64_t n0) {
  return base + (b * sh.C + c) * sh.N + n0;
}

// Per-point max over C and sum of exp(x - max) (double) for one block.
template <class T>
void block_max_sumexp(const T* x, SoftmaxShape sh, int64_t b, int64_t n0, int64_t len, T* mx, double* s) {
  std::fill(mx, mx + len, -std::numeric_limits<T>::infinity());
  for (int64_t c = 0; c < sh.C; ++c) {
    const T* r = row(x, sh, b, c, n0);
    for (int64_t k = 0; k < len; ++k) mx[k] = std::max(mx[k], r[k]);
  }
  std::fill(s, s + len, 0.0);
  for (int64_t c = 0; c < sh.C; ++c) {
    const T* r = row(x, sh, b, c, n0);
    for (int64_t k = 0; k < len; ++k) s[k] += std::exp(double(r[k]) - double(mx[k]));
  }
}

}  // namespace

template <class T> void softmax_fwd(const T* x, T* y, SoftmaxShape sh) {
  for_point_blocks(sh, [&](int64_t, int64_t b, int64_t n0, int64_t len) {
    T mx[kBlock];
    double s[kBlock];
    block_max_sumexp(x, sh, b, n0, len, mx, s);
    for (int64_t k = 0; k < len; ++k) s[k] = 1.0 / s[k];
    for (int64_t c = 0; c < sh.C; ++c) {
      const T* r = row(x, sh, b, c, n0);
      T* o = row(y, sh, b, c, n0);
      for (int64_t k = 0; k < len; ++k) o[k] = static_cast<T>(std::exp(double(r[k]) - double(mx[k])) * s[k]);
    }
  });
}

template <class T> void log_softmax_fwd(const T* x, T* y, SoftmaxShape sh) {
  for_point_blocks(sh, [&](int64_t, int64_t b, int64_t n0, int64_t len) {
    T mx[kBlock];
    double s[kBlock];
    block_max_sumexp(x, sh, b, n0, len, mx, s);
    for (int64_t k = 0; k < len; ++k) s[k] = double(mx[k]) + std::log(s[k]);  // log-sum-exp
    for (int64_t c = 0; c < sh.C; ++c) {
      const T* r = row(x, sh, b, c, n0);
      T* o = row(y, sh, b, c, n0);
      for (int64_t k = 0; k < len; ++k) o[k] = static_cast<T>(double(r[k]) - s[k]);
    }
  });
}

template <class T> void softmax_bwd(const T* y, const T* dy, T* dx, SoftmaxShape sh) {
  // dx = y * (dy - sum_c dy * y)
  for_point_blocks(sh, [&](int64_t, int64_t b, int64_t n0, int64_t len) {
    double dot[kBlock] = {};
    for (int64_t c = 0; c < sh.C; ++c) {
      const T *yr = row(y, sh, b, c, n0), *gr = row(dy, sh, b, c, n0);
      for (int64_t k = 0; k < len; ++k) dot[k] += double(yr[k]) * double(gr[k]);
    }
    for (int64_t c = 0; c < sh.C; ++c) {
      const T *yr = row(y, sh, b, c, n0), *gr = row(dy, sh, b, c, n0);
      T* o = row(dx, sh, b, c, n0);
      for (int64_t k = 0; k < len; ++k) o[k] = static_cast<T>(double(yr[k]) * (double(gr[k]) - dot[k]));
    }
  });
}

template <class T> void log_softmax_bwd(const T* y, const T* dy, T* dx, SoftmaxShape sh) {
  // dx = dy - exp(y) * sum_c dy
  for_point_blocks(sh, [&](int64_t, int64_t b, int64_t n0, int64_t len) {
    double sg[kBlock] = {};
    for (int64_t c = 0; c < sh.C; ++c) {
      const T* gr = row(dy, sh, b, c, n0);
      for (int64_t k = 0; k < len; ++k) sg[k] += double(gr[k]);
    }
    for (int64_t c = 0; c < sh.C; ++c) {
      const T *yr = row(y, sh, b, c, n0), *gr = row(dy, sh, b, c, n0);
      T* o = row(dx, sh, b, c, n0);
      for (int64_t k = 0; k < len; ++k) o[k] = static_cast<T>(double(gr[k]) - std::exp(double(yr[k])) * sg[k]);
    }
  });
}

void label_stats(const int32_t* labels, int64_t points, int64_t classes, int ignore, int32_t* stats) {
  std::fill(stats, stats + label_stats_size(classes), 0);
  stats[kLabelFirstBad] = -1;
  for (int64_t i = 0; i < points; ++i) {
    const int32_t l = labels[i];
    if (l == ignore) continue;
    if (l < 0 || l >= classes) {
      if (stats[kLabelBad]++ == 0) {
        stats[kLabelFirstBad] = static_cast<int32_t>(i);
        stats[kLabelFirstBadValue] = l;
      }
      continue;
    }
    ++stats[kLabelValid];
    ++stats[kLabelHeader + l];
  }
}

template <class T>
void cross_entropy_fwd(const T* x, const int32_t* labels, SoftmaxShape sh, int ignore, int64_t valid,
                       T* lse, T* loss) {
  const int64_t blocks = sh.B * ((sh.N + kBlock - 1) / kBlock);
  std::vector<double> part(blocks, 0.0);
  for_point_blocks(sh, [&](int64_t t, int64_t b, int64_t n0, int64_t len) {
    T mx[kBlock];
    double s[kBlock];
    block_max_sumexp(x, sh, b, n0, len, mx, s);
    const int32_t* lab = labels + b * sh.N + n0;
    double acc = 0;
    for (int64_t k = 0; k < len; ++k) {
      const double l = double(mx[k]) + std::log(s[k]);
      lse[b * sh.N + n0 + k] = static_cast<T>(l);
      if (lab[k] != ignore) acc += l - double(row(x, sh, b, lab[k], n0)[k]);
    }
    part[t] = acc;
  });
  double total = 0;
  for (double p : part) total += p;
  *loss = valid > 0 ? static_cast<T>(total / double(valid)) : T(0);
}

template <class T>
void cross_entropy_bwd(const T* x, const int32_t* labels, const T* lse, const T* g, SoftmaxShape sh,
                       int ignore, int64_t valid, T* dx) {
  const double scale = valid > 0 ? double(*g) / double(valid) : 0.0;
  for_point_blocks(sh, [&](int64_t, int64_t b, int64_t n0, int64_t len) {
    const int32_t* lab = labels + b * sh.N + n0;
    const T* l = lse + b * sh.N + n0;
    for (int64_t c = 0; c < sh.C; ++c) {
      const T* r = row(x, sh, b, c, n0);
      T* o = row(dx, sh, b, c, n0);
      for (int64_t k = 0; k < len; ++k) {
        if (lab[k] == ignore) {
          o[k] = T(0);
          continue;
        }
        const double p = std::exp(double(r[k]) - double(l[k]));
        o[k] = static_cast<T>(scale * (p - (lab[k] == c ? 1.0 : 0.0)));
      }
    }
  });
}

#define WAFFLE_INSTANTIATE(T)                                                                       \
  template void softmax_fwd<T>(const T*, T*, SoftmaxShape);                                         \
  template void softmax_bwd<T>(const T*, const T*, T*, SoftmaxShape);                               \
  template void log_softmax_fwd<T>(const T*, T*, SoftmaxShape);                                     \
  template void log_softmax_bwd<T>(const T*, const T*, T*, SoftmaxShape);                           \
  template void cross_entropy_fwd<T>(const T*, const int32_t*, SoftmaxShape, int, int64_t, T*, T*); \
  template void cross_entropy_bwd<T>(const T*, const int32_t*, const T*, const T*, SoftmaxShape, int, \
                                     int64_t, T*);
WAFFLE_INSTANTIATE(float)
WAFFLE_INSTANTIATE(double)

}  // namespace waffle::kernels::cpu
