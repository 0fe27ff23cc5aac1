// Registry cases for spatial_mix_train (a training layer's spatial mix: BatchNorm's batch
// statistics, grid_filter, LayerScale, DropPath, the residual): a small odd grid with a batch of
// two, DropPath factors that differ by sample (one dropped), crowded cells without running
// statistics, and the XY plane's real shape at the training batch.
#include "tests/cases/model_shapes.h"
#include "tests/op_registry.h"

namespace waffle::test {
namespace {
using V = std::vector<Tensor>;

// x, plan index, cell weight, bn weight, bn bias, running mean, running var, w1, b1, w2, b2, scale
std::vector<InputSpec> mix_inputs(int64_t B, int64_t C, int64_t N, int64_t cells) {
  return {normal({B, C, N}), index({B, N}, cells), uniform01({B, N}, false), normal({C}), normal({C}),
          normal({C}, false), positive({C}, false), normal({C, 1, 3, 3}), normal({C}), normal({C, 1, 3, 3}),
          normal({C}), normal({C, 1, 1})};
}

// b1_shift: the ReLU's inputs clear of 0 at the model's shape (about N(30, 3)), so that CUDA and
// the CPU agree on its mask and a finite difference of BatchNorm's weight or bias, which moves
// every hidden value of its channel, crosses no kink (grid_filter_model's +6 leaves a few
// crossings in 80,000 points a channel: 5e-4 relative). The small cases keep the mask's work.
std::function<V(V&)> mix(int64_t H, int64_t W, std::vector<double> keep = {}, bool stats = true, double b1_shift = 0) {
  return [H, W, keep, stats, b1_shift](V& in) {
    ops::BatchNormArgs bn{in[3], in[4], stats ? in[5] : Tensor(), stats ? in[6] : Tensor(), 0.1, 1e-5};
    Tensor b1 = b1_shift == 0 ? in[8] : ops::add(in[8], Tensor::full(in[8].shape(), b1_shift, in[8].dtype(), in[8].device()));
    return V{ops::spatial_mix_train(in[0], bn, ops::scatter_plan(in[1], H * W), in[2], in[7], b1, in[9], in[10], H, W,
                                    in[11], keep)};
  };
}

RegisterCases spatial_mix_train_cases({
    {"spatial_mix_train", "spatial_mix_train_small", mix_inputs(2, 4, 11, 35), mix(5, 7)},
    {"spatial_mix_train", "spatial_mix_train_dropped", mix_inputs(3, 3, 10, 20), mix(4, 5, {1.5, 0.0, 1.5})},
    {"spatial_mix_train", "spatial_mix_train_crowded_nostats", mix_inputs(1, 5, 300, 12), mix(3, 4, {}, false),
     false, 1e-5, 1e-6, 8},
    {"spatial_mix_train", "spatial_mix_train_model", mix_inputs(kTrainBatch, kF, kTrainPoints, kGridXY * kGridXY),
     mix(kGridXY, kGridXY, {1.25, 0.0, 1.25, 1.25}, true, 30), true, 1e-5, 1e-6, 2, 1e-4},
});

}  // namespace
}  // namespace waffle::test
