// softmax, log_softmax and cross_entropy against real PyTorch (float64 fixtures from
// tools/reference/make_loss_fixtures.py): values and gradients, numerically large logits,
// ignore_index inside the class range; the all-ignored convention; label errors.
#include <gtest/gtest.h>

#include "engine/autograd.h"
#include "engine/ops.h"
#include "tests/loss_fixture.h"
#include "tests/op_registry.h"

namespace waffle::test {
namespace {

const LossFixture& fx() {
  static const LossFixture f("softmax.txt");
  return f;
}

// y = fn(x) and d sum(y * up) / dx, in dtype on device.
std::pair<Tensor, Tensor> run_softmax(bool log, const std::string& c, DType dt, Device dev) {
  Tensor x = fx().f64(c, "x").to(dt).to(dev).detach().set_requires_grad(true);
  Tensor y = log ? ops::log_softmax(x) : ops::softmax(x);
  ops::sum(ops::mul(y, fx().f64(c, "up").to(dt).to(dev))).backward();
  return {y, x.grad()};
}

TEST(Softmax, MatchesTorchFloat64) {
  for (std::string tag : {"odd", "big"}) {
    for (bool log : {false, true}) {
      const std::string n = std::string(log ? "lsm" : "sm"), c = "softmax_" + tag;
      auto [y, g] = run_softmax(log, c, DType::F64, Device::CPU);
      // x - lse cancels for the dominant class: errors scale with |x| (~1e3 in "big")
      const double atol = tag == "big" ? 1e-12 : 1e-15;
      expect_close(y, fx().f64(c, n + "_y"), 1e-12, atol, c + " " + n + " value");
      expect_close(g, fx().f64(c, n + "_grad"), 1e-10, 1e-13, c + " " + n + " gradient");
    }
  }
}

TEST(Softmax, MatchesTorchFloat32) {
  for (std::string tag : {"odd", "big"}) {
    for (bool log : {false, true}) {
      const std::string n = std::string(log ? "lsm" : "sm"), c = "softmax_" + tag;
      auto [y, g] = run_softmax(log, c, DType::F32, Device::CPU);
      // the inputs themselves are rounded to f32: errors scale with |x| (up to ~1.6e3 in "big")
      const double atol = tag == "big" ? 1e-4 : 1e-6;
      expect_close(y, fx().f64(c, n + "_y"), 1e-5, atol, c + " " + n + " f32 value");
      expect_close(g, fx().f64(c, n + "_grad"), 1e-4, atol, c + " " + n + " f32 gradient");
    }
  }
}

TEST(Softmax, CudaMatchesTorch) {
  if (!have_cuda()) GTEST_SKIP() << "no CUDA device";
  for (std::string tag : {"odd", "big"}) {
    for (bool log : {false, true}) {
      const std::string n = std::string(log ? "lsm" : "sm"), c = "softmax_" + tag;
      auto [y, g] = run_softmax(log, c, DType::F32, Device::CUDA);
      const double atol = tag == "big" ? 1e-4 : 1e-6;
      expect_close(y, fx().f64(c, n + "_y"), 1e-5, atol, c + " " + n + " cuda value");
      expect_close(g, fx().f64(c, n + "_grad"), 1e-4, atol, c + " " + n + " cuda gradient");
    }
  }
}

std::pair<Tensor, Tensor> run_ce(const std::string& tag, DType dt, Device dev) {
  const std::string c = "ce_" + tag;
  Tensor x = fx().f64(c, "logits").to(dt).to(dev).detach().set_requires_grad(true);
  const int ignore = static_cast<int>(fx().param(c, "ignore"));
  Tensor loss = ops::cross_entropy(x, fx().i32(c, "labels").to(dev), ignore);
  loss.backward();
  return {loss, x.grad()};
}

TEST(CrossEntropy, MatchesTorch) {
  for (std::string tag : {"odd", "ign3", "big"}) {
    auto [loss, g] = run_ce(tag, DType::F64, Device::CPU);
    EXPECT_EQ(loss.ndim(), 0);
    expect_close(loss, fx().f64("ce_" + tag, "loss"), 1e-12, 0, "ce_" + tag + " loss");
    expect_close(g, fx().f64("ce_" + tag, "grad"), 1e-10, 1e-14, "ce_" + tag + " gradient");
    auto [l32, g32] = run_ce(tag, DType::F32, Device::CPU);
    expect_close(l32, fx().f64("ce_" + tag, "loss"), 1e-5, 0, "ce_" + tag + " f32 loss");
    expect_close(g32, fx().f64("ce_" + tag, "grad"), 1e-4, 1e-6, "ce_" + tag + " f32 gradient");
  }
}

TEST(CrossEntropy, CudaMatchesTorch) {
  if (!have_cuda()) GTEST_SKIP() << "no CUDA device";
  for (std::string tag : {"odd", "ign3", "big"}) {
    auto [loss, g] = run_ce(tag, DType::F32, Device::CUDA);
    expect_close(loss, fx().f64("ce_" + tag, "loss"), 1e-5, 0, "ce_" + tag + " cuda loss");
    expect_close(g, fx().f64("ce_" + tag, "grad"), 1e-4, 1e-6, "ce_" + tag + " cuda gradient");
  }
}

// PyTorch returns NaN (0 / 0) when every label is ignored; we return 0 and a zero gradient.
TEST(CrossEntropy, AllIgnoredGivesZeroNotNaN) {
  EXPECT_EQ(fx().param("ce_all_ignored", "torch_isnan"), 1.0) << "the fixture records what PyTorch does";
  std::vector<Device> devs{Device::CPU};
  if (have_cuda()) devs.push_back(Device::CUDA);
  for (Device dev : devs) {
    Generator g(3);
    Tensor x = randn({2, 4, 6}, g, DType::F32, dev).set_requires_grad(true);
    Tensor labels = Tensor::full({2, 6}, 255, DType::I32).to(dev);
    Tensor loss = ops::cross_entropy(x, labels);
    EXPECT_EQ(loss.item(), 0.0);
    loss.backward();
    EXPECT_EQ(rel_l2(x.grad(), Tensor::zeros({2, 4, 6})), 0.0);
    for (float v : x.grad().to(Device::CPU).to_vector<float>()) EXPECT_EQ(v, 0.f);
  }
}

void expect_label_error(Device dev, int32_t bad, const std::string& op) {
  Tensor x = Tensor::zeros({2, 5, 4}, DType::F32, dev);
  std::vector<int32_t> lab{0, 1, 255, 4, 2, 3, bad, 1};  // the bad one at b=1, n=2
  Tensor labels = Tensor::from_vector(lab, {2, 4}).to(dev);
  try {
    if (op == "cross_entropy") ops::cross_entropy(x, labels);
    else ops::lovasz_softmax(x, labels);
    ADD_FAILURE() << op << " accepted label " << bad;
  } catch (const Error& e) {
    const std::string msg = e.what();
    EXPECT_NE(msg.find(op), std::string::npos) << msg;
    EXPECT_NE(msg.find("label " + std::to_string(bad)), std::string::npos) << msg;
    EXPECT_NE(msg.find("b=1, n=2"), std::string::npos) << msg;
  }
}

TEST(CrossEntropy, OutOfRangeLabelIsAClearError) {
  std::vector<Device> devs{Device::CPU};
  if (have_cuda()) devs.push_back(Device::CUDA);
  for (Device dev : devs)
    for (int32_t bad : {5, -1, 254, 256})
      for (std::string op : {"cross_entropy", "lovasz_softmax"}) expect_label_error(dev, bad, op);
}

TEST(CrossEntropy, ShapeErrors) {
  Tensor x = Tensor::zeros({2, 5, 4});
  EXPECT_THROW(ops::cross_entropy(x, Tensor::zeros({2, 5}, DType::I32)), Error);   // wrong N
  EXPECT_THROW(ops::cross_entropy(x, Tensor::zeros({2, 4}, DType::F32)), Error);   // float labels
  EXPECT_THROW(ops::cross_entropy(Tensor::zeros({2, 5}), Tensor::zeros({2}, DType::I32)), Error);  // not [B, C, N]
  EXPECT_THROW(ops::softmax(Tensor::zeros({7})), Error);
}

}  // namespace
}  // namespace waffle::test
