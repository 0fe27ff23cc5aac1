// CPU full sum (see kernels/reduce.h): fixed 16k-element chunks, combined in order.
#include <vector>

#include "kernels/reduce.h"

namespace waffle::kernels::cpu {

template <class T> void sum_fwd(const T* x, int64_t n, T* out) {
  constexpr int64_t kChunk = 16384;
  const int64_t chunks = (n + kChunk - 1) / kChunk;
  std::vector<double> part(chunks, 0.0);
#pragma omp parallel for if (chunks > 1)
  for (int64_t c = 0; c < chunks; ++c) {
    double acc = 0;
    const int64_t end = (c + 1) * kChunk < n ? (c + 1) * kChunk : n;
    for (int64_t i = c * kChunk; i < end; ++i) acc += x[i];
    part[c] = acc;
  }
  double total = 0;
  for (double p : part) total += p;
  *out = static_cast<T>(total);
}
template void sum_fwd<float>(const float*, int64_t, float*);
template void sum_fwd<double>(const double*, int64_t, double*);

}  // namespace waffle::kernels::cpu
