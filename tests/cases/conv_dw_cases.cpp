// Registry cases for conv_dw3x3: odd planes (1x1, single rows and columns, widths either side
// of the CUDA tile widths 16 and 32), with and without bias, and the model's grids at F = 256:
// the 250 x 250 XY plane, the 64 x 1024 range image and the 250 x 12 side planes.
#include "tests/cases/model_shapes.h"
#include "tests/op_registry.h"

namespace waffle::test {
namespace {
using V = std::vector<Tensor>;

std::vector<InputSpec> dw_inputs(Shape x) {
  const int64_t C = x[1];
  return {normal(std::move(x)), normal({C, 1, 3, 3}), normal({C})};
}
V dw(V& in) { return V{ops::conv_dw3x3(in[0], in[1], in[2])}; }

RegisterCases conv_dw_cases({
    {"conv_dw3x3", "conv_dw3x3_bias", dw_inputs({2, 3, 5, 7}), dw},
    {"conv_dw3x3", "conv_dw3x3_nobias", {normal({2, 3, 6, 4}), normal({3, 1, 3, 3})},
     [](V& in) { return V{ops::conv_dw3x3(in[0], in[1], Tensor())}; }},
    {"conv_dw3x3", "conv_dw3x3_1x1", dw_inputs({2, 2, 1, 1}), dw},
    {"conv_dw3x3", "conv_dw3x3_row", dw_inputs({1, 3, 1, 9}), dw},
    {"conv_dw3x3", "conv_dw3x3_col", dw_inputs({1, 3, 9, 1}), dw},
    {"conv_dw3x3", "conv_dw3x3_narrow_tiles", dw_inputs({2, 3, 37, 17}), dw, false, 1e-5, 1e-6, 40},
    {"conv_dw3x3", "conv_dw3x3_wide_tiles", dw_inputs({2, 2, 35, 70}), dw, false, 1e-5, 1e-6, 40},
    {"conv_dw3x3", "conv_dw3x3_model_xy", dw_inputs({1, kF, kGridXY, kGridXY}), dw, true, 1e-5, 1e-6, 3},
    {"conv_dw3x3", "conv_dw3x3_model_range", dw_inputs({1, kF, kRangeH, kRangeW}), dw, true, 1e-5, 1e-6, 3},
    {"conv_dw3x3", "conv_dw3x3_model_side", dw_inputs({1, kF, kGridXY, 12}), dw, true, 1e-5, 1e-6, 3},
});

}  // namespace
}  // namespace waffle::test
