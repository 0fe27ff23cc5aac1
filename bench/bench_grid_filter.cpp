// The spatial mix's grid branch in training, forward and backward, on scan 00/000000's cells
// (58,568 points) for projection `proj` (0 the 250 x 250 XY plane, 1 the 250 x 12 XZ plane):
// ops::grid_filter on the touched cells (sparse:1) against the dense ops over whole grids
// (sparse:0: scatter_add, conv_dw3x3, relu, conv_dw3x3, gather). CUDA at the model's F = 256;
// the CPU at F = 32 (F = 256 takes seconds there).
#include <benchmark/benchmark.h>

#include "bench/bench_scan.h"
#include "bench/bench_util.h"
#include "engine/autograd.h"
#include "engine/ops.h"

namespace waffle::bench {
namespace {

void run_grid_branch(benchmark::State& state, Device dev, int64_t C) {
  if (dev == Device::CUDA && skip_without_cuda(state)) return;
  const bool sparse = state.range(0) != 0;
  const int proj = int(state.range(1));
  const model::PreparedScan& scan = kitti_prepared();
  const model::Projection pr = model::PreprocessConfig::semantickitti().projections.at(proj);
  const int64_t H = pr.grid0, W = pr.grid1, N = scan.size();
  std::vector<int32_t> cells(scan.cells.begin() + proj * N, scan.cells.begin() + (proj + 1) * N);
  const ops::ScatterPlan plan = ops::scatter_plan(Tensor::from_vector(cells, {1, N}, dev), H * W);
  Generator g(5);
  Tensor x = random_tensor({1, C, N}, dev, 1).set_requires_grad(), weight = rand_uniform({1, N}, 0.0, 1.0, g).to(dev);
  Tensor w1 = random_tensor({C, 1, 3, 3}, dev, 2).set_requires_grad(), b1 = random_tensor({C}, dev, 3).set_requires_grad();
  Tensor w2 = random_tensor({C, 1, 3, 3}, dev, 4).set_requires_grad(), b2 = random_tensor({C}, dev, 5).set_requires_grad();
  const Tensor up = random_tensor({1, C, N}, dev, 6);
  auto step = [&] {
    Tensor y;
    if (sparse) {
      y = ops::grid_filter(x, plan, weight, w1, b1, w2, b2, H, W);
    } else {
      Tensor grid = ops::scatter_add(x, plan, weight).reshape({1, C, H, W});
      y = ops::gather(ops::conv_dw3x3(ops::relu(ops::conv_dw3x3(grid, w1, b1)), w2, b2).reshape({1, C, H * W}), plan);
    }
    y.backward(up);
  };
  time_steps(state, dev, step);
  // The floor: x and y forward, the incoming gradient and dx backward, once each ([1, C, N]).
  report(state, 4.0 * double(C * N) * sizeof(float));
  state.SetLabel(sparse ? "touched cells (grid_filter)" : "whole grids (dense ops)");
}

void BM_grid_filter_fwd_bwd_cpu(benchmark::State& s) { run_grid_branch(s, Device::CPU, 32); }
void BM_grid_filter_fwd_bwd_cuda(benchmark::State& s) { run_grid_branch(s, Device::CUDA, 256); }
BENCHMARK(BM_grid_filter_fwd_bwd_cpu)->ArgNames({"sparse", "proj"})->ArgsProduct({{0, 1}, {0, 1}})
    ->UseRealTime()->Unit(benchmark::kMillisecond);
BENCHMARK(BM_grid_filter_fwd_bwd_cuda)->ArgNames({"sparse", "proj"})->ArgsProduct({{0, 1}, {0, 1}})
    ->UseManualTime()->Unit(benchmark::kMillisecond);

}  // namespace
}  // namespace waffle::bench
