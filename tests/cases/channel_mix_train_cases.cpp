// Registry cases for channel_mix_train (a training layer's channel mix): hidden widths other
// than F, DropPath factors that differ by sample (one dropped), no running statistics, and the
// training shape. Running statistics are inputs 3 and 4 (not differentiated; updated in place).
#include "tests/cases/model_shapes.h"
#include "tests/op_registry.h"

namespace waffle::test {
namespace {
using V = std::vector<Tensor>;

// x, bn weight, bn bias, running mean, running var, w1, b1, w2, b2, scale
std::vector<InputSpec> mix_inputs(int64_t B, int64_t F, int64_t H, int64_t N) {
  return {normal({B, F, N}), normal({F}), normal({F}), normal({F}, false), positive({F}, false), normal({H, F, 1}),
          normal({H}), normal({F, H, 1}), normal({F}), normal({F})};
}

// clear_relu: w1 / 16 and b1 + 8, so that the hidden layer's inputs (about N(8, 1.5)) stay clear
// of the ReLU's kink, where CUDA's and the CPU's roundings could take different sides; w2 / 16
// keeps y near 1, so that the roundings of 20 million outputs stay below the finite
// differences' resolution.
std::function<V(V&)> mix(std::vector<double> keep = {}, bool stats = true, bool clear_relu = false) {
  return [keep, stats, clear_relu](V& in) {
    ops::BatchNormArgs bn{in[1], in[2], stats ? in[3] : Tensor(), stats ? in[4] : Tensor(), 0.1, 1e-5};
    if (!clear_relu) return V{ops::channel_mix_train(in[0], bn, in[5], in[6], in[7], in[8], in[9], keep)};
    Tensor w1 = ops::scale(in[5], 1.0 / 16), w2 = ops::scale(in[7], 1.0 / 16);
    Tensor b1 = ops::add(in[6], Tensor::full(in[6].shape(), 8.0, in[6].dtype(), in[6].device()));
    return V{ops::channel_mix_train(in[0], bn, w1, b1, w2, in[8], in[9], keep)};
  };
}

RegisterCases channel_mix_train_cases({
    {"channel_mix_train", "channel_mix_train_small", mix_inputs(2, 6, 6, 9), mix()},
    {"channel_mix_train", "channel_mix_train_wide_hidden", mix_inputs(3, 4, 7, 5), mix({2.0, 0.0, 2.0})},
    {"channel_mix_train", "channel_mix_train_narrow_hidden_nostats", mix_inputs(2, 5, 3, 6), mix({}, false)},
    {"channel_mix_train", "channel_mix_train_equal_keep", mix_inputs(2, 4, 4, 7), mix({1.25, 1.25})},
    {"channel_mix_train", "channel_mix_train_model", mix_inputs(kTrainBatch, kF, kF, kTrainPoints),
     mix({1.25, 1.25, 0.0, 1.25}, true, true), true, 1e-5, 1e-6, 2, 1e-4},
});

}  // namespace
}  // namespace waffle::test
