// channel_mix_train (a training layer's channel mix in one op) against the unfused ops it
// replaces, batch_norm -> conv1x1 -> relu -> conv1x1 -> scaled_residual: on the CPU the same
// kernels in the same order, so y, the running statistics and every gradient bit for bit; on
// CUDA (its own products and passes) within fp32 rounding, at the training shape. The registry
// (tests/cases/channel_mix_train_cases.cpp) has its finite-difference and CUDA-vs-CPU checks.
#include <gtest/gtest.h>

#include "engine/autograd.h"
#include "engine/ops.h"
#include "engine/precision.h"
#include "engine/random.h"
#include "kernels/device.h"
#include "tests/op_registry.h"
#include "tests/test_util.h"

namespace waffle {
namespace {

struct Inputs {
  Tensor x, bn_w, bn_b, w1, b1, w2, b2, scale, g;
};
// clear_relu: w1 / 16 and b1 + 8, the hidden layer's inputs about N(8, 1.5): clear of the
// ReLU's kink, where two roundings could take different sides.
Inputs make_inputs(int64_t B, int64_t F, int64_t H, int64_t N, Device d, bool clear_relu = false) {
  Generator gen(7);
  auto r = [&](Shape s) { return randn(s, gen).to(d); };
  Inputs in{r({B, F, N}), r({F}), r({F}), r({H, F, 1}), r({H}), r({F, H, 1}), r({F}), r({F}), r({B, F, N})};
  if (clear_relu) {
    in.w1 = ops::scale(in.w1, 1.0 / 16);
    in.b1 = ops::add(in.b1, Tensor::full({H}, 8.0, DType::F32, d));
  }
  return in;
}

struct Result {
  Tensor y, running_mean, running_var;
  std::vector<Tensor> grads;  // x, bn weight, bn bias, w1, b1, w2, b2, scale
};
Result run(bool fused, const Inputs& in, const std::vector<double>& keep) {
  std::vector<Tensor> p;
  for (const Tensor* t : {&in.x, &in.bn_w, &in.bn_b, &in.w1, &in.b1, &in.w2, &in.b2, &in.scale})
    p.push_back(t->detach().contiguous().set_requires_grad());
  const int64_t F = in.x.size(1);
  Tensor rm = Tensor::zeros({F}, DType::F32, in.x.device()), rv = Tensor::full({F}, 1.0, DType::F32, in.x.device());
  Tensor y;
  if (fused) {
    y = ops::channel_mix_train(p[0], ops::BatchNormArgs{p[1], p[2], rm, rv, 0.1, 1e-5}, p[3], p[4], p[5], p[6], p[7], keep);
  } else {
    Tensor h = ops::batch_norm(p[0], p[1], p[2], rm, rv, true, 0.1, 1e-5);
    h = ops::conv1x1(ops::relu(ops::conv1x1(h, p[3], p[4])), p[5], p[6]);
    y = ops::scaled_residual(p[0], h, p[7], keep);
  }
  y.backward(in.g);
  Result r{y.detach(), rm, rv, {}};
  for (Tensor& t : p) r.grads.push_back(t.grad());
  return r;
}

const char* kNames[] = {"x", "bn weight", "bn bias", "w1", "b1", "w2", "b2", "scale"};

TEST(ChannelMixTrain, IsTheUnfusedOpsBitForBitOnTheCpu) {
  for (auto keep : {std::vector<double>{}, std::vector<double>{1.25, 0.0, 1.25}}) {
    const Inputs in = make_inputs(3, 12, 20, 37, Device::CPU);
    const Result a = run(true, in, keep), b = run(false, in, keep);
    EXPECT_TRUE(test::bitwise_equal(a.y, b.y));
    EXPECT_TRUE(test::bitwise_equal(a.running_mean, b.running_mean));
    EXPECT_TRUE(test::bitwise_equal(a.running_var, b.running_var));
    for (size_t i = 0; i < a.grads.size(); ++i) {
      ASSERT_TRUE(a.grads[i].defined() && b.grads[i].defined()) << kNames[i];
      EXPECT_EQ(a.grads[i].shape(), b.grads[i].shape()) << kNames[i];
      EXPECT_TRUE(test::bitwise_equal(a.grads[i], b.grads[i])) << kNames[i] << (keep.empty() ? "" : ", keep");
    }
    EXPECT_FALSE(test::bitwise_equal(a.y, in.x)) << "the mix added nothing";
  }
}

// CUDA's form (folded LayerScale, BatchNorm's sums through Q) against the unfused CUDA ops,
// strict fp32, at the training shape: rounding-level differences only.
TEST(ChannelMixTrain, CudaMatchesTheUnfusedCudaOpsAtTheTrainingShape) {
  if (kernels::cuda::device_count() == 0) GTEST_SKIP() << "no CUDA device";
  const Inputs in = make_inputs(4, 256, 256, 20000, Device::CUDA, true);
  for (auto keep : {std::vector<double>{}, std::vector<double>{1.25, 0.0, 1.25, 1.25}}) {
    const Result a = run(true, in, keep), b = run(false, in, keep);
    EXPECT_LE(test::rel_l2(a.y, b.y), 1e-5);
    EXPECT_LE(test::rel_l2(a.running_mean, b.running_mean), 1e-5);
    EXPECT_LE(test::rel_l2(a.running_var, b.running_var), 1e-5);
    for (size_t i = 0; i < a.grads.size(); ++i)
      EXPECT_LE(test::rel_l2(a.grads[i], b.grads[i]), 1e-5) << kNames[i] << (keep.empty() ? "" : ", keep");
  }
}

// In TF32 (the products' inputs rounded to 10 mantissa bits, 2^-11 relative; four products
// chained in backward) against the strict separate ops: agreement to a few 1e-3.
TEST(ChannelMixTrain, CudaTf32StaysNearStrictFp32) {
  if (kernels::cuda::device_count() == 0) GTEST_SKIP() << "no CUDA device";
  const Inputs in = make_inputs(4, 256, 256, 20000, Device::CUDA, true);
  const Result strict = run(false, in, {});
  Result fast;
  {
    MatmulPrecisionGuard tf32(MatmulPrecision::TF32);
    fast = run(true, in, {});
  }
  EXPECT_LE(test::rel_l2(fast.y, strict.y), 5e-3);
  for (size_t i = 0; i < fast.grads.size(); ++i)
    EXPECT_LE(test::rel_l2(fast.grads[i], strict.grads[i]), 5e-3) << kNames[i];
  // The fused op in strict fp32 differs from the separate ops by fp32 rounding only (~1e-7):
  // TF32 must move it by far more, else the products did not use it.
  const Result strict_fused = run(true, in, {});
  EXPECT_GT(test::rel_l2(fast.grads[3], strict_fused.grads[3]), 1e-5) << "TF32 was not used";
}

TEST(ChannelMixTrain, NamesAMismatchedWeight) {
  Inputs in = make_inputs(2, 6, 6, 5, Device::CPU);
  try {
    ops::channel_mix_train(in.x, ops::BatchNormArgs{in.bn_w, in.bn_b, Tensor(), Tensor()}, in.w2.reshape({6, 6, 1}),
                           in.b1, test::randn_cpu({5, 6, 1}, 3), in.b2, in.scale, {});
    FAIL() << "no error";
  } catch (const Error& e) {
    EXPECT_NE(std::string(e.what()).find("w2"), std::string::npos) << e.what();
  }
  EXPECT_THROW(ops::channel_mix_train(in.x, ops::BatchNormArgs{in.bn_w, in.bn_b, Tensor(), Tensor()}, in.w1, in.b1,
                                      in.w2, in.b2, in.scale, {1.0}),
               Error);
}

}  // namespace
}  // namespace waffle
