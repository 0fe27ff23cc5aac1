// The fused channel and spatial mixes on channels-last tokens (see kernels/fused.h for the
// channels-first forms and the maths): x [B, N, C], a point's channels contiguous. The CUDA
// inference trunk runs in this layout (model/network.cpp): a scatter or gather then moves whole
// 1 KB rows (C = 256) instead of 4-byte elements strided by N, the products fold the batch into
// their long dimension, and each product's bias lies along the rows of cuBLAS's column-major
// result, where cuBLASLt's epilogues put it.
//
// channel_mlp_last: y = x + w2 relu(w1 x + b1) + b2 per point, x [B*N, F] row-major.
// spatial_mix_last: y = x + gather(dw3x3(relu(dw3x3(scatter(x * scale + shift, plan, weight),
//   w1, b1)), w2, b2), idx), the grids channels-last [B, H, W, C].
// cpu: reference kernels (the CPU network keeps channels-first, whose kernels are tuned):
//   Eigen products on 256-point tiles; per-cell sums in double, as the channels-first kernel.
// cuda: channel_mlp_last is two cuBLASLt products (kernels/cuda/channel_mlp_last.cu), the bias
//   and ReLU in the first's epilogue, the bias and the residual (beta = 1 onto x) in the
//   second's; strict fp32 or TF32 (MlpShape::tf32), the fast modes' algorithm timed once. In
//   fp16 on Hopper at F = H = 256, when switched on (wgmma_on, fused.h), one wgmma kernel instead
//   (kernels/cuda/channel_mlp_last_wgmma.cu).
//   spatial_mix_last is three passes (kernels/cuda/spatial_mix_last.cu): the scatter with the
//   affine (balanced chunks of the plan's order), both convolutions in one pass over 8 x 8 tiles
//   in shared memory, the gather with the residual add (in the fp16 trunk's inference layers the
//   wgmma channel mix makes that gather itself: GatheredRows);
//   consecutive threads take consecutive channels, and only occupied cells (and the cells around
//   them that the convolutions need) are read or written.
#pragma once
#include <cstdint>

#include "kernels/fused.h"

namespace waffle::kernels {

namespace cpu {
template <class T>
void channel_mlp_last_fwd(const T* x, const T* w1, const T* b1, const T* w2, const T* b2, T* y,
                          const MlpShape& s);
template <class T>
void spatial_mix_last_fwd(const T* x, const int32_t* idx, const ScatterPlanView& plan, const T* weight,
                          const T* scale, const T* shift, const T* w1, const T* b1, const T* w2, const T* b2,
                          T* y, const SpatialMixShape& s);
// Its two halves: the filtered grid [B, H * W, C] (scatter, both convolutions), then
// y = x + filtered[b, idx[b, n]] (the gather and the residual).
template <class T>
void spatial_mix_last_grid(const T* x, const ScatterPlanView& plan, const T* weight, const T* scale, const T* shift,
                           const T* w1, const T* b1, const T* w2, const T* b2, T* filtered, const SpatialMixShape& s);
template <class T>
void gather_add_last(const T* x, const int32_t* idx, const T* filtered, T* y, const SpatialMixShape& s);
}  // namespace cpu

namespace cuda {
// The spatial mix's passes, for benchmarks that time one alone (the op runs all three).
enum SpatialMixStage : unsigned { kScatterStage = 1, kPairStage = 2, kGatherStage = 4, kAllSpatialStages = 7 };
// hidden: scratch of B * N * H floats.
void channel_mlp_last_fwd(const float* x, const float* w1, const float* b1, const float* w2, const float* b2,
                          float* y, float* hidden, const MlpShape& s, Stream st);
// The convolution pair's form: 64 channels a block, two a lane (C even), or 32, one a lane (the
// earlier kernel, kept for the A/B and odd C); the same values bit for bit. Returns the previous
// setting; the default is spatial_mix_last.cu's kPairChannelsByDefault, WAFFLE_PAIR_CHANNELS=32 /
// 64 in the environment overrides it.
int set_spatial_mix_pair_channels(int per_block);
// The fp16 pair (64 channels a block) in half2 arithmetic: its taps' sums and hidden layer in
// fp16 instead of fp32. On unless set off or WAFFLE_PAIR_HALF_MATH=0; returns the previous setting.
bool set_spatial_mix_pair_half_math(bool on);
// The scatter asks each chunk's rows into L2 (prefetch) before its loads walk them; off unless
// set or WAFFLE_SCATTER_PREFETCH=1; the same values. Returns the previous setting.
bool set_spatial_mix_scatter_prefetch(bool on);
// The cells the scatter's chunks cut summed by the convolution pair from the scatter's parts
// (as it loads its tiles) rather than by the scatter's last chunk of each; the same values. Off
// unless set or WAFFLE_CUT_IN_PAIR=1. A pair-only call then reads the parts of the last scatter
// on the same `part`. Returns the previous setting.
bool set_spatial_mix_cut_cells_in_pair(bool on);
// The trunk's kernels (scatter, convolution pair, channel mixes) launched chained
// (kernels/cuda/pdl.cuh: each may start while the one before it finishes, and waits for it
// before it touches what the chain makes): the same values. On unless set off or WAFFLE_PDL=0;
// returns the previous setting.
bool set_chained_launches(bool on);
// grid, filtered: scratch of B * H * W * C floats each; part: spatial_mix_last_part_floats(s)
// floats (the scatter's sums of cells cut by its chunks); idx must be in range (a plan's is).
// counters: spatial_mix_last_counters(s) words, zero at the call and left zero (a plan can keep
// one set for all its layers, on one stream at a time: no memset a call), or nullptr: part's
// tail, zeroed by the call.
int64_t spatial_mix_last_part_floats(const SpatialMixShape& s);
int64_t spatial_mix_last_counters(const SpatialMixShape& s);
void spatial_mix_last_fwd(const float* x, const int32_t* idx, const ScatterPlanView& plan, const float* weight,
                          const float* scale, const float* shift, const float* w1, const float* b1,
                          const float* w2, const float* b2, float* y, float* grid, float* filtered, float* part,
                          const SpatialMixShape& s, Stream st, unsigned stages = kAllSpatialStages,
                          unsigned* counters = nullptr);
// The same with fp16 storage (tokens, grids, the hidden layer, and channel_mlp's weights and
// biases as __half; scale, shift, the cell weights and the depth-wise taps fp32), fp32
// arithmetic: the --precision fp16 trunk. void* keeps cuda_fp16.h out of this header.
void channel_mlp_last_fwd_f16(const void* x, const void* w1, const void* b1, const void* w2, const void* b2,
                              void* y, void* hidden, const MlpShape& s, Stream st);
// The fp16 channel mix in one kernel on Hopper's warpgroup products (channel_mlp_last_wgmma.cu),
// which channel_mlp_last_fwd_f16 takes where it serves: F = H = 256 and wgmma_on(kChannelMix) (fused.h).
// It needs no hidden scratch. _fwd returns false, having run nothing, where it does not serve
// (also for operands not 16-byte aligned).
// With rows, x is the spatial mix's input and the kernel's x the spatial mix's output, made in
// its tile loads: x + grid[b, idx[b, n]] (the gather stage's values bit for bit), which saves
// the gather's pass over the tokens (its write and this kernel's read).
struct GatheredRows {
  const void* grid;    // [B, cells, F] half, the spatial mix's filtered grid (16-byte aligned)
  const int32_t* idx;  // [B, N], each in [0, cells) (a plan's)
  int64_t cells;
};
bool channel_mlp_last_f16_wgmma(const MlpShape& s);
bool channel_mlp_last_f16_wgmma_fwd(const void* x, const void* w1, const void* b1, const void* w2, const void* b2,
                                    void* y, const MlpShape& s, Stream st, const GatheredRows* rows = nullptr);
// The TF32 channel mix in one kernel on Hopper's TF32 warpgroup products
// (channel_mlp_last_tf32_wgmma.cu): F = H = 256, s.tf32 and wgmma_on(kChannelMixTf32) (fused.h),
// f32 tokens; weight_scratch: 2 x 256 x 256 floats (w1 and w2 rounded to TF32, w2's columns in
// the kernel's order: kTf32ChannelMixScratch). With
// rows (their grid f32) x is the spatial mix's input, as the fp16 kernel's. _fwd returns false,
// having run nothing, where it does not serve (also for operands not 16-byte aligned).
// weights_prepared: weight_scratch already holds them (channel_mlp_tf32_wgmma_weights of these
// w1, w2: a folded model's, made once), so no call remakes them.
constexpr int64_t kTf32ChannelMixScratch = 2 * 256 * 256;
bool channel_mlp_last_tf32_wgmma(const MlpShape& s);
bool channel_mlp_last_tf32_wgmma_fwd(const float* x, const float* w1, const float* b1, const float* w2,
                                     const float* b2, float* y, float* weight_scratch, const MlpShape& s, Stream st,
                                     const GatheredRows* rows = nullptr, bool weights_prepared = false);
// The kernel's weights from w1 [256, 256] and w2 [256, 256] into out (kTf32ChannelMixScratch
// floats, 16-byte aligned), queued on st.
void channel_mlp_tf32_wgmma_weights(const float* w1, const float* w2, float* out, Stream st);
// Its x tile reloaded in halves under the products (the default) or whole at each tile's end;
// WAFFLE_TF32_SPLIT_RELOAD=0 in the environment for the latter. Returns the setting before.
bool set_channel_mlp_tf32_wgmma_split(bool on);
// Its blocks given equal runs of 64-row halves (balanced, the default) rather than 128-row
// tiles in turn, a warpgroup idle where its block's count is odd; WAFFLE_TF32_BALANCED=0 in
// the environment for the tiles in turn. Returns the setting before.
bool set_channel_mlp_tf32_wgmma_balanced(bool on);
// Both wgmma channel mixes (fp16 and TF32): a block's first x tile lands box by box, so its
// first products wait for one box rather than the tile; the same loads and bits. On unless set
// off or WAFFLE_WGMMA_FIRST_TILE_BY_BOX=0; the setter returns the setting before.
bool set_channel_mlp_first_tile_by_box(bool on);
bool channel_mlp_first_tile_by_box();
// Its blocks in clusters of 1 or 2, which share each weight slice's loads (multicast);
// WAFFLE_WGMMA_CLUSTER in the environment, else the file's kClusterByDefault. Returns the previous.
int set_channel_mlp_wgmma_cluster(int blocks);
// Its staggered form (the second warpgroup two slices behind the first so that the epilogues
// overlap the other's products); on unless WAFFLE_WGMMA_STAGGER=0. Returns the setting before.
bool set_channel_mlp_wgmma_stagger(bool on);
// Its blocks given equal runs of 64-row halves (balanced) rather than 128-row tiles in turn,
// in the staggered form without clusters (else no effect); on unless WAFFLE_WGMMA_BALANCED=0 (session 22).
// Returns the setting before.
bool set_channel_mlp_wgmma_balanced(bool on);
// Whether it takes GatheredRows (else _fwd declines them and the op gathers first): on unless
// set off or WAFFLE_WGMMA_GATHER=0. Returns the setting before.
bool set_channel_mlp_wgmma_gather(bool on);
void spatial_mix_last_fwd_f16(const void* x, const int32_t* idx, const ScatterPlanView& plan, const float* weight,
                              const float* scale, const float* shift, const float* w1, const float* b1,
                              const float* w2, const float* b2, void* y, void* grid, void* filtered, float* part,
                              const SpatialMixShape& s, Stream st, unsigned stages = kAllSpatialStages,
                              unsigned* counters = nullptr);
}  // namespace cuda

}  // namespace waffle::kernels
