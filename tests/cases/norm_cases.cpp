// Registry cases for batch_norm (training and eval, 1d [B, C, N] and 2d [B, C, H, W] /
// [B, C, N, K], with and without affine, with and without running statistics) and layer_norm.
// Running statistics are inputs 3 and 4 (not differentiated); the op updates them in place in
// training, and the CUDA-vs-CPU check compares them after the op.
#include "tests/cases/model_shapes.h"
#include "tests/op_registry.h"

namespace waffle::test {
namespace {
using V = std::vector<Tensor>;

// x, weight, bias, running_mean, running_var
std::vector<InputSpec> bn_inputs(Shape x, int64_t C) {
  return {normal(std::move(x)), normal({C}), normal({C}), normal({C}, false), positive({C}, false)};
}
// x, running_mean, running_var
std::vector<InputSpec> bn_inputs_noaffine(Shape x, int64_t C) {
  return {normal(std::move(x)), normal({C}, false), positive({C}, false)};
}

V bn_affine(V& in, bool training) {
  return V{ops::batch_norm(in[0], in[1], in[2], in[3], in[4], training)};
}
V bn_noaffine(V& in, bool training) {
  return V{ops::batch_norm(in[0], Tensor(), Tensor(), in[1], in[2], training, 0.3, 1e-3)};
}

RegisterCases norm_cases({
    {"batch_norm", "batch_norm_1d_train", bn_inputs({2, 5, 7}, 5), [](V& in) { return bn_affine(in, true); }},
    {"batch_norm", "batch_norm_1d_eval", bn_inputs({2, 5, 7}, 5), [](V& in) { return bn_affine(in, false); }},
    {"batch_norm", "batch_norm_2d_train", bn_inputs({2, 3, 4, 5}, 3), [](V& in) { return bn_affine(in, true); }},
    {"batch_norm", "batch_norm_2d_eval", bn_inputs({2, 3, 4, 5}, 3), [](V& in) { return bn_affine(in, false); }},
    {"batch_norm", "batch_norm_1d_train_noaffine", bn_inputs_noaffine({3, 4, 5}, 4),
     [](V& in) { return bn_noaffine(in, true); }},
    {"batch_norm", "batch_norm_2d_eval_noaffine", bn_inputs_noaffine({2, 3, 5, 3}, 3),
     [](V& in) { return bn_noaffine(in, false); }},
    {"batch_norm", "batch_norm_2d_train_nostats", {normal({2, 3, 3, 4}), normal({3}), normal({3})},
     [](V& in) {
       Tensor none_mean, none_var;  // track_running_stats=False
       return V{ops::batch_norm(in[0], in[1], in[2], none_mean, none_var, true)};
     }},
    // Many chunks per channel on CUDA (B*S > 8192), B > 1 so chunks straddle samples.
    {"batch_norm", "batch_norm_1d_train_long", bn_inputs({3, 2, 5001}, 2),
     [](V& in) { return bn_affine(in, true); }, false, 1e-5, 1e-6, 8},
    // Spatial mix / channel mix: BatchNorm1d(F) over the scan's points.
    {"batch_norm", "batch_norm_model_train", bn_inputs({1, kF, kN}, kF),
     [](V& in) { return bn_affine(in, true); }, true, 1e-5, 1e-6, 3},
    {"batch_norm", "batch_norm_model_eval", bn_inputs({1, kF, kN}, kF),
     [](V& in) { return bn_affine(in, false); }, true, 1e-5, 1e-6, 3},
    // Embedding: BatchNorm2d(5) over the neighbourhood differences [B, 5, N, K].
    {"batch_norm", "batch_norm_model_embed_2d_train", bn_inputs({1, 5, kN, kK}, 5),
     [](V& in) { return bn_affine(in, true); }, true, 1e-5, 1e-6, 3},

    {"layer_norm", "layer_norm_affine", {normal({2, 5, 7}), normal({5}), normal({5})},
     [](V& in) { return V{ops::layer_norm(in[0], in[1], in[2])}; }},
    {"layer_norm", "layer_norm_noaffine", {normal({3, 4, 6})},
     [](V& in) { return V{ops::layer_norm(in[0], Tensor(), Tensor(), 1e-3)}; }},
    // Several 32-column CUDA blocks, columns straddling samples, C not a multiple of 8 warps.
    {"layer_norm", "layer_norm_many_columns", {normal({3, 9, 45}), normal({9}), normal({9})},
     [](V& in) { return V{ops::layer_norm(in[0], in[1], in[2])}; }},
    {"layer_norm", "layer_norm_model", {normal({1, kF, kN}), normal({kF}), normal({kF})},
     [](V& in) { return V{ops::layer_norm(in[0], in[1], in[2])}; }, true, 1e-5, 1e-6, 3},
});

}  // namespace
}  // namespace waffle::test
