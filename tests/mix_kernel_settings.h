// The channel-mix kernels' settings (kernels/fused_last.h) as a test found them, put back when
// it ends, also when a check throws; each guard starts its kernel in one form, which the test
// then changes as it goes.
#pragma once
#ifdef WAFFLE_WITH_CUDA
#include <gtest/gtest.h>

#include "engine/tensor.h"
#include "kernels/fused_last.h"
#include "tests/op_registry.h"

namespace waffle::test {

struct Tf32MixSettings {  // from: x reloaded in halves, tiles in turn, the first tile box by box
  bool split = kernels::cuda::set_channel_mlp_tf32_wgmma_split(true);
  bool balanced = kernels::cuda::set_channel_mlp_tf32_wgmma_balanced(false);
  bool by_box = kernels::cuda::set_channel_mlp_first_tile_by_box(true);
  ~Tf32MixSettings() {
    kernels::cuda::set_channel_mlp_tf32_wgmma_split(split);
    kernels::cuda::set_channel_mlp_tf32_wgmma_balanced(balanced);
    kernels::cuda::set_channel_mlp_first_tile_by_box(by_box);
  }
};

struct Fp16MixSettings {  // from: clusters of 1, staggered, tiles in turn, the gather in the
                          // kernel, the first tile box by box
  int cluster = kernels::cuda::set_channel_mlp_wgmma_cluster(1);
  bool stagger = kernels::cuda::set_channel_mlp_wgmma_stagger(true);
  bool balanced = kernels::cuda::set_channel_mlp_wgmma_balanced(false);
  bool gather = kernels::cuda::set_channel_mlp_wgmma_gather(true);
  bool by_box = kernels::cuda::set_channel_mlp_first_tile_by_box(true);
  ~Fp16MixSettings() {
    kernels::cuda::set_channel_mlp_wgmma_cluster(cluster);
    kernels::cuda::set_channel_mlp_wgmma_stagger(stagger);
    kernels::cuda::set_channel_mlp_wgmma_balanced(balanced);
    kernels::cuda::set_channel_mlp_wgmma_gather(gather);
    kernels::cuda::set_channel_mlp_first_tile_by_box(by_box);
  }
};

// A channel-mix kernel setting that must keep every row's bits (`changed`: set it, return the
// one before), off against on, under each value of another (`under`): mix(x) for x =
// make_x(B, N) at the model's shape (6 or 7 halves a block on a 132-SM card), a batch of two
// with a part tile, one point, three halves on two blocks (the first block's second warpgroup
// idle when balanced), and six rounds and a part (the x tile's barriers past their second
// reuse). The caller's settings guard puts both back.
template <class MakeX, class Mix>
void expect_setting_keeps_the_bits(bool (*changed)(bool), bool (*under)(bool), const char* what, MakeX make_x,
                                   Mix mix) {
  const struct {
    int64_t B, N;
  } shapes[] = {{1, 58568}, {2, 333}, {1, 1}, {1, 3 * 64}, {1, 128 * 132 * 6 + 77}};
  for (const bool other : {true, false}) {
    under(other);
    for (const auto& sh : shapes) {
      SCOPED_TRACE(::testing::Message() << "B " << sh.B << " N " << sh.N << (other ? "" : ", the other setting off"));
      const Tensor x = make_x(sh.B, sh.N);
      changed(false);
      const Tensor before = mix(x).to(Device::CPU);
      changed(true);
      EXPECT_TRUE(bitwise_equal(mix(x).to(Device::CPU), before)) << what << " changed the rows' bits";
    }
  }
}

}  // namespace waffle::test
#endif
