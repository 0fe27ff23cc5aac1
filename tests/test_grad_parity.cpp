// Gradient parity with PyTorch (issue 5): for fixed weights and a fixed batch of two real
// crops of SemanticKITTI (padded to one size; no randomness: drop 0, no augmentation), one
// training-mode forward (BatchNorm batch statistics), the loss CE + Lovasz-softmax and its
// backward. The fixtures (tests/fixtures/train/*.grad.safetensors) were computed with real
// PyTorch by tools/reference/train_ref.py grad, in float32 (what PyTorch trains with) and in
// float64 (the exact gradient). Checked: the loss within 1e-5 relative; every parameter's
// gradient within 1e-4 of PyTorch's fp32 gradient (max |ours - torch| / max |torch| per
// tensor) wherever that one is accurate (within 5e-5 of float64). Some gradients are
// ill-conditioned in fp32 (the input norm's sums +-terms over all neighbour differences;
// PyTorch fp32 is 1e-4..3e-4 off there): those must be within max(1e-4, 2 x PyTorch's error) of
// the float64 gradient. A gradient that is analytically zero (embed.conv2.0.bias: BatchNorm(F)
// with batch statistics follows) must be at fp32 noise level, below 1e-6 of the largest.
// (Seen on CPU: every gradient within 1.2e-6 of float64.) Also the BatchNorm running
// statistics after the pass. WaffleAndRange and WaffleIron; on CUDA too when a GPU is present;
// WaffleAndRange also with activation recomputation.
#include <gtest/gtest.h>

#include <cmath>
#include <map>

#include "engine/autograd.h"
#include "io/safetensors.h"
#include "kernels/device.h"
#include "model/network.h"
#include "model/trainer.h"

namespace waffle {
namespace {

struct GradFixture {
  ModelConfig cfg;
  StateDict weights;
  NetworkInput in;
  Tensor labels;
  std::map<std::string, Tensor> grads, grads64, running;
  double loss = 0, ce = 0, lovasz = 0;
};

GradFixture load(const std::string& name) {
  const std::string path = std::string(WAFFLE_SOURCE_DIR) + "/tests/fixtures/train/" + name + ".grad.safetensors";
  io::SafetensorsFile f = io::load_safetensors(path);
  std::map<std::string, std::string> meta(f.metadata.begin(), f.metadata.end());
  GradFixture g;
  g.cfg = parse_model_config(meta.at("config"), path);
  g.loss = std::stod(meta.at("loss"));
  g.ce = std::stod(meta.at("ce"));
  g.lovasz = std::stod(meta.at("lovasz"));
  std::map<std::string, Tensor> io;
  for (auto& [k, t] : f.tensors) {
    if (k.rfind("weights.", 0) == 0) g.weights.emplace_back(k.substr(8), t);
    else if (k.rfind("grad.", 0) == 0) g.grads[k.substr(5)] = t;
    else if (k.rfind("grad64.", 0) == 0) g.grads64[k.substr(7)] = t;
    else if (k.rfind("running.", 0) == 0) g.running[k.substr(8)] = t;
    else io[k] = t;
  }
  g.in = {io.at("feats"), io.at("cells"), io.at("occupied"), io.at("neighbors")};
  g.labels = io.at("labels");
  return g;
}

double max_abs(const Tensor& a) {
  double m = 0;
  for (float v : a.to(Device::CPU).contiguous().to_vector<float>()) m = std::max(m, double(std::abs(v)));
  return m;
}

double rel_max_diff(const Tensor& a, const Tensor& b) {
  auto x = a.to(Device::CPU).contiguous().to_vector<float>(), y = b.to(Device::CPU).contiguous().to_vector<float>();
  double num = 0, den = 0;
  for (size_t i = 0; i < x.size(); ++i) {
    num = std::max(num, std::abs(double(x[i]) - double(y[i])));
    den = std::max(den, std::abs(double(y[i])));
  }
  return den > 0 ? num / den : num;
}

void check_case(const std::string& name, Device dev, bool recompute = false,
                TrainingFusion fusion = TrainingFusion::Auto,
                SpatialMix::GridBranch grid = SpatialMix::GridBranch::Auto) {
  GradFixture g = load(name);
  ASSERT_EQ(g.cfg.drop, 0.0) << name << ": parity needs drop 0";
  Segmenter net(g.cfg);
  net.load_state_dict(g.weights, name);
  net.to(dev);
  net.set_requires_grad(true);
  net.train(true);
  net.set_recompute(recompute);
  net.set_training_fusion(fusion);
  net.set_grid_branch(grid);
  NetworkInput in{g.in.feats.to(dev), g.in.cells.to(dev), g.in.occupied.to(dev), g.in.neighbors.to(dev)};
  Tensor logits = net.forward(in);
  model::LossParts L = model::segmentation_loss(logits, g.labels.to(dev), g.cfg.train.lovasz);
  EXPECT_NEAR(L.total.item(), g.loss, 1e-5 * std::abs(g.loss)) << name;
  EXPECT_NEAR(L.ce.item(), g.ce, 1e-5 * std::abs(g.ce)) << name;
  EXPECT_NEAR(L.lovasz.item(), g.lovasz, 1e-5 * std::abs(g.lovasz)) << name;
  L.total.backward();
  size_t checked = 0, by_float64 = 0;
  double worst = 0, largest = 0, worst64 = 0;
  std::string worst_name;
  for (auto& [k, t] : g.grads64) largest = std::max(largest, max_abs(t));
  for (auto& [pname, p] : net.named_parameters()) {
    auto it = g.grads.find(pname);
    ASSERT_NE(it, g.grads.end()) << name << ": the fixture has no gradient for " << pname;
    ASSERT_TRUE(p->grad().defined()) << name << ": no gradient reached " << pname;
    ASSERT_EQ(p->grad().shape(), it->second.shape()) << pname;
    const Tensor& exact = g.grads64.at(pname);
    ++checked;
    if (max_abs(exact) < 1e-7 * largest) {  // analytically zero
      EXPECT_LE(max_abs(p->grad()), 1e-6 * largest) << name << ": " << pname << " should vanish";
      continue;
    }
    const double e = rel_max_diff(p->grad(), it->second), ours = rel_max_diff(p->grad(), exact),
                 torch = rel_max_diff(it->second, exact);
    if (e > worst) worst = e, worst_name = pname;
    worst64 = std::max(worst64, ours);
    if (torch <= 5e-5) {  // the fp32 fixture is accurate here: the literal rule
      EXPECT_LE(e, 1e-4) << name << ": gradient of " << pname << " differs from PyTorch's by " << e;
    } else {  // PyTorch fp32 itself is off: judge against the exact gradient
      ++by_float64;
      EXPECT_LE(ours, std::max(1e-4, 2 * torch))
          << name << ": gradient of " << pname << " is " << ours << " relative from the float64 gradient "
          << "(PyTorch fp32: " << torch << ")";
    }
  }
  EXPECT_EQ(checked, g.grads.size()) << name << ": parameter count differs from the fixture";
  for (auto& [bname, b] : net.named_buffers()) {
    auto it = g.running.find(bname);
    if (it == g.running.end()) continue;
    EXPECT_LE(rel_max_diff(*b, it->second), 1e-5) << name << ": " << bname << " after the training pass";
  }
  std::printf("  %s on %s: loss %.7f (torch %.7f), %zu gradients; worst vs PyTorch fp32 %.2e (%s); %zu judged "
              "against float64; worst vs float64 %.2e\n",
              name.c_str(), device_name(dev), L.total.item(), g.loss, checked, worst, worst_name.c_str(), by_float64,
              worst64);
}

TEST(GradParity, WaffleAndRangeCpu) { check_case("war_l4_f32", Device::CPU); }
TEST(GradParity, WaffleIronCpu) { check_case("wi_l4_f32", Device::CPU); }
// The same gradients when each block is recomputed in backward (engine/checkpoint.h).
TEST(GradParity, WaffleAndRangeCpuRecompute) { check_case("war_l4_f32", Device::CPU, true); }

// Each training form against PyTorch, the spatial mixes on grid_filter: the fused ops
// (channel_mix_train, the residual inside grid_filter) and the separate ones.
TEST(GradParity, WaffleAndRangeCpuFusedBlocks) {
  check_case("war_l4_f32", Device::CPU, false, TrainingFusion::Fused, SpatialMix::GridBranch::Sparse);
}
TEST(GradParity, WaffleAndRangeCpuSeparateOps) {
  check_case("war_l4_f32", Device::CPU, false, TrainingFusion::Unfused, SpatialMix::GridBranch::Sparse);
}
TEST(GradParity, WaffleAndRangeCudaFusedBlocks) {
  if (kernels::cuda::device_count() == 0) GTEST_SKIP() << "no CUDA device";
  check_case("war_l4_f32", Device::CUDA, false, TrainingFusion::Fused, SpatialMix::GridBranch::Sparse);
}
// CUDA's default form is the fused one: the separate ops stay checked there too.
TEST(GradParity, WaffleAndRangeCudaSeparateOps) {
  if (kernels::cuda::device_count() == 0) GTEST_SKIP() << "no CUDA device";
  check_case("war_l4_f32", Device::CUDA, false, TrainingFusion::Unfused, SpatialMix::GridBranch::Sparse);
}

TEST(GradParity, WaffleAndRangeCuda) {
  if (kernels::cuda::device_count() == 0) GTEST_SKIP() << "no CUDA device";
  check_case("war_l4_f32", Device::CUDA);
}
TEST(GradParity, WaffleIronCuda) {
  if (kernels::cuda::device_count() == 0) GTEST_SKIP() << "no CUDA device";
  check_case("wi_l4_f32", Device::CUDA);
}
TEST(GradParity, WaffleAndRangeCudaRecompute) {
  if (kernels::cuda::device_count() == 0) GTEST_SKIP() << "no CUDA device";
  check_case("war_l4_f32", Device::CUDA, true);
}

}  // namespace
}  // namespace waffle
