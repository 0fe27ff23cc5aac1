// Whether the wgmma kernels run (kernels/fused.h: wgmma_built, wgmma_on, set_wgmma).
#include <atomic>
#include <cstdlib>
#include <cstring>

#include "kernels/cuda/check.cuh"
#include "kernels/fused.h"

namespace waffle::kernels::cuda {
namespace {

// Whether the wgmma kernels run where they serve, unless WAFFLE_WGMMA says otherwise ("0" or
// "1": a whole pipeline timed both ways in one run).
// Off until a GPU run has verified them (session 15 built them without one): WAFFLE_WGMMA=1.
constexpr bool kOnByDefault = false;
std::atomic<bool>& enabled() {
  static std::atomic<bool> on{[] {
    const char* v = std::getenv("WAFFLE_WGMMA");
    return v && std::strcmp(v, "0") == 0 ? false : v && std::strcmp(v, "1") == 0 ? true : kOnByDefault;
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

bool set_wgmma(bool on) { return enabled().exchange(on); }

}  // namespace waffle::kernels::cuda
