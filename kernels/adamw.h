// AdamW parameter update, exactly torch.optim.AdamW (amsgrad=False, foreach=False), in place:
//   p *= 1 - lr * wd
//   m  = beta1 * m + (1 - beta1) * g
//   v  = beta2 * v + (1 - beta2) * g * g
//   p -= (lr / (1 - beta1^t)) * m / (sqrt(v) / sqrt(1 - beta2^t) + eps)
// The step scalars are computed once on the host in double (adamw_scalars), as PyTorch does in
// Python; the per-element arithmetic runs in the buffer's type in PyTorch's operation order.
// Layout: p, g, m, v are flat buffers of n elements (any tensor shape, contiguous).
// Two entry points:
//  - adamw_update: one buffer of n elements. A trainer that keeps every parameter (and its
//    gradient and moments) in one flat buffer updates the whole model with one launch.
//  - adamw_update_spans: a table of spans (p, g, m, v, n), each at most kAdamWSpanElems long
//    (adamw_split_spans cuts tensors into such spans), one CUDA block per span: the whole
//    model in one launch even when the tensors live in separate allocations.
// cpu: OpenMP over elements. cuda: grid-stride loop; elementwise, so trivially deterministic.
#pragma once
#include <cmath>
#include <cstdint>
#include <vector>

#include "kernels/common.h"

namespace waffle::kernels {

struct AdamWScalars {
  double decay = 1;      // 1 - lr * wd
  double beta1 = 0.9, one_minus_beta1 = 0.1;
  double beta2 = 0.999, one_minus_beta2 = 0.001;
  double step_size = 0;  // lr / (1 - beta1^t)
  double bc2_sqrt = 1;   // sqrt(1 - beta2^t)
  double eps = 1e-8;
};

// step is 1-based (the count after this update, as PyTorch's state['step']).
inline AdamWScalars adamw_scalars(double lr, double beta1, double beta2, double eps, double weight_decay,
                                  int64_t step) {
  AdamWScalars s;
  s.decay = 1 - lr * weight_decay;
  s.beta1 = beta1;
  s.one_minus_beta1 = 1 - beta1;
  s.beta2 = beta2;
  s.one_minus_beta2 = 1 - beta2;
  s.step_size = lr / (1 - std::pow(beta1, double(step)));
  s.bc2_sqrt = std::sqrt(1 - std::pow(beta2, double(step)));
  s.eps = eps;
  return s;
}

template <class T> struct AdamWSpan {
  T* p;
  const T* g;
  T* m;
  T* v;
  int64_t n;
};

constexpr int64_t kAdamWSpanElems = 8192;

// Cuts each tensor (a span of any length) into spans of at most max_elems elements, in order.
template <class T>
std::vector<AdamWSpan<T>> adamw_split_spans(const std::vector<AdamWSpan<T>>& tensors,
                                            int64_t max_elems = kAdamWSpanElems) {
  std::vector<AdamWSpan<T>> out;
  for (const auto& t : tensors)
    for (int64_t o = 0; o < t.n; o += max_elems)
      out.push_back({t.p + o, t.g + o, t.m + o, t.v + o, t.n - o < max_elems ? t.n - o : max_elems});
  return out;
}

namespace cpu {
template <class T> void adamw_update(T* p, const T* g, T* m, T* v, int64_t n, const AdamWScalars& s);
template <class T> void adamw_update_spans(const AdamWSpan<T>* spans, int64_t count, const AdamWScalars& s);
}  // namespace cpu

namespace cuda {
void adamw_update(float* p, const float* g, float* m, float* v, int64_t n, const AdamWScalars& s, Stream st);
// spans: a DEVICE array of `count` spans, each of at most kAdamWSpanElems elements.
void adamw_update_spans(const AdamWSpan<float>* spans, int64_t count, const AdamWScalars& s, Stream st);
}  // namespace cuda

}  // namespace waffle::kernels
