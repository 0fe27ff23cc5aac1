// CPU indexing kernels (see kernels/index.h): the reference. OpenMP over (b, c) rows, sums in
// double, scatter plan by a stable counting sort per batch.
#include "kernels/index.h"
#include "kernels/max_rule.h"

#include <cmath>
#include <vector>

namespace waffle::kernels::cpu {

int64_t index_first_out_of_range(const int32_t* idx, int64_t n, int64_t limit) {
  // A plain scan: cheap next to any op that reads the index, and the first position is exact.
  for (int64_t i = 0; i < n; ++i)
    if (idx[i] < 0 || idx[i] >= limit) return i;
  return -1;
}

template <class T> void gather_fwd(const T* x, const int32_t* idx, const T* w, T* y, GatherShape sh) {
#pragma omp parallel for collapse(2) if (sh.B * sh.C * sh.P > 32768)
  for (int64_t b = 0; b < sh.B; ++b)
    for (int64_t c = 0; c < sh.C; ++c) {
      const T* xr = x + (b * sh.C + c) * sh.M;
      const int32_t* ir = idx + b * sh.P;
      T* yr = y + (b * sh.C + c) * sh.P;
      if (w) {
        const T* wr = w + b * sh.P;
        for (int64_t p = 0; p < sh.P; ++p) yr[p] = wr[p] * xr[ir[p]];
      } else {
        for (int64_t p = 0; p < sh.P; ++p) yr[p] = xr[ir[p]];
      }
    }
}

int64_t scatter_plan_build(const int32_t* idx, int64_t B, int64_t N, int64_t cells, int32_t* order,
                           int32_t* offsets) {
  const int64_t bad = index_first_out_of_range(idx, B * N, cells);
  if (bad >= 0) return bad;
#pragma omp parallel for if (B > 1 && B * N > 32768)
  for (int64_t b = 0; b < B; ++b) {
    const int32_t* ib = idx + b * N;
    int32_t* ob = offsets + b * cells;
    std::vector<int32_t> cursor(cells + 1, 0);
    for (int64_t n = 0; n < N; ++n) ++cursor[ib[n] + 1];
    cursor[0] = static_cast<int32_t>(b * N);
    for (int64_t c = 0; c < cells; ++c) cursor[c + 1] += cursor[c];
    for (int64_t c = 0; c < cells; ++c) ob[c] = cursor[c];
    // Visiting points in order keeps each cell's segment ascending in n (a stable sort).
    for (int64_t n = 0; n < N; ++n) order[cursor[ib[n]]++] = static_cast<int32_t>(n);
  }
  offsets[B * cells] = static_cast<int32_t>(B * N);
  return -1;
}

template <class T> void scatter_add_fwd(const T* x, ScatterPlanView plan, const T* w, T* y, int64_t C) {
  const int64_t B = plan.B, N = plan.N, cells = plan.cells;
#pragma omp parallel for collapse(2) if (B * C * (N + cells) > 32768)
  for (int64_t b = 0; b < B; ++b)
    for (int64_t c = 0; c < C; ++c) {
      const T* xr = x + (b * C + c) * N;
      const T* wb = w ? w + b * N : nullptr;
      const int32_t* ob = plan.offsets + b * cells;
      T* yr = y + (b * C + c) * cells;
      for (int64_t cell = 0; cell < cells; ++cell) {
        double acc = 0;
        for (int32_t j = ob[cell]; j < ob[cell + 1]; ++j) {
          const int32_t n = plan.order[j];
          acc += wb ? double(wb[n]) * double(xr[n]) : double(xr[n]);
        }
        yr[cell] = static_cast<T>(acc);
      }
    }
}

template <class T> void max_k_fwd(const T* x, T* y, int32_t* arg, MaxKShape sh) {
#pragma omp parallel for if (sh.rows * sh.K > 32768)
  for (int64_t r = 0; r < sh.rows; ++r) {
    const T* xr = x + r * sh.K;
    T best = xr[0];
    int32_t a = 0;
    for (int64_t k = 1; k < sh.K; ++k) {
      const T v = xr[k];
      if (max_beats(v, best)) {
        best = v;
        a = static_cast<int32_t>(k);
      }
    }
    y[r] = best;
    if (arg) arg[r] = a;
  }
}

template <class T> void max_k_bwd(const T* dy, const int32_t* arg, T* dx, MaxKShape sh) {
#pragma omp parallel for if (sh.rows * sh.K > 32768)
  for (int64_t r = 0; r < sh.rows; ++r)
    for (int64_t k = 0; k < sh.K; ++k) dx[r * sh.K + k] = k == arg[r] ? dy[r] : T(0);
}

template <class T> void argmax_channels(const T* x, int32_t* y, int64_t B, int64_t C, int64_t N) {
#pragma omp parallel for collapse(2) schedule(static) if (B * C * N > 32768)
  for (int64_t b = 0; b < B; ++b)
    for (int64_t n = 0; n < N; ++n) {
      const T* xb = x + b * C * N + n;
      T best = xb[0];
      int32_t a = 0;
      for (int64_t c = 1; c < C; ++c)
        if (max_beats(xb[c * N], best)) best = xb[c * N], a = static_cast<int32_t>(c);
      y[b * N + n] = a;
    }
}

#define WAFFLE_INSTANTIATE(T)                                                            \
  template void gather_fwd<T>(const T*, const int32_t*, const T*, T*, GatherShape);      \
  template void scatter_add_fwd<T>(const T*, ScatterPlanView, const T*, T*, int64_t);    \
  template void max_k_fwd<T>(const T*, T*, int32_t*, MaxKShape);                         \
  template void max_k_bwd<T>(const T*, const int32_t*, T*, MaxKShape);                    \
  template void argmax_channels<T>(const T*, int32_t*, int64_t, int64_t, int64_t);
WAFFLE_INSTANTIATE(float)
WAFFLE_INSTANTIATE(double)

}  // namespace waffle::kernels::cpu
