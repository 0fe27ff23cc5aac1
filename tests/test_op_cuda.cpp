// CUDA against CPU for every case of the op registry: outputs and every input gradient under
// the same random upstream gradient, in f32; then bitwise determinism of two CUDA runs.
// Skipped (not failed) when there is no GPU.
#include <gtest/gtest.h>

#include "tests/op_check_util.h"

namespace waffle::test {
namespace {

class CudaVsCpu : public ::testing::TestWithParam<std::string> {};

TEST_P(CudaVsCpu, ForwardAndGradientsMatchCpu) {
  if (!have_cuda()) GTEST_SKIP() << "no CUDA device";
  const OpCase& c = find_case(GetParam());
  auto inputs = make_inputs(c, DType::F32, 4321);
  CaseRun cpu = run_case(c, inputs, Device::CPU, 77);
  CaseRun gpu = run_case(c, inputs, Device::CUDA, 77);
  ASSERT_EQ(cpu.outputs.size(), gpu.outputs.size());
  for (size_t i = 0; i < cpu.outputs.size(); ++i) {
    ASSERT_EQ(gpu.outputs[i].device(), Device::CUDA) << c.name << " output " << i;
    EXPECT_LE(rel_l2(gpu.outputs[i], cpu.outputs[i]), c.cuda_tol) << c.name << " output " << i;
  }
  for (size_t i = 0; i < cpu.grads.size(); ++i) {
    if (!cpu.grads[i].defined()) continue;
    ASSERT_TRUE(gpu.grads[i].defined()) << c.name << " input " << i;
    EXPECT_LE(rel_l2(gpu.grads[i], cpu.grads[i]), c.cuda_tol) << c.name << " grad of input " << i;
  }
  // CUDA inputs that the op mutates (running statistics) must match too.
  for (size_t i = 0; i < inputs.size(); ++i)
    EXPECT_LE(rel_l2(gpu.inputs[i], cpu.inputs[i]), c.cuda_tol) << c.name << " input " << i << " after the op";
}

TEST_P(CudaVsCpu, DeterministicOnCuda) {
  if (!have_cuda()) GTEST_SKIP() << "no CUDA device";
  const OpCase& c = find_case(GetParam());
  auto inputs = make_inputs(c, DType::F32, 555);
  CaseRun a = run_case(c, inputs, Device::CUDA, 5);
  CaseRun b = run_case(c, inputs, Device::CUDA, 5);
  for (size_t i = 0; i < a.outputs.size(); ++i)
    EXPECT_TRUE(bitwise_equal(a.outputs[i], b.outputs[i])) << c.name << " output " << i;
  for (size_t i = 0; i < a.grads.size(); ++i) {
    if (a.grads[i].defined()) {
      EXPECT_TRUE(bitwise_equal(a.grads[i], b.grads[i])) << c.name << " grad of input " << i;
    }
  }
}

INSTANTIATE_TEST_SUITE_P(Ops, CudaVsCpu, ::testing::ValuesIn(case_names()),
                         [](const auto& info) { return info.param; });

}  // namespace
}  // namespace waffle::test
