// Registry cases for the elementwise, view/copy and reduction ops.
#include "tests/cases/model_shapes.h"
#include "tests/op_registry.h"

namespace waffle::test {
namespace {
using V = std::vector<Tensor>;

Generator& dp_rng() {
  static Generator g(2024);
  return g;
}

RegisterCases core_cases({
    {"relu", "relu_odd", {normal({2, 3, 7})}, [](V& in) { return V{ops::relu(in[0])}; }},
    {"relu", "relu_model", {normal({1, kF, kN})}, [](V& in) { return V{ops::relu(in[0])}; }, true, 1e-6, 1e-6, 3},
    {"gelu", "gelu_odd", {normal({2, 5, 3})}, [](V& in) { return V{ops::gelu(in[0])}; }},
    {"gelu", "gelu_model", {normal({1, kF, kN})}, [](V& in) { return V{ops::gelu(in[0])}; }, true, 1e-5, 1e-6, 3},
    {"add", "add_odd", {normal({2, 3, 5}), normal({2, 3, 5})}, [](V& in) { return V{ops::add(in[0], in[1])}; }},
    {"add", "add_model", {normal({1, kF, kN}), normal({1, kF, kN})},
     [](V& in) { return V{ops::add(in[0], in[1])}; }, true, 1e-6, 1e-6, 3},
    {"sub", "sub_odd", {normal({3, 1, 4}), normal({3, 1, 4})}, [](V& in) { return V{ops::sub(in[0], in[1])}; }},
    {"sub", "sub_model", {normal({1, kF, kN}), normal({1, kF, kN})},
     [](V& in) { return V{ops::sub(in[0], in[1])}; }, true, 1e-6, 1e-6, 3},
    {"mul", "mul_odd", {normal({2, 3, 5}), normal({2, 3, 5})}, [](V& in) { return V{ops::mul(in[0], in[1])}; }},
    {"mul", "mul_model", {normal({1, kF, kN}), normal({1, kF, kN})},
     [](V& in) { return V{ops::mul(in[0], in[1])}; }, true, 1e-6, 1e-6, 3},
    {"scale", "scale_odd", {normal({2, 3, 5})}, [](V& in) { return V{ops::scale(in[0], -0.37)}; }},
    {"scale", "scale_model", {normal({1, kF, kN})}, [](V& in) { return V{ops::scale(in[0], 1.7)}; }, true, 1e-6, 1e-6, 3},
    {"channel_scale", "channel_scale_odd", {normal({2, 5, 7}), normal({5, 1, 1})},
     [](V& in) { return V{ops::channel_scale(in[0], in[1])}; }},
    {"channel_scale", "channel_scale_grid", {normal({2, 3, 4, 5}), normal({3})},
     [](V& in) { return V{ops::channel_scale(in[0], in[1])}; }},
    {"channel_scale", "channel_scale_model", {normal({1, kF, kN}), normal({kF, 1, 1})},
     [](V& in) { return V{ops::channel_scale(in[0], in[1])}; }, true, 1e-5, 1e-6, 3},
    // DropPath draws its mask on the host: each call seeds its own generator, so the CPU and
    // CUDA runs (and every finite-difference evaluation) see the same mask.
    {"drop_path", "drop_path_odd", {normal({6, 3, 5})}, [](V& in) {
       Generator g(11);
       return V{ops::drop_path(in[0], 0.4, true, g)};
     }},
    {"drop_path", "drop_path_model", {normal({4, kF, 2000})}, [](V& in) {
       Generator g(12);
       return V{ops::drop_path(in[0], 0.2, true, g)};
     }, true, 1e-6, 1e-6, 3},
    {"drop_path", "drop_path_eval_identity", {normal({2, 3, 4})}, [](V& in) {
       return V{ops::drop_path(in[0], 0.5, false, dp_rng())};
     }},
    // Fixed factors: a dropped sample, an odd scale, and 1.
    {"scaled_residual", "scaled_residual_odd", {normal({3, 5, 7}), normal({3, 5, 7}), normal({5, 1, 1})},
     [](V& in) { return V{ops::scaled_residual(in[0], in[1], in[2], {0.0, 2.0, 1.25})}; }},
    {"scaled_residual", "scaled_residual_grid", {normal({2, 3, 4, 5}), normal({2, 3, 4, 5}), normal({3})},
     [](V& in) { return V{ops::scaled_residual(in[0], in[1], in[2], {})}; }},
    {"scaled_residual", "scaled_residual_model", {normal({4, kF, 2000}), normal({4, kF, 2000}), normal({kF, 1, 1})},
     [](V& in) { return V{ops::scaled_residual(in[0], in[1], in[2], {1.25, 0.0, 1.25, 1.25})}; }, true, 1e-6,
     1e-6, 3},
    {"concat", "concat_channels", {normal({2, 3, 5}), normal({2, 4, 5})},
     [](V& in) { return V{ops::concat({in[0], in[1]}, 1)}; }},
    {"concat", "concat_last", {normal({2, 3, 2}), normal({2, 3, 5}), normal({2, 3, 1})},
     [](V& in) { return V{ops::concat({in[0], in[1], in[2]}, -1)}; }},
    {"concat", "concat_model", {normal({1, kF, kN}), normal({1, kF, kN})},
     [](V& in) { return V{ops::concat({in[0], in[1]}, 1)}; }, true, 1e-6, 1e-6, 3},
    {"contiguous", "contiguous_transposed", {normal({3, 4, 5})},
     [](V& in) { return V{in[0].transpose(0, 2).contiguous()}; }},
    {"contiguous", "contiguous_model", {normal({1, kN, kF})},
     [](V& in) { return V{in[0].transpose(1, 2).contiguous()}; }, true, 1e-6, 1e-6, 3},
    {"transpose", "transpose_then_mul", {normal({2, 3, 4}), normal({4, 3, 2})},
     [](V& in) { return V{ops::mul(in[0].transpose(0, 2), in[1])}; }},
    {"transpose", "transpose_model", {normal({1, kF, kN})},
     [](V& in) { return V{in[0].transpose(1, 2)}; }, true, 1e-6, 1e-6, 3},
    {"reshape", "reshape_odd", {normal({2, 3, 4})}, [](V& in) { return V{in[0].reshape({4, -1})}; }},
    {"reshape", "reshape_grid_model", {normal({1, kF, kGridXY * kGridXY})},
     [](V& in) { return V{in[0].reshape({1, kF, kGridXY, kGridXY})}; }, true, 1e-6, 1e-6, 3},
    {"narrow", "narrow_middle", {normal({2, 7, 3})}, [](V& in) { return V{in[0].narrow(1, 2, 3)}; }},
    {"narrow", "narrow_model", {normal({1, 2 * kF, kN})}, [](V& in) { return V{in[0].narrow(1, kF, kF)}; },
     true, 1e-6, 1e-6, 3},
    // Through the host and back: a round trip on CUDA, the identity on the CPU.
    {"to_device", "to_device_roundtrip", {normal({2, 3, 4})},
     [](V& in) { return V{ops::scale(in[0].to(Device::CPU), 2.0).to(in[0].device())}; }},
    {"to_device", "to_device_model", {normal({1, kF, kN})},
     [](V& in) { return V{in[0].to(Device::CPU).to(in[0].device())}; }, true, 1e-6, 1e-6, 3},
    {"cast", "cast_f16_roundtrip", {normal({2, 3, 4})}, [](V& in) {
       return V{in[0].to(DType::F16).to(in[0].dtype())};
     }, false, 1e-7, 2e-2, 24, 0.25},
    {"cast", "cast_model", {normal({1, kF, kN})}, [](V& in) {
       return V{in[0].to(DType::BF16).to(in[0].dtype())};
     }, true, 1e-7, 5e-2, 3, 1.0},
    {"sum", "sum_odd", {normal({3, 5, 7})}, [](V& in) { return V{ops::sum(in[0])}; }},
    {"sum", "sum_model", {normal({1, kF, kN})}, [](V& in) { return V{ops::sum(in[0])}; }, true, 1e-5, 1e-6, 3},
    {"mean", "mean_odd", {normal({3, 5, 7})}, [](V& in) { return V{ops::mean(in[0])}; }},
    {"mean", "mean_model", {normal({1, kF, kN})}, [](V& in) { return V{ops::mean(in[0])}; }, true, 1e-5, 1e-6, 3},
});

}  // namespace
}  // namespace waffle::test
