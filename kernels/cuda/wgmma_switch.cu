// Whether the wgmma kernels run (kernels/fused.h: wgmma_built, wgmma_on, set_wgmma).
#include <array>
#include <atomic>
#include <cstdlib>
#include <string>

#include "kernels/cuda/check.cuh"
#include "kernels/fused.h"

namespace waffle::kernels::cuda {
namespace {

constexpr int kKernels = 4;
// Whether each wgmma kernel runs where it serves, unless WAFFLE_WGMMA says otherwise.
// Measured on an H100 (bench/RESULTS.md): the channel mix's TMA form 0.058 ms against the cuBLASLt
// products' 0.075 (session 17: on); the embedding with its hidden layer from the tensor cores
// 0.479 ms against the wmma kernel's 1.03 (session 18: on; its first form, 1.91, was off); the
// TF32 embedding on TF32 wgmma: the L48 TF32 network 12.8 ms against 14.2 with cuBLAS's chunks
// (session 19: on); the TF32 channel mix with the gather inside, 0.125 ms a layer against the
// f32 gather pass + cuBLASLt's products' 0.173, the L48 TF32 network 10.8 ms against 12.7,
// labels 99.994 % of strict's over the real scans with its operands rounded (session 20: on).
constexpr std::array<bool, kKernels> kOnByDefault = {true, true, true, true};
constexpr std::array<const char*, kKernels> kNames = {"channel_mix", "embedding", "embedding_tf32", "channel_mix_tf32"};

// WAFFLE_WGMMA: "1" all, "0" none, or a comma-separated list of kNames (A/B timings of a whole
// pipeline in one run).
bool initial(WgmmaKernel k) {
  const char* v = std::getenv("WAFFLE_WGMMA");
  if (!v) return kOnByDefault[int(k)];
  const std::string s = v;
  if (s == "1" || s == "0") return s == "1";
  return ("," + s + ",").find(std::string(",") + kNames[int(k)] + ",") != std::string::npos;
}

std::atomic<bool>& enabled(WgmmaKernel k) {
  static std::array<std::atomic<bool>, kKernels> on{initial(WgmmaKernel::kChannelMix), initial(WgmmaKernel::kEmbedding),
                                                    initial(WgmmaKernel::kEmbeddingTf32),
                                                    initial(WgmmaKernel::kChannelMixTf32)};
  return on[int(k)];
}

}  // namespace

bool wgmma_built() {
#if defined(WAFFLE_WGMMA)
  return true;
#else
  return false;
#endif
}

bool wgmma_device() {
  static const bool hopper = device_major() == 9 && device_attribute<cudaDevAttrComputeCapabilityMinor>() == 0;
  return wgmma_built() && hopper;
}

bool wgmma_on(WgmmaKernel k) { return wgmma_device() && enabled(k); }

bool set_wgmma(WgmmaKernel k, bool on) { return enabled(k).exchange(on); }

}  // namespace waffle::kernels::cuda
