// CPU Lovasz-softmax (see kernels/lovasz.h): the reference for the CUDA kernels.
// Each class is independent: OpenMP over classes; per class the valid points are gathered in
// index order and std::stable_sort'ed by descending error, so ties keep index order exactly
// as the (stable) radix sort on CUDA does. Loss terms accumulate in double, classes in order.
#include <algorithm>
#include <cmath>
#include <vector>

#include "kernels/lovasz.h"

namespace waffle::kernels::cpu {
namespace {

template <class T> struct Entry {
  T err;
  int32_t j;
};

}  // namespace

template <class T>
void lovasz_fwd(const T* probs, const int32_t* labels, const int32_t* class_counts, const LovaszParams& lp,
                T* weight, T* loss) {
  const SoftmaxShape sh = lp.sh;
  const int64_t M = sh.points();
  std::fill(weight, weight + sh.C * M, T(0));
  std::vector<double> class_loss(sh.C, 0.0);
  if (lp.valid > 0 && lp.present > 0) {
#pragma omp parallel for schedule(dynamic, 1) if (M * sh.C > 32768)
    for (int64_t c = 0; c < sh.C; ++c) {
      const int64_t gts = class_counts[c];
      if (gts == 0) continue;  // absent: not part of the mean, zero weight
      std::vector<Entry<T>> e;
      e.reserve(lp.valid);
      for (int64_t b = 0; b < sh.B; ++b)
        for (int64_t n = 0; n < sh.N; ++n) {
          const int32_t l = labels[b * sh.N + n];
          if (l == lp.ignore) continue;
          const T p = probs[(b * sh.C + c) * sh.N + n];
          e.push_back({std::abs(T(l == c ? 1 : 0) - p), static_cast<int32_t>(b * sh.N + n)});
        }
      std::stable_sort(e.begin(), e.end(), [](const Entry<T>& a, const Entry<T>& b) { return a.err > b.err; });
      int64_t cf = 0;
      double acc = 0;
      for (int64_t i = 0; i < static_cast<int64_t>(e.size()); ++i) {
        const int64_t cf_prev = cf;
        cf += labels[e[i].j] == c ? 1 : 0;
        const double w = lovasz_grad_at(i, gts, cf, cf_prev) / double(lp.present);
        weight[c * M + e[i].j] = static_cast<T>(w);
        acc += double(e[i].err) * w;
      }
      class_loss[c] = acc;
    }
  }
  double total = 0;
  for (double v : class_loss) total += v;
  *loss = static_cast<T>(total);
}

template <class T>
void lovasz_bwd(const T* probs, const int32_t* labels, const T* weight, const T* g, const LovaszParams& lp,
                T* dprobs) {
  const SoftmaxShape sh = lp.sh;
  const int64_t M = sh.points();
  const T gs = *g;
#pragma omp parallel for collapse(2) if (M * sh.C > 32768)
  for (int64_t b = 0; b < sh.B; ++b)
    for (int64_t c = 0; c < sh.C; ++c)
      for (int64_t n = 0; n < sh.N; ++n) {
        const int64_t i = (b * sh.C + c) * sh.N + n, j = b * sh.N + n;
        const T fg = labels[j] == c ? T(1) : T(0), p = probs[i];
        const T sign = p > fg ? T(1) : (p < fg ? T(-1) : T(0));
        dprobs[i] = gs * sign * weight[c * M + j];
      }
}

#define WAFFLE_INSTANTIATE(T)                                                                              \
  template void lovasz_fwd<T>(const T*, const int32_t*, const int32_t*, const LovaszParams&, T*, T*);     \
  template void lovasz_bwd<T>(const T*, const int32_t*, const T*, const T*, const LovaszParams&, T*);
WAFFLE_INSTANTIATE(float)
WAFFLE_INSTANTIATE(double)

}  // namespace waffle::kernels::cpu
