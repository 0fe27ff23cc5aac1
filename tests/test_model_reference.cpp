// The network against the independent PyTorch reference (tools/reference/waffle_ref.py): for
// fixed random weights and BatchNorm statistics, the logits of a real 3000-point crop of
// SemanticKITTI 00/000000 (tests/fixtures/model/). CPU within 1e-5 relative (L2); the folded
// model within float rounding of the unfolded one; CUDA (strict fp32) within 1e-5.
#include <gtest/gtest.h>

#include <cstdio>
#include <cstdlib>

#include "engine/autograd.h"
#include "engine/op_profile.h"
#include "io/safetensors.h"
#include "kernels/device.h"
#include "model/network.h"
#include "tests/op_registry.h"
#include "tests/test_util.h"

namespace waffle {
namespace {

struct Fixture {
  ModelConfig cfg;
  StateDict weights;
  NetworkInput in;
  Tensor logits, logits_folded;
};

Fixture load_fixture(const std::string& io_case, const std::string& weights_case,
                     std::string dir = std::string(WAFFLE_SOURCE_DIR) + "/tests/fixtures/model/") {
  Fixture f;
  f.cfg = load_model_config(dir + weights_case + ".yaml");
  f.weights = io::load_safetensors(dir + weights_case + ".weights.safetensors").tensors;
  auto io = io::load_safetensors(dir + io_case + ".io.safetensors").tensors;
  auto get = [&](const char* name) {
    const Tensor* t = find_tensor(io, name);
    EXPECT_NE(t, nullptr) << io_case << " has no " << name;
    return t ? *t : Tensor();
  };
  f.in = {get("feats"), get("cells"), get("occupied"), get("neighbors")};
  f.logits = get("logits");
  f.logits_folded = get("logits_folded");
  return f;
}

NetworkInput to_device(const NetworkInput& in, Device d) {
  return {in.feats.to(d), in.cells.to(d), in.occupied.to(d), in.neighbors.to(d)};
}

Tensor run(const Fixture& f, Device d, bool fold, Segmenter::TrunkLayout trunk = Segmenter::TrunkLayout::Auto) {
  NoGradGuard ng;
  Segmenter net(f.cfg);
  net.load_state_dict(f.weights, "fixture");
  net.train(false);
  if (fold) net.fold();
  net.to(d);
  net.set_trunk_layout(trunk);
  return net.forward(to_device(f.in, d)).to(Device::CPU);
}

class ModelReference : public ::testing::TestWithParam<std::pair<std::string, std::string>> {};

TEST_P(ModelReference, CpuLogitsMatchPyTorch) {
  auto [io_case, w_case] = GetParam();
  Fixture f = load_fixture(io_case, w_case);
  Tensor y = run(f, Device::CPU, false);
  ASSERT_EQ(y.shape(), f.logits.shape());
  EXPECT_LE(test::rel_l2(y, f.logits), 1e-5) << io_case;
}

TEST_P(ModelReference, FoldedMatchesUnfolded) {
  auto [io_case, w_case] = GetParam();
  Fixture f = load_fixture(io_case, w_case);
  Tensor unfolded = run(f, Device::CPU, false), folded = run(f, Device::CPU, true);
  EXPECT_LE(test::rel_l2(folded, unfolded), 2e-6) << io_case;
  EXPECT_LE(test::rel_l2(folded, f.logits_folded), 1e-5) << io_case;
}

TEST_P(ModelReference, CudaLogitsMatchPyTorch) {
  if (!test::have_cuda()) GTEST_SKIP() << "no CUDA device";
  auto [io_case, w_case] = GetParam();
  Fixture f = load_fixture(io_case, w_case);
  EXPECT_LE(test::rel_l2(run(f, Device::CUDA, false), f.logits), 1e-5) << io_case;
  EXPECT_LE(test::rel_l2(run(f, Device::CUDA, true), f.logits_folded), 1e-5) << io_case;
}

// The folded trunk channels-last (CUDA's default, kernels/fused_last.h) and channels-first: the
// same network, its sums in other orders (fp32: 1e-5 relative). The LayerNorm fixture has no
// fused blocks, so it runs channels-first both times and must agree bit for bit.
// That the channels-last trunk ran: on the CPU in its two extra copies (the tokens transposed in
// and out), counted by the op profiler (its results can equal the channels-first ones bit for bit:
// the same sums in the same order); on CUDA, where the embedding writes the tokens and the
// classifier reads them in either layout (linear_sum: no copy either way), in results that are
// not the channels-first ones bit for bit (other kernels, deterministic each).
void check_trunk_layouts(const Fixture& f, Device d, const std::string& io_case) {
  auto copies_in = [&](Segmenter::TrunkLayout l, Tensor& out) {
    op_profile::enable(true);
    op_profile::reset();
    out = run(f, d, true, l);
    op_profile::enable(false);
    int64_t n = 0;
    for (const auto& s : op_profile::snapshot())
      if (s.name.rfind("copy", 0) == 0) n += s.calls;
    return n;
  };
  Tensor last, first;
  const int64_t copies_last = copies_in(Segmenter::TrunkLayout::ChannelsLast, last);
  const int64_t copies_first = copies_in(Segmenter::TrunkLayout::ChannelsFirst, first);
  if (f.cfg.layer_norm) {
    EXPECT_TRUE(test::bitwise_equal(last, first)) << io_case;
    EXPECT_EQ(copies_last, copies_first) << io_case << ": no fused blocks, so no channels-last trunk";
  } else {
    EXPECT_LE(test::rel_l2(last, first), 1e-5) << io_case;
    if (d == Device::CPU) {
      EXPECT_EQ(copies_last, copies_first + 2) << io_case << ": the channels-last trunk did not run";
    } else {
      EXPECT_EQ(copies_last, copies_first) << io_case << ": a turn of the tokens is back in the CUDA trunk";
      EXPECT_FALSE(test::bitwise_equal(last, first)) << io_case << ": the channels-last trunk did not run";
    }
  }
}

TEST_P(ModelReference, ChannelsLastTrunkMatchesChannelsFirstOnTheCpu) {
  auto [io_case, w_case] = GetParam();
  check_trunk_layouts(load_fixture(io_case, w_case), Device::CPU, io_case);
}

TEST_P(ModelReference, CudaChannelsLastTrunkMatchesChannelsFirst) {
  if (!test::have_cuda()) GTEST_SKIP() << "no CUDA device";
  auto [io_case, w_case] = GetParam();
  check_trunk_layouts(load_fixture(io_case, w_case), Device::CUDA, io_case);
}

INSTANTIATE_TEST_SUITE_P(Fixtures, ModelReference,
                         ::testing::Values(std::make_pair(std::string("war_l8_f64"), std::string("war_l8_f64")),
                                           std::make_pair(std::string("war_l8_f64_b2"), std::string("war_l8_f64")),
                                           std::make_pair(std::string("wi_l8_f64"), std::string("wi_l8_f64")),
                                           std::make_pair(std::string("wi_l4_f32_ln"), std::string("wi_l4_f32_ln"))),
                         [](const auto& info) { return info.param.first; });

// The full-size model on the whole scan (L48 F256, 58,568 points), once on the GPU machine:
// the fixture is made there by `make_fixtures.py --large DIR` (PyTorch, strict fp32 on the GPU)
// and is too large to commit, so the test runs only where WAFFLE_LARGE_FIXTURES names it.
TEST(ModelReferenceLarge, CudaLogitsMatchPyTorch) {
  const char* dir = std::getenv("WAFFLE_LARGE_FIXTURES");
  if (!dir) GTEST_SKIP() << "WAFFLE_LARGE_FIXTURES not set (made on the GPU machine, see make_fixtures.py --large)";
  if (!test::have_cuda()) GTEST_SKIP() << "no CUDA device";
  Fixture f = load_fixture("war_l48_f256", "war_l48_f256", std::string(dir) + "/");
  const double unfolded = test::rel_l2(run(f, Device::CUDA, false), f.logits);
  const double folded = test::rel_l2(run(f, Device::CUDA, true), f.logits_folded);
  RecordProperty("rel_l2_unfolded", std::to_string(unfolded));
  RecordProperty("rel_l2_folded", std::to_string(folded));
  std::printf("L48 F256 whole scan: relative L2 error unfolded %.3g, folded %.3g\n", unfolded, folded);
  EXPECT_LE(unfolded, 1e-5);
  EXPECT_LE(folded, 1e-5);
}

TEST(ModelWeights, MismatchedCheckpointListsEveryProblem) {
  Fixture f = load_fixture("wi_l8_f64", "wi_l8_f64");
  ModelConfig wrong = f.cfg;
  wrong.depth = 9;  // one layer more than the weights
  wrong.classes = 20;
  Segmenter net(wrong);
  try {
    net.load_state_dict(f.weights, "wi_l8_f64.weights.safetensors");
    FAIL() << "loading weights of another shape must fail";
  } catch (const Error& e) {
    const std::string m = e.what();
    EXPECT_NE(m.find("wi_l8_f64.weights.safetensors"), std::string::npos) << m;
    EXPECT_NE(m.find("missing keys"), std::string::npos) << m;
    EXPECT_NE(m.find("waffleiron.channel_mix.8.mlp.0.weight"), std::string::npos) << m;
    EXPECT_NE(m.find("classif.weight: file [19, 64, 1], model [20, 64, 1]"), std::string::npos) << m;
  }
}

}  // namespace
}  // namespace waffle
