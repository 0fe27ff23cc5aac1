// A training layer's spatial mix, forward and backward, at the training batch (4 x the first
// 20,000 points of scan 00/000000, F = 256 on CUDA, 32 on the CPU) on projection `proj` (0 the
// 250 x 250 XY plane, 1 the 250 x 12 XZ plane, 3 the 64 x 1024 range image). form 2:
// ops::spatial_mix_train (the whole mix as one op); form 1: batch_norm then grid_filter with the
// residual folded in (the fused blocks before it); form 0: batch_norm, the dense grid ops and
// scaled_residual (what `--grid auto` runs on the small planes).
#include <benchmark/benchmark.h>

#include "bench/bench_scan.h"
#include "bench/bench_util.h"
#include "engine/autograd.h"
#include "engine/ops.h"

namespace waffle::bench {
namespace {

void run_spatial_mix(benchmark::State& state, Device dev, int64_t C) {
  if (dev == Device::CUDA && skip_without_cuda(state)) return;
  const int form = int(state.range(0)), proj = int(state.range(1));
  const model::PreparedScan& scan = kitti_prepared();
  const model::Projection pr = model::PreprocessConfig::semantickitti().projections.at(proj);
  constexpr int64_t B = 4, N = 20000;
  const int64_t H = pr.grid0, W = pr.grid1, all = scan.size();
  std::vector<int32_t> cells;
  for (int64_t b = 0; b < B; ++b)
    cells.insert(cells.end(), scan.cells.begin() + proj * all, scan.cells.begin() + proj * all + N);
  const ops::ScatterPlan plan = ops::scatter_plan(Tensor::from_vector(cells, {B, N}, dev), H * W);
  Generator g(5);
  Tensor x = random_tensor({B, C, N}, dev, 1).set_requires_grad(), weight = rand_uniform({B, N}, 0.0, 1.0, g).to(dev);
  Tensor bn_w = random_tensor({C}, dev, 2).set_requires_grad(), bn_b = random_tensor({C}, dev, 3).set_requires_grad();
  Tensor w1 = random_tensor({C, 1, 3, 3}, dev, 4).set_requires_grad(), b1 = random_tensor({C}, dev, 5).set_requires_grad();
  Tensor w2 = random_tensor({C, 1, 3, 3}, dev, 6).set_requires_grad(), b2 = random_tensor({C}, dev, 7).set_requires_grad();
  Tensor scale = random_tensor({C, 1, 1}, dev, 8).set_requires_grad();
  Tensor rm = Tensor::zeros({C}, DType::F32, dev), rv = Tensor::full({C}, 1.0, DType::F32, dev);
  const Tensor up = random_tensor({B, C, N}, dev, 9);
  const std::vector<double> keep{1.25, 0.0, 1.25, 1.25};  // DropPath 0.2 with one sample dropped
  auto step = [&] {
    Tensor y;
    if (form == 2) {
      y = ops::spatial_mix_train(x, ops::BatchNormArgs{bn_w, bn_b, rm, rv}, plan, weight, w1, b1, w2, b2, H, W, scale,
                                 keep);
    } else {
      const Tensor r = ops::batch_norm(x, bn_w, bn_b, rm, rv, true);
      if (form == 1) {
        const ops::GridFilterResidual res{x, scale, keep};
        y = ops::grid_filter(r, plan, weight, w1, b1, w2, b2, H, W, &res);
      } else {
        Tensor grid = ops::scatter_add(r, plan, weight).reshape({B, C, H, W});
        grid = ops::conv_dw3x3(ops::relu(ops::conv_dw3x3(grid, w1, b1)), w2, b2).reshape({B, C, H * W});
        y = ops::scaled_residual(x, ops::gather(grid, plan), scale, keep);
      }
    }
    y.backward(up);
    for (Tensor* t : {&x, &bn_w, &bn_b, &w1, &b1, &w2, &b2, &scale}) t->zero_grad();
  };
  time_steps(state, dev, step);
  // The floor: the [B, C, N] tensors that must pass once each (x and y forward; the incoming
  // gradient, x again for BatchNorm's gradient, and dx backward), the cells' values left out.
  report(state, 5.0 * double(B * C * N) * sizeof(float));
  static const char* labels[] = {"batch_norm + dense grid ops + scaled_residual", "batch_norm + grid_filter (residual)",
                                 "spatial_mix_train"};
  state.SetLabel(labels[form]);
}

void BM_spatial_mix_train_fwd_bwd_cpu(benchmark::State& s) { run_spatial_mix(s, Device::CPU, 32); }
void BM_spatial_mix_train_fwd_bwd_cuda(benchmark::State& s) { run_spatial_mix(s, Device::CUDA, 256); }
BENCHMARK(BM_spatial_mix_train_fwd_bwd_cpu)->ArgNames({"form", "proj"})->ArgsProduct({{0, 1, 2}, {0, 1, 3}})
    ->UseRealTime()->Unit(benchmark::kMillisecond);
BENCHMARK(BM_spatial_mix_train_fwd_bwd_cuda)->ArgNames({"form", "proj"})->ArgsProduct({{0, 1, 2}, {0, 1, 3}})
    ->UseManualTime()->Unit(benchmark::kMillisecond);

}  // namespace
}  // namespace waffle::bench
