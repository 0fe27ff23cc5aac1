// Checkpoints of the reference network saved by real PyTorch (tools/reference/
// make_pth_model_fixtures.py: the default way, with "module." keys from a GPU-resident model,
// with fp16 weights; two architectures, two depths) give the reference's logits, read directly
// or after conversion to our format, with no Python anywhere.
#include <gtest/gtest.h>

#include <filesystem>

#include "engine/autograd.h"
#include "io/safetensors.h"
#include "model/network.h"
#include "model/pipeline.h"
#include "tests/op_registry.h"

namespace waffle {
namespace {

const std::string kModel = std::string(WAFFLE_SOURCE_DIR) + "/tests/fixtures/model/";

Tensor logits_with(const ModelConfig& cfg, const StateDict& w, const std::string& io_case) {
  auto io = io::load_safetensors(kModel + io_case + ".io.safetensors").tensors;
  NetworkInput in{*find_tensor(io, "feats"), *find_tensor(io, "cells"), *find_tensor(io, "occupied"),
                  *find_tensor(io, "neighbors")};
  NoGradGuard ng;
  Segmenter net(cfg);
  net.load_state_dict(w, io_case);
  net.train(false);
  return net.forward(in);
}

Tensor expected_logits(const std::string& file) {
  auto t = io::load_safetensors(file).tensors;
  return *find_tensor(t, "logits");
}

struct PthCase {
  std::string pth, model_case, expected;  // expected: "" = the model fixture's own logits
};

class TorchCheckpointModel : public ::testing::TestWithParam<PthCase> {};

TEST_P(TorchCheckpointModel, LogitsMatchTheReference) {
  const PthCase& c = GetParam();
  ModelConfig cfg = load_model_config(kModel + c.model_case + ".yaml");
  StateDict w = load_weights(kModel + "pth/" + c.pth);
  Tensor want = expected_logits(c.expected.empty() ? kModel + c.model_case + ".io.safetensors"
                                                   : kModel + "pth/" + c.expected);
  EXPECT_LE(test::rel_l2(logits_with(cfg, w, c.model_case), want), 1e-5) << c.pth;
}

TEST_P(TorchCheckpointModel, ConvertedWeightsGiveTheSameLogits) {
  const PthCase& c = GetParam();
  ModelConfig cfg = load_model_config(kModel + c.model_case + ".yaml");
  Segmenter net(cfg);
  net.load_state_dict(load_weights(kModel + "pth/" + c.pth), c.pth);
  const auto out = std::filesystem::temp_directory_path() / ("waffle_convert_" + c.pth + ".safetensors");
  io::save_safetensors(out.string(), net.state_dict(), {{"format", "waffle-weights-1"}, {"config", cfg.yaml}});
  std::string stored;
  StateDict back = load_weights(out.string(), &stored);
  EXPECT_EQ(stored, cfg.yaml);
  Tensor direct = logits_with(cfg, load_weights(kModel + "pth/" + c.pth), c.model_case);
  Tensor converted = logits_with(parse_model_config(stored, "stored config"), back, c.model_case);
  EXPECT_TRUE(test::bitwise_equal(direct, converted)) << c.pth;
  std::filesystem::remove(out);
}

INSTANTIATE_TEST_SUITE_P(
    Fixtures, TorchCheckpointModel,
    ::testing::Values(PthCase{"war_l8_f64.pth", "war_l8_f64", ""},
                      PthCase{"war_l8_f64_module_cuda.pth", "war_l8_f64", ""},
                      PthCase{"war_l8_f64_fp16.pth", "war_l8_f64", "war_l8_f64_fp16.logits.safetensors"},
                      PthCase{"wi_l8_f64.pth", "wi_l8_f64", ""},
                      PthCase{"wi_l4_f32_ln.pth", "wi_l4_f32_ln", ""}),
    [](const auto& info) {
      std::string n = info.param.pth.substr(0, info.param.pth.find('.'));
      return n;
    });

TEST(TorchCheckpointModel, ConfigOfAnotherModelIsRefusedWithTheKeysThatDiffer) {
  ModelConfig cfg = load_model_config(kModel + "wi_l8_f64.yaml");  // 3 projections, WaffleIron
  StateDict w = load_weights(kModel + "pth/wi_l4_f32_ln.pth");     // 4 layers, F32, LayerNorm
  Segmenter net(cfg);
  try {
    net.load_state_dict(w, "wi_l4_f32_ln.pth");
    FAIL() << "a checkpoint of another model must be refused";
  } catch (const Error& e) {
    const std::string m = e.what();
    EXPECT_NE(m.find("wi_l4_f32_ln.pth does not fit the model"), std::string::npos) << m;
    EXPECT_NE(m.find("shape mismatches"), std::string::npos) << m;
    EXPECT_NE(m.find("missing keys"), std::string::npos) << m;
    EXPECT_NE(m.find("embed.conv1.weight: file [32, 5, 1], model [64, 5, 1]"), std::string::npos) << m;
  }
}

}  // namespace
}  // namespace waffle
