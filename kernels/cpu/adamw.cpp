// CPU AdamW update (see kernels/adamw.h), in PyTorch's operation order:
// mul_(decay); exp_avg.mul_(b1).add_(g, alpha=1-b1); exp_avg_sq.mul_(b2).addcmul_(g, g, 1-b2);
// denom = sqrt(v) / bc2_sqrt + eps; p.addcdiv_(m, denom, value=-step_size).
#include <cmath>

#include "kernels/adamw.h"

namespace waffle::kernels::cpu {
namespace {

template <class T> struct Coef {
  T decay, b1, omb1, b2, omb2, step_size, bc2_sqrt, eps;
  explicit Coef(const AdamWScalars& s)
      : decay(T(s.decay)), b1(T(s.beta1)), omb1(T(s.one_minus_beta1)), b2(T(s.beta2)), omb2(T(s.one_minus_beta2)),
        step_size(T(s.step_size)), bc2_sqrt(T(s.bc2_sqrt)), eps(T(s.eps)) {}
};

template <class T> void update_range(T* p, const T* g, T* m, T* v, int64_t n, const Coef<T>& k) {
#pragma omp parallel for if (n > 65536)
  for (int64_t i = 0; i < n; ++i) {
    const T gi = g[i];
    const T pi = p[i] * k.decay;
    const T mi = m[i] * k.b1 + k.omb1 * gi;
    const T vi = v[i] * k.b2 + k.omb2 * gi * gi;
    const T denom = std::sqrt(vi) / k.bc2_sqrt + k.eps;
    m[i] = mi;
    v[i] = vi;
    p[i] = pi - k.step_size * (mi / denom);
  }
}

}  // namespace

template <class T> void adamw_update(T* p, const T* g, T* m, T* v, int64_t n, const AdamWScalars& s) {
  update_range(p, g, m, v, n, Coef<T>(s));
}

template <class T> void adamw_update_spans(const AdamWSpan<T>* spans, int64_t count, const AdamWScalars& s) {
  const Coef<T> k(s);
  for (int64_t i = 0; i < count; ++i) update_range(spans[i].p, spans[i].g, spans[i].m, spans[i].v, spans[i].n, k);
}

template void adamw_update<float>(float*, const float*, float*, float*, int64_t, const AdamWScalars&);
template void adamw_update<double>(double*, const double*, double*, double*, int64_t, const AdamWScalars&);
template void adamw_update_spans<float>(const AdamWSpan<float>*, int64_t, const AdamWScalars&);
template void adamw_update_spans<double>(const AdamWSpan<double>*, int64_t, const AdamWScalars&);

}  // namespace waffle::kernels::cpu
