// The fused inference ops against the unfused ops they replace, forward values on the CPU (the
// registry checks their gradients by finite differences and their CUDA paths against the CPU;
// this pins the CPU forwards themselves). Shapes cross the CPU tile sizes (32 points, 256
// columns) and use a real-sized hidden width; f32 sums in other orders: 1e-6 relative (L2).
#include <gtest/gtest.h>

#include "engine/autograd.h"
#include "engine/ops.h"
#include "engine/random.h"
#include "tests/op_registry.h"
#include "tests/test_util.h"

namespace waffle {
namespace {

using test::randn_cpu;
using test::random_index;

TEST(FusedOps, EdgeConvMaxEqualsTheUnfusedOps) {
  NoGradGuard ng;
  const int64_t B = 2, C = 5, N = 203, K = 16, F = 96, G = 80;
  Tensor x = randn_cpu({B, C, N}, 1), nbr = random_index({B, N * K}, N, 2);
  Tensor w1 = randn_cpu({F, C}, 3), b1 = randn_cpu({F}, 4), w2 = randn_cpu({G, F}, 5);
  Tensor rel = ops::sub(ops::gather(x, nbr), ops::gather(x, ops::self_index(B, N, K, Device::CPU))).reshape({B, C, N, K});
  Tensor want = ops::max_k(ops::conv1x1(ops::relu(ops::conv1x1(rel, w1, b1)), w2));
  EXPECT_LE(test::rel_l2(ops::edge_conv_max(x, nbr, w1, b1, w2), want), 1e-6);
}

TEST(FusedOps, ChannelMlpEqualsTheUnfusedOps) {
  NoGradGuard ng;
  const int64_t B = 2, F = 64, H = 48, N = 700;
  Tensor x = randn_cpu({B, F, N}, 1), w1 = randn_cpu({H, F}, 2), b1 = randn_cpu({H}, 3), w2 = randn_cpu({F, H}, 4), b2 = randn_cpu({F}, 5);
  Tensor want = ops::add(ops::conv1x1(ops::relu(ops::conv1x1(x, w1, b1)), w2, b2), x);
  EXPECT_LE(test::rel_l2(ops::channel_mlp(x, w1, b1, w2, b2), want), 1e-6);
}

// A spatial mix's inputs: [B, C, N] tokens over an odd H x W grid, a batch of two.
struct SpatialMixInputs {
  static constexpr int64_t B = 2, C = 12, N = 900, H = 17, W = 23;
  Tensor x = randn_cpu({B, C, N}, 1), idx = random_index({B, N}, H * W, 2);
  Tensor weight = [] {
    Generator g(3);
    return rand_uniform({B, N}, 0.0, 1.0, g);
  }();
  Tensor scale = randn_cpu({C}, 4), shift = randn_cpu({C}, 5), w1 = randn_cpu({C, 1, 3, 3}, 6), b1 = randn_cpu({C}, 7),
         w2 = randn_cpu({C, 1, 3, 3}, 8), b2 = randn_cpu({C}, 9);
  ops::ScatterPlan plan = ops::scatter_plan(idx, H * W);
  Tensor run(const Tensor& tokens, ops::TokenLayout l = ops::TokenLayout::ChannelsFirst) const {
    return ops::spatial_mix(tokens, plan, weight, scale, shift, w1, b1, w2, b2, H, W, l);
  }
};

TEST(FusedOps, SpatialMixEqualsTheUnfusedOps) {
  NoGradGuard ng;
  const SpatialMixInputs m;
  const int64_t B = m.B, C = m.C, H = m.H, W = m.W;
  Tensor r = ops::conv1x1(m.x, m.scale.reshape({C, 1, 1}), m.shift, static_cast<int>(C));
  Tensor grid = ops::scatter_add(r, m.idx, m.weight, H * W).reshape({B, C, H, W});
  grid = ops::conv_dw3x3(ops::relu(ops::conv_dw3x3(grid, m.w1, m.b1)), m.w2, m.b2).reshape({B, C, H * W});
  Tensor want = ops::add(m.x, ops::gather(grid, m.idx));
  EXPECT_LE(test::rel_l2(m.run(m.x), want), 1e-6);
}

// The channels-last forms give the channels-first results, transposed (f32, other orders).
TEST(FusedOps, ChannelsLastEqualsChannelsFirst) {
  NoGradGuard ng;
  const auto last = ops::TokenLayout::ChannelsLast;
  auto cl = [](const Tensor& t) { return t.transpose(1, 2).contiguous(); };
  {
    const int64_t B = 2, F = 64, H = 48, N = 700;  // 700 points: a partial 256-row tile
    Tensor x = randn_cpu({B, F, N}, 1), w1 = randn_cpu({H, F}, 2), b1 = randn_cpu({H}, 3),
           w2 = randn_cpu({F, H}, 4), b2 = randn_cpu({F}, 5);
    EXPECT_LE(test::rel_l2(cl(ops::channel_mlp(cl(x), w1, b1, w2, b2, last)), ops::channel_mlp(x, w1, b1, w2, b2)),
              1e-6);
  }
  const SpatialMixInputs m;
  EXPECT_LE(test::rel_l2(cl(m.run(cl(m.x), last)), m.run(m.x)), 1e-6);
  // The layout is checked against the shape: channels-first tokens read as channels-last fail.
  EXPECT_THROW(m.run(m.x, last), Error);
}

TEST(FusedOps, BadInputsGetClearErrors) {
  NoGradGuard ng;
  Tensor x = randn_cpu({1, 5, 10}, 1), w1 = randn_cpu({8, 5}, 2), b1 = randn_cpu({8}, 3), w2 = randn_cpu({4, 8}, 4);
  Tensor bad = random_index({1, 10 * 3}, 10, 5);
  bad.data<int32_t>()[7] = 10;
  EXPECT_THROW(
      {
        try {
          ops::edge_conv_max(x, bad, w1, b1, w2);
        } catch (const Error& e) {
          EXPECT_NE(std::string(e.what()).find("edge_conv_max: idx[0, 7] = 10 is outside [0, 10)"), std::string::npos)
              << e.what();
          throw;
        }
      },
      Error);
  EXPECT_THROW(ops::edge_conv_max(x, random_index({1, 10 * 3}, 10, 5), w1, b1, randn_cpu({4, 7}, 6)), Error);
  EXPECT_THROW(ops::channel_mlp(randn_cpu({1, 6, 5}, 1), randn_cpu({4, 6}, 2), randn_cpu({4}, 3), randn_cpu({6, 4}, 4), randn_cpu({5}, 5)), Error);
}

}  // namespace
}  // namespace waffle
