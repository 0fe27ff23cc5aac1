// Registry cases for conv1x1 (with and without bias, grouped, 4-d neighbourhood input) and
// linear_sum (terms in both layouts, both output layouts; its fused CUDA form without gradients
// is checked in tests/test_linear_sum.cpp).
#include "tests/cases/model_shapes.h"
#include "tests/op_registry.h"

namespace waffle::test {
namespace {
using V = std::vector<Tensor>;

RegisterCases gemm_cases({
    {"conv1x1", "conv1x1_bias", {normal({2, 5, 7}), normal({3, 5, 1}), normal({3})},
     [](V& in) { return V{ops::conv1x1(in[0], in[1], in[2])}; }},
    {"conv1x1", "conv1x1_nobias_4d", {normal({2, 5, 3, 4}), normal({6, 5, 1, 1})},
     [](V& in) { return V{ops::conv1x1(in[0], in[1])}; }},
    {"conv1x1", "conv1x1_groups", {normal({2, 6, 5}), normal({4, 3, 1}), normal({4})},
     [](V& in) { return V{ops::conv1x1(in[0], in[1], in[2], 2)}; }},
    // wide enough for the CPU's column tiles and weight-gradient chunks (a ragged last one), in
    // two groups over a batch of two
    {"conv1x1", "conv1x1_tiled_groups", {normal({2, 32, 2500}), normal({8, 16, 1}), normal({8})},
     [](V& in) { return V{ops::conv1x1(in[0], in[1], in[2], 2)}; }},
    {"conv1x1", "conv1x1_model", {normal({1, kF, kN}), normal({kF, kF, 1}), normal({kF})},
     [](V& in) { return V{ops::conv1x1(in[0], in[1], in[2])}; }, true, 1e-5, 1e-6, 3},
    // a channels-first and a channels-last term into channels-last tokens, over a batch of two
    {"linear_sum", "linear_sum_layouts", {normal({2, 5, 9}), normal({2, 9, 3}), normal({4, 5}), normal({4, 3, 1}),
                                          normal({4})},
     [](V& in) {
       return V{ops::linear_sum({{in[0], in[2]}, {in[1], in[3], ops::TokenLayout::ChannelsLast}}, in[4],
                                ops::TokenLayout::ChannelsLast)};
     }},
    // the classifier's shape: channels-last tokens and the local features, no bias
    {"linear_sum", "linear_sum_model", {normal({1, kN, kF}), normal({1, kF, kN}), normal({19, kF, 1})},
     [](V& in) {
       return V{ops::linear_sum({{in[0], in[2], ops::TokenLayout::ChannelsLast}, {in[1], in[2]}}, Tensor(),
                                ops::TokenLayout::ChannelsFirst)};
     }, true, 1e-5, 1e-6, 3},
});

}  // namespace
}  // namespace waffle::test
