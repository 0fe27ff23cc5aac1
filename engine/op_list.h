// Every op of the engine, by name. The op test registry must hold at least one case for
// each; tests/test_op_coverage.cpp fails when one is missing, and the static_assert below
// makes a change to the list a deliberate edit.
#pragma once
#include <array>
#include <string_view>

namespace waffle {

inline constexpr std::array<std::string_view, 39> kOpNames = {
    "conv1x1",   "relu",        "gelu",          "add",           "sub",
    "mul",       "scale",       "channel_scale", "drop_path",     "concat",
    "contiguous", "to_device",  "cast",          "reshape",       "transpose",
    "narrow",    "sum",         "mean",          "conv_dw3x3",    "batch_norm",
    "layer_norm", "gather",     "scatter_add",   "max_k",         "softmax",
    "log_softmax", "cross_entropy", "lovasz_softmax", "adamw",
    "edge_conv_max", "channel_mlp", "spatial_mix", "argmax_channels", "scaled_residual",
    "grid_filter", "channel_mix_train", "spatial_mix_train", "linear_sum",
    "spatial_mix_grid",
};
static_assert(kOpNames.size() == 39, "adding an op: add its test case and benchmark too");

}  // namespace waffle
