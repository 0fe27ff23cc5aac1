// Whether the wgmma kernels run (kernels/fused.h: wgmma_built, wgmma_on, set_wgmma).
#include <atomic>
#include <cstdlib>
#include <cstring>

#include "kernels/cuda/check.cuh"
#include "kernels/fused.h"

namespace waffle::kernels::cuda {
namespace {

// On unless WAFFLE_WGMMA=0 (so that a whole pipeline can be timed both ways in one run).
std::atomic<bool>& enabled() {
  static std::atomic<bool> on{[] {
    const char* v = std::getenv("WAFFLE_WGMMA");
    return !(v && std::strcmp(v, "0") == 0);
  }()};
  return on;
}

}  // namespace

bool wgmma_built() {
#if defined(WAFFLE_WGMMA)
  return true;
#else
  return false;
#endif
}

bool wgmma_on() {
  static const bool hopper =
      device_major() == 9 && device_attribute<cudaDevAttrComputeCapabilityMinor>() == 0;
  return wgmma_built() && hopper && enabled();
}

void set_wgmma(bool on) { enabled() = on; }

}  // namespace waffle::kernels::cuda
