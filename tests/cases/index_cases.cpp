// Registry cases for gather, scatter_add, max_k and argmax_channels: small odd shapes (repeated indices, empty
// cells, B = 2 with different index sets, long cell segments, padded points) and the model's
// shapes (neighbour gather, grid read-back, scatter into the XY plane and the range image,
// the embedding's max over K). Ties of max_k are tested in tests/test_index.cpp (a tie has
// no derivative, so finite differences cannot check it).
#include "tests/cases/model_shapes.h"
#include "tests/op_registry.h"

namespace waffle::test {
namespace {
using V = std::vector<Tensor>;

// A cell index for [B, N] points where every third point of batch 0 falls in cell 0 (segments
// far longer than the rest), the others spread over `cells`; batch 1 uses another pattern.
Tensor skewed_index(int64_t B, int64_t N, int64_t cells, Device d) {
  std::vector<int32_t> v(B * N);
  for (int64_t b = 0; b < B; ++b)
    for (int64_t n = 0; n < N; ++n)
      v[b * N + n] = static_cast<int32_t>(b == 0 ? (n % 3 == 0 ? 0 : (n * 7) % cells)
                                                 : (n < N / 2 ? cells - 1 : (n * 5 + 1) % cells));
  return Tensor::from_vector(v, {B, N}).to(d);
}

// Padded batch: batch 1 holds only `valid` real points; the rest sit in cell 0 with weight 0.
V padded_scatter(V& in, int64_t valid, int64_t cells) {
  const int64_t B = in[0].size(0), N = in[0].size(2);
  auto idx = in[1].to(Device::CPU).to_vector<int32_t>();
  std::vector<double> mask(B * N, 1.0);
  for (int64_t n = valid; n < N; ++n) {
    idx[N + n] = 0;
    mask[N + n] = 0.0;
  }
  Tensor i = Tensor::from_vector(idx, {B, N}).to(in[0].device());
  Tensor m = Tensor::from_vector(mask, {B, N}).to(in[2].dtype()).to(in[0].device());
  return V{ops::scatter_add(in[0], i, ops::mul(in[2], m), cells)};
}

RegisterCases index_cases({
    // gather
    {"gather", "gather_odd", {normal({2, 3, 7}), index({2, 11}, 7)},
     [](V& in) { return V{ops::gather(in[0], in[1])}; }},
    {"gather", "gather_neighbour_dims", {normal({2, 5, 4}), index({2, 3, 6}, 4)},
     [](V& in) { return V{ops::gather(in[0], in[1])}; }},
    {"gather", "gather_with_plan", {normal({2, 4, 9}), index({2, 13}, 9)},
     [](V& in) { return V{ops::gather(in[0], ops::scatter_plan(in[1], 9))}; }},
    {"gather", "gather_skewed", {normal({2, 3, 40})},
     [](V& in) { return V{ops::gather(in[0], skewed_index(2, 300, 40, in[0].device()))}; }},
    {"gather", "gather_neighbours_model", {normal({1, kF, kN}), index({1, kN * kK}, kN)},
     [](V& in) { return V{ops::gather(in[0], in[1])}; }, true, 1e-6, 1e-6, 3},
    {"gather", "gather_cells_model", {normal({1, kF, kGridXY * kGridXY}), index({1, kN}, kGridXY * kGridXY)},
     [](V& in) { return V{ops::gather(in[0], in[1])}; }, true, 1e-6, 1e-6, 3},
    // scatter_add: 7 points into 5 used cells of 8 (repeats and empty cells)
    {"scatter_add", "scatter_add_odd", {normal({2, 3, 7}), index({2, 7}, 5), positive({2, 7}, false)},
     [](V& in) { return V{ops::scatter_add(in[0], in[1], in[2], 8)}; }},
    {"scatter_add", "scatter_add_noweight", {normal({2, 4, 9}), index({2, 9}, 20)},
     [](V& in) { return V{ops::scatter_add(in[0], in[1], Tensor(), 23)}; }},
    {"scatter_add", "scatter_add_with_plan", {normal({2, 5, 11}), index({2, 11}, 6), positive({2, 11}, false)},
     [](V& in) { return V{ops::scatter_add(in[0], ops::scatter_plan(in[1], 6), in[2])}; }},
    // more than 32 cells, so several warps; cell 0 of batch 0 holds 100 points
    {"scatter_add", "scatter_add_skewed", {normal({2, 37, 300}), positive({2, 300}, false)},
     [](V& in) { return V{ops::scatter_add(in[0], skewed_index(2, 300, 70, in[0].device()), in[1], 70)}; }},
    // one channel (the cells' point counts of prepare_input), long segments
    {"scatter_add", "scatter_add_one_channel", {normal({2, 1, 300}), positive({2, 300}, false)},
     [](V& in) { return V{ops::scatter_add(in[0], skewed_index(2, 300, 70, in[0].device()), in[1], 70)}; }},
    {"scatter_add", "scatter_add_padded", {normal({2, 3, 50}), index({2, 50}, 30), positive({2, 50}, false)},
     [](V& in) { return padded_scatter(in, 17, 30); }},
    {"scatter_add", "scatter_add_xy_model",
     {normal({1, kF, kN}), index({1, kN}, kGridXY * kGridXY), positive({1, kN}, false)},
     [](V& in) { return V{ops::scatter_add(in[0], in[1], in[2], kGridXY * kGridXY)}; }, true, 1e-5, 1e-6, 3},
    // The released code fills only the top 32 rows of the 64 x 1024 range grid (SPEC 2.4).
    {"scatter_add", "scatter_add_range_model",
     {normal({1, kF, kN}), index({1, kN}, 32 * kRangeW), positive({1, kN}, false)},
     [](V& in) { return V{ops::scatter_add(in[0], in[1], in[2], kRangeH * kRangeW)}; }, true, 1e-5, 1e-6, 3},
    // max_k
    {"max_k", "max_k_odd", {normal({2, 3, 5, 7})}, [](V& in) { return V{ops::max_k(in[0])}; }},
    {"max_k", "max_k_k16", {normal({2, 3, 5, 16})}, [](V& in) { return V{ops::max_k(in[0])}; }},
    {"max_k", "max_k_k1", {normal({2, 3, 4, 1})}, [](V& in) { return V{ops::max_k(in[0])}; }},
    {"max_k", "max_k_model", {normal({1, kF, kN, kK})}, [](V& in) { return V{ops::max_k(in[0])}; },
     true, 1e-6, 1e-6, 3},
    // argmax_channels (labels: integers, not differentiated; CUDA must give the same labels)
    {"argmax_channels", "argmax_channels_odd", {normal({2, 5, 7}, false)},
     [](V& in) { return V{ops::argmax_channels(in[0])}; }},
    {"argmax_channels", "argmax_channels_model", {normal({1, kClasses, kN}, false)},
     [](V& in) { return V{ops::argmax_channels(in[0])}; }, true},
});

}  // namespace
}  // namespace waffle::test
