// Full reductions of a contiguous buffer to one value. Deterministic on both devices: the
// buffer is cut into fixed chunks whose partial sums are combined in a fixed order, so the
// result does not depend on the thread count or scheduling.
// cpu: templated on float/double, double accumulators. cuda: float, two passes.
#pragma once
#include <cstdint>

#include "kernels/common.h"

namespace waffle::kernels {
namespace cpu {
template <class T> void sum_fwd(const T* x, int64_t n, T* out);
}
namespace cuda {
// `workspace` needs sum_workspace_floats(n) floats of device memory.
int64_t sum_workspace_floats(int64_t n);
void sum_fwd(const float* x, int64_t n, float* out, float* workspace, Stream s);
}  // namespace cuda
}  // namespace waffle::kernels
