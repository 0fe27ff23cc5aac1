// Registry cases for the fused inference blocks: edge_conv_max (small odd shapes, K not
// dividing the CUDA tile, and the embedding's real shape), channel_mlp and spatial_mix (an odd
// small grid, a batch of two, and the XY plane's real shape), each also channels-last.
#include "tests/cases/model_shapes.h"
#include "tests/op_registry.h"

namespace waffle::test {
namespace {
using V = std::vector<Tensor>;

// A channels-last grid [B, cells, C]'s rows at the plan's cells, [B, C, N] (ops::gather).
Tensor occupied_rows(const Tensor& grid, const ops::ScatterPlan& plan) {
  return ops::gather(grid.transpose(1, 2).contiguous(), plan);
}

RegisterCases fused_cases({
    {"edge_conv_max", "edge_conv_max_small",
     {normal({2, 5, 9}), index({2, 9 * 3}, 9), normal({6, 5}), normal({6}), normal({4, 6})},
     [](V& in) { return V{ops::edge_conv_max(in[0], in[1], in[2], in[3], in[4])}; }},
    {"edge_conv_max", "edge_conv_max_tiles",  // several CUDA tiles in both directions, K = 7
     {normal({1, 3, 61}), index({1, 61 * 7}, 61), normal({20, 3, 1}), normal({20}), normal({131, 20, 1})},
     [](V& in) { return V{ops::edge_conv_max(in[0], in[1], in[2], in[3], in[4])}; }},
    {"edge_conv_max", "edge_conv_max_model",
     {normal({1, 5, kN}), index({1, kN * kK}, kN), normal({kF, 5}), normal({kF}), normal({kF, kF})},
     // One sample and a 1e-7 step: a perturbed weight moves 15 M maxima and 240 M ReLU inputs,
     // and at 1e-6 one of them crosses its kink often enough to spoil the difference.
     [](V& in) { return V{ops::edge_conv_max(in[0], in[1], in[2], in[3], in[4])}; }, true, 1e-5, 1e-6, 1, 1e-7},
    {"channel_mlp", "channel_mlp_small",
     {normal({2, 6, 7}), normal({5, 6}), normal({5}), normal({6, 5, 1}), normal({6})},
     [](V& in) { return V{ops::channel_mlp(in[0], in[1], in[2], in[3], in[4])}; }},
    {"channel_mlp", "channel_mlp_model",
     {normal({1, kF, kN}), normal({kF, kF}), normal({kF}), normal({kF, kF}), normal({kF})},
     [](V& in) { return V{ops::channel_mlp(in[0], in[1], in[2], in[3], in[4])}; }, true, 1e-5, 1e-6, 3},
    {"channel_mlp", "channel_mlp_last_small",  // channels-last [B, N, F]
     {normal({2, 7, 6}), normal({5, 6}), normal({5}), normal({6, 5, 1}), normal({6})},
     [](V& in) { return V{ops::channel_mlp(in[0], in[1], in[2], in[3], in[4], ops::TokenLayout::ChannelsLast)}; }},
    {"channel_mlp", "channel_mlp_last_model",
     {normal({1, kN, kF}), normal({kF, kF}), normal({kF}), normal({kF, kF}), normal({kF})},
     [](V& in) { return V{ops::channel_mlp(in[0], in[1], in[2], in[3], in[4], ops::TokenLayout::ChannelsLast)}; },
     true, 1e-5, 1e-6, 3},
    {"spatial_mix", "spatial_mix_small",
     {normal({2, 4, 11}), index({2, 11}, 15), uniform01({2, 11}, false), normal({4}), normal({4}),
      normal({4, 1, 3, 3}), normal({4}), normal({4, 1, 3, 3}), normal({4})},
     [](V& in) {
       return V{ops::spatial_mix(in[0], ops::scatter_plan(in[1], 15), in[2], in[3], in[4], in[5], in[6], in[7],
                                 in[8], 3, 5)};
     }},
    {"spatial_mix", "spatial_mix_model",
     {normal({1, kF, kN}), index({1, kN}, kGridXY * kGridXY), uniform01({1, kN}, false), normal({kF}),
      normal({kF}), normal({kF, 1, 3, 3}), normal({kF}), normal({kF, 1, 3, 3}), normal({kF})},
     // b1 + 6: the ReLU's inputs are computed on each device in its own order, and at this size a
     // few of them sit within rounding of 0 and flip the ReLU's mask between CPU and CUDA (seen on
     // the H100: 1e-4 relative in the gradients below the ReLU). Shifted, its inputs stay clear of 0
     // except in the rare cells that need it; the small case keeps both sides of the ReLU.
     [](V& in) {
       Tensor b1 = ops::add(in[6], Tensor::full(in[6].shape(), 6.0, in[6].dtype(), in[6].device()));
       return V{ops::spatial_mix(in[0], ops::scatter_plan(in[1], kGridXY * kGridXY), in[2], in[3], in[4], in[5],
                                 b1, in[7], in[8], kGridXY, kGridXY)};
     }, true, 1e-5, 1e-6, 3},
    {"spatial_mix", "spatial_mix_last_small",  // channels-last [B, N, C]; C = 4: the float4 path
     {normal({2, 11, 4}), index({2, 11}, 15), uniform01({2, 11}, false), normal({4}), normal({4}),
      normal({4, 1, 3, 3}), normal({4}), normal({4, 1, 3, 3}), normal({4})},
     [](V& in) {
       return V{ops::spatial_mix(in[0], ops::scatter_plan(in[1], 15), in[2], in[3], in[4], in[5], in[6], in[7],
                                 in[8], 3, 5, ops::TokenLayout::ChannelsLast)};
     }},
    {"spatial_mix", "spatial_mix_last_odd",  // C = 3: the scalar path
     {normal({1, 13, 3}), index({1, 13}, 20), uniform01({1, 13}, false), normal({3}), normal({3}),
      normal({3, 1, 3, 3}), normal({3}), normal({3, 1, 3, 3}), normal({3})},
     [](V& in) {
       return V{ops::spatial_mix(in[0], ops::scatter_plan(in[1], 20), in[2], in[3], in[4], in[5], in[6], in[7],
                                 in[8], 4, 5, ops::TokenLayout::ChannelsLast)};
     }},
    {"spatial_mix", "spatial_mix_last_crowded",  // ~25 points a cell (the CUDA scatter walks 4 at a
     // time: whole groups and tails), C = 160: its second 128-channel pass partly live
     {normal({1, 300, 160}), index({1, 300}, 12), uniform01({1, 300}, false), normal({160}), normal({160}),
      normal({160, 1, 3, 3}), normal({160}), normal({160, 1, 3, 3}), normal({160})},
     [](V& in) {
       return V{ops::spatial_mix(in[0], ops::scatter_plan(in[1], 12), in[2], in[3], in[4], in[5], in[6], in[7],
                                 in[8], 3, 4, ops::TokenLayout::ChannelsLast)};
     }, false, 1e-5, 1e-6, 8},
    {"spatial_mix", "spatial_mix_last_model",
     {normal({1, kN, kF}), index({1, kN}, kGridXY * kGridXY), uniform01({1, kN}, false), normal({kF}),
      normal({kF}), normal({kF, 1, 3, 3}), normal({kF}), normal({kF, 1, 3, 3}), normal({kF})},
     [](V& in) {  // b1 + 6: as spatial_mix_model
       Tensor b1 = ops::add(in[6], Tensor::full(in[6].shape(), 6.0, in[6].dtype(), in[6].device()));
       return V{ops::spatial_mix(in[0], ops::scatter_plan(in[1], kGridXY * kGridXY), in[2], in[3], in[4], in[5],
                                 b1, in[7], in[8], kGridXY, kGridXY, ops::TokenLayout::ChannelsLast)};
     }, true, 1e-5, 1e-6, 3},
    // The spatial mix before its gather (inference only: nothing requires grad) and the channel
    // mix taking its gather: CUDA against the CPU, and determinism. The grid's cells that points
    // fall in, gathered (the others are not defined: the CUDA kernels skip them).
    {"spatial_mix_grid", "spatial_mix_grid_small",  // B = 2: the batch's grids; C = 4
     {normal({2, 11, 4}, false), index({2, 11}, 15), uniform01({2, 11}, false), normal({4}, false),
      normal({4}, false), normal({4, 1, 3, 3}, false), normal({4}, false), normal({4, 1, 3, 3}, false),
      normal({4}, false)},
     [](V& in) {
       const ops::ScatterPlan plan = ops::scatter_plan(in[1], 15);
       return V{occupied_rows(ops::spatial_mix_grid(in[0], plan, in[2], in[3], in[4], in[5], in[6], in[7], in[8], 3, 5),
                              plan)};
     }},
    {"spatial_mix_grid", "spatial_mix_grid_model",
     {normal({1, kN, kF}, false), index({1, kN}, kGridXY * kGridXY), uniform01({1, kN}, false), normal({kF}, false),
      normal({kF}, false), normal({kF, 1, 3, 3}, false), normal({kF}, false), normal({kF, 1, 3, 3}, false),
      normal({kF}, false)},
     [](V& in) {
       const ops::ScatterPlan plan = ops::scatter_plan(in[1], kGridXY * kGridXY);
       return V{occupied_rows(
           ops::spatial_mix_grid(in[0], plan, in[2], in[3], in[4], in[5], in[6], in[7], in[8], kGridXY, kGridXY), plan)};
     }, true},
    {"channel_mlp", "channel_mlp_gathered",  // x [2, 9, 8] + grid [2, 6, 8][cell]: the batch's cell offsets
     {normal({2, 9, 8}, false), normal({2, 6, 8}, false), index({2, 9}, 6), normal({8, 8}, false), normal({8}, false),
      normal({8, 8}, false), normal({8}, false)},
     [](V& in) {
       const ops::GatheredResidual g{in[1], ops::scatter_plan(in[2], 6)};
       return V{ops::channel_mlp(in[0], in[3], in[4], in[5], in[6], ops::TokenLayout::ChannelsLast, &g)};
     }},
});

}  // namespace
}  // namespace waffle::test
