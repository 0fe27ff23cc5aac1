// The max-over-neighbours rule of every kernel that takes one (max_k, edge_conv_max; CPU and
// CUDA): strictly greater keeps the first of equal values, and a NaN is taken once and kept
// (as PyTorch's max).
#pragma once
#include <cmath>

#include "kernels/common.h"

namespace waffle::kernels {

template <class T> WAFFLE_HD inline bool max_beats(T v, T best) {
#if defined(__CUDA_ARCH__)
  return v > best || (isnan(v) && !isnan(best));
#else
  return v > best || (std::isnan(v) && !std::isnan(best));
#endif
}

}  // namespace waffle::kernels
