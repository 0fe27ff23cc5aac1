// lovasz_softmax against Berman et al.'s Lovasz-softmax run in real PyTorch (float64 fixtures
// from tools/reference/make_loss_fixtures.py, gradient by torch.autograd): ignored points, an
// absent class, B = 2 with a wholly ignored sample, a single valid point, 19 classes, and
// tied errors (stable order); CPU and CUDA must give the same per-point gradients.
#include <gtest/gtest.h>

#include "engine/autograd.h"
#include "engine/ops.h"
#include "tests/loss_fixture.h"
#include "tests/op_registry.h"

namespace waffle::test {
namespace {

const LossFixture& fx() {
  static const LossFixture f("lovasz.txt");
  return f;
}

std::pair<Tensor, Tensor> run_lovasz(const std::string& tag, DType dt, Device dev) {
  Tensor p = fx().f64("lv_" + tag, "probs").to(dt).to(dev).detach().set_requires_grad(true);
  Tensor loss = ops::lovasz_softmax(p, fx().i32("lv_" + tag, "labels").to(dev));
  loss.backward();
  return {loss, p.grad()};
}

const std::vector<std::string> kTags = {"odd", "ties", "b2", "single", "c19"};

TEST(Lovasz, MatchesTorchFloat64) {
  for (const auto& tag : kTags) {
    auto [loss, g] = run_lovasz(tag, DType::F64, Device::CPU);
    EXPECT_EQ(loss.ndim(), 0);
    expect_close(loss, fx().f64("lv_" + tag, "loss"), 1e-12, 0, "lv_" + tag + " loss");
    expect_close(g, fx().f64("lv_" + tag, "grad"), 1e-10, 1e-14, "lv_" + tag + " gradient");
  }
}

TEST(Lovasz, MatchesTorchFloat32) {
  for (const auto& tag : kTags) {
    auto [loss, g] = run_lovasz(tag, DType::F32, Device::CPU);
    expect_close(loss, fx().f64("lv_" + tag, "loss"), 1e-5, 0, "lv_" + tag + " f32 loss");
    // Rounding the probabilities to f32 can swap two nearly equal errors, which moves a
    // gradient entry; the 1/8-grid ("ties") case is exact in f32, so its order is certain.
    if (tag == "ties") expect_close(g, fx().f64("lv_ties", "grad"), 1e-6, 1e-8, "lv_ties f32 gradient");
  }
}

TEST(Lovasz, CudaMatchesCpuExactlyOnTies) {
  if (!have_cuda()) GTEST_SKIP() << "no CUDA device";
  for (const auto& tag : kTags) {
    auto [lc, gc] = run_lovasz(tag, DType::F32, Device::CPU);
    auto [lg, gg] = run_lovasz(tag, DType::F32, Device::CUDA);
    expect_close(lg, fx().f64("lv_" + tag, "loss"), 1e-5, 0, "lv_" + tag + " cuda loss");
    expect_close(lg, lc, 1e-6, 0, "lv_" + tag + " cuda vs cpu loss");
    // Same stable order and the same double-precision weights on both devices: the
    // gradients agree bit for bit.
    EXPECT_TRUE(bitwise_equal(gg, gc)) << "lv_" + tag + " gradient differs between CUDA and CPU";
  }
  auto [lg, gg] = run_lovasz("ties", DType::F32, Device::CUDA);
  expect_close(gg, fx().f64("lv_ties", "grad"), 1e-6, 1e-8, "lv_ties cuda gradient");
}

TEST(Lovasz, AllIgnoredGivesZero) {
  std::vector<Device> devs{Device::CPU};
  if (have_cuda()) devs.push_back(Device::CUDA);
  for (Device dev : devs) {
    Generator g(5);
    Tensor p = rand_uniform({2, 3, 4}, 0, 1, g, DType::F32, dev).set_requires_grad(true);
    Tensor loss = ops::lovasz_softmax(p, Tensor::full({2, 4}, 255, DType::I32).to(dev));
    EXPECT_EQ(loss.item(), 0.0);
    loss.backward();
    for (float v : p.grad().to(Device::CPU).to_vector<float>()) EXPECT_EQ(v, 0.f);
  }
}

// A perfect prediction has zero loss; the Lovasz extension is 1 - Jaccard on 0/1 inputs:
// predicting everything as class 0 when half the points are class 1 gives
// mean(1 - 2/4, 1 - 0/2) = 0.75 (class 0: |pred| = 4, |gt| = 2, class 1: nothing predicted).
TEST(Lovasz, OneHotPredictionsGiveOneMinusJaccard) {
  std::vector<int32_t> lab{0, 1, 0, 1};
  std::vector<double> perfect{1, 0, 1, 0, 0, 1, 0, 1}, all0{1, 1, 1, 1, 0, 0, 0, 0};
  Tensor labels = Tensor::from_vector(lab, {1, 4});
  EXPECT_EQ(ops::lovasz_softmax(Tensor::from_vector(perfect, {1, 2, 4}), labels).item(), 0.0);
  EXPECT_DOUBLE_EQ(ops::lovasz_softmax(Tensor::from_vector(all0, {1, 2, 4}), labels).item(), 0.75);
}

}  // namespace
}  // namespace waffle::test
