// Registry cases for grid_filter (the spatial mix's grid branch on its touched cells): a small
// odd grid with a batch of two, single-row and single-column planes (the edge columns and rows),
// crowded cells, and the XY plane's real shape.
#include "tests/cases/model_shapes.h"
#include "tests/op_registry.h"

namespace waffle::test {
namespace {
using V = std::vector<Tensor>;

std::vector<InputSpec> filter_inputs(int64_t B, int64_t C, int64_t N, int64_t cells) {
  return {normal({B, C, N}), index({B, N}, cells), uniform01({B, N}, false), normal({C, 1, 3, 3}), normal({C}),
          normal({C, 1, 3, 3}), normal({C})};
}

std::function<V(V&)> filter(int64_t H, int64_t W, double b1_shift = 0) {
  return [H, W, b1_shift](V& in) {
    Tensor b1 = b1_shift == 0 ? in[4] : ops::add(in[4], Tensor::full(in[4].shape(), b1_shift, in[4].dtype(), in[4].device()));
    return V{ops::grid_filter(in[0], ops::scatter_plan(in[1], H * W), in[2], in[3], b1, in[5], in[6], H, W)};
  };
}

// x, plan index, weight, w1, b1, w2, b2, then the folded residual's x and scale
std::vector<InputSpec> residual_inputs(int64_t B, int64_t C, int64_t N, int64_t cells) {
  auto in = filter_inputs(B, C, N, cells);
  in.push_back(normal({B, C, N}));
  in.push_back(normal({C, 1, 1}));
  return in;
}
std::function<V(V&)> filter_residual(int64_t H, int64_t W, std::vector<double> keep, double b1_shift = 0) {
  return [H, W, keep, b1_shift](V& in) {
    Tensor b1 = b1_shift == 0 ? in[4] : ops::add(in[4], Tensor::full(in[4].shape(), b1_shift, in[4].dtype(), in[4].device()));
    const ops::GridFilterResidual r{in[7], in[8], keep};
    return V{ops::grid_filter(in[0], ops::scatter_plan(in[1], H * W), in[2], in[3], b1, in[5], in[6], H, W, &r)};
  };
}

RegisterCases grid_filter_cases({
    {"grid_filter", "grid_filter_small", filter_inputs(2, 4, 11, 35), filter(5, 7)},
    {"grid_filter", "grid_filter_row", filter_inputs(1, 3, 9, 9), filter(1, 9)},
    {"grid_filter", "grid_filter_column", filter_inputs(1, 3, 9, 9), filter(9, 1)},
    {"grid_filter", "grid_filter_crowded", filter_inputs(1, 5, 300, 12), filter(3, 4), false, 1e-5, 1e-6, 8},
    {"grid_filter", "grid_filter_residual", residual_inputs(2, 4, 11, 35), filter_residual(5, 7, {})},
    {"grid_filter", "grid_filter_residual_dropped", residual_inputs(3, 3, 10, 20), filter_residual(4, 5, {1.5, 0.0, 1.5})},
    // b1 + 6: as spatial_mix_model (the ReLU's inputs clear of 0, so CUDA and the CPU agree on its mask)
    {"grid_filter", "grid_filter_model", filter_inputs(1, kF, kN, kGridXY * kGridXY), filter(kGridXY, kGridXY, 6),
     true, 1e-5, 1e-6, 3},
});

}  // namespace
}  // namespace waffle::test
