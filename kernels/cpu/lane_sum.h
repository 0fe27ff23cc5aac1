// Sums of many terms in double, in 8 fixed lanes added in a fixed order: the compiler vectorizes
// the lanes, where one running sum is a chain of dependent adds (4 cycles each), and the result
// depends only on n, never on the thread count. Internal to kernels/cpu (the reductions of the
// per-channel statistics and weight gradients).
#pragma once
#include <cstdint>

namespace waffle::kernels::cpu {

// sum over v in [0, n) of term(v), term returning double.
template <class Term> inline double lane_sum(int64_t n, Term term) {
  constexpr int kLanes = 8;
  double l[kLanes] = {};
  int64_t v = 0;
  for (; v + kLanes <= n; v += kLanes)
    for (int j = 0; j < kLanes; ++j) l[j] += term(v + j);
  for (; v < n; ++v) l[0] += term(v);
  return ((l[0] + l[1]) + (l[2] + l[3])) + ((l[4] + l[5]) + (l[6] + l[7]));
}

}  // namespace waffle::kernels::cpu
