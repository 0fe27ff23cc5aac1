// The channel-mix kernels' settings (kernels/fused_last.h) as a test found them, put back when
// it ends, also when a check throws; each guard starts its kernel in one form, which the test
// then changes as it goes.
#pragma once
#ifdef WAFFLE_WITH_CUDA
#include "kernels/fused_last.h"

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

}  // namespace waffle::test
#endif
