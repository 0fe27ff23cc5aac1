// The warpgroup-product probe (kernels/cuda/peak_wgmma.cu, bench/bench_wgmma_peak.cpp) multiplies
// what it says it does: every element is 1, so each thread's accumulators must sum to the k
// columns its products took, exactly (integers below 2^24 in fp32), in every form the benchmark
// times. Otherwise its FLOP rate would time something else.
#include <gtest/gtest.h>

#include <vector>

#include "engine/tensor.h"
#include "tests/op_registry.h"

#ifdef WAFFLE_WITH_CUDA
#include "kernels/device.h"
#include "kernels/wgmma_probe.h"

namespace waffle {
namespace {

TEST(WgmmaProbeCuda, EveryFormMultipliesEveryStep) {
  if (!test::have_cuda()) GTEST_SKIP() << "no CUDA device";
  if (!test::wgmma_expected()) GTEST_SKIP() << "not a compute capability 9.0 device with sm_90a code in the build";
  struct Form {
    int n;
    bool rs;
    int warpgroups, accumulators, steps;
  };
  for (const bool tf32 : {false, true})
    for (const Form& f : {Form{128, false, 2, 1, 4}, Form{128, true, 2, 1, 4}, Form{128, false, 4, 1, 4},
                          Form{128, false, 3, 2, 4}, Form{128, true, 2, 2, 4}, Form{128, false, 2, 1, 8},
                          Form{128, true, 2, 1, 8}, Form{256, false, 3, 1, 4}, Form{256, true, 2, 1, 4}}) {
      kernels::cuda::WgmmaProbe p;
      p.tf32 = tf32, p.n = f.n, p.rs = f.rs, p.warpgroups = f.warpgroups, p.accumulators = f.accumulators;
      p.steps = f.steps;
      p.blocks = 3, p.groups = 6;
      SCOPED_TRACE(::testing::Message() << (tf32 ? "tf32" : "f16") << " n " << f.n << (f.rs ? " rs" : " ss") << " wg "
                                        << f.warpgroups << " acc " << f.accumulators << " steps " << f.steps);
      ASSERT_TRUE(kernels::cuda::wgmma_probe_serves(p));
      Tensor out = Tensor::full({int64_t(p.blocks) * 128 * p.warpgroups}, -1.0, DType::F32, Device::CUDA);
      ASSERT_TRUE(kernels::cuda::wgmma_probe(p, out.data<float>(), kernels::cuda::current_stream()));
      const std::vector<float> sums = out.to(Device::CPU).to_vector<float>();
      int64_t wrong = 0;
      for (const float v : sums) wrong += v != static_cast<float>(p.expected_sum_per_thread());
      EXPECT_EQ(wrong, 0) << "of " << sums.size() << " threads; the first " << sums[0] << ", expected "
                          << p.expected_sum_per_thread();
    }
  kernels::cuda::WgmmaProbe too_many;
  too_many.n = 256, too_many.warpgroups = 4;
  EXPECT_FALSE(kernels::cuda::wgmma_probe_serves(too_many)) << "128 accumulators a thread leave no room for four";
}

}  // namespace
}  // namespace waffle
#endif
