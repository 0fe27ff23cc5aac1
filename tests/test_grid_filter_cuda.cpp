// grid_filter on CUDA against the CPU on the real cells of scan 00/000000's XY plane, with the
// residual folded in and the second sample dropped: a training crop (20,000 points, whose rows
// the cell sums read into shared memory, a block a row, its large cells spanning the threads'
// chunks) and the whole scan (58,568 points: the rows are too long, a thread a cell). The
// registry's cases check small and crowded shapes; these check the kernels' paths at real sizes.
#include <gtest/gtest.h>

#include "engine/autograd.h"
#include "engine/ops.h"
#include "engine/random.h"
#include "kernels/device.h"
#include "model/preprocess.h"
#include "tests/kitti00_cells.h"
#include "tests/op_registry.h"

namespace waffle {
namespace {

// y and the gradients of x, w1, b1, w2, b2, the residual and scale.
std::vector<Tensor> run(const std::vector<Tensor>& in, const std::vector<int32_t>& cells, const Tensor& weight,
                        const Tensor& g, int64_t H, int64_t W, Device dev) {
  const int64_t B = g.size(0), N = g.size(2);
  const ops::ScatterPlan plan = ops::scatter_plan(Tensor::from_vector(cells, {B, N}).to(dev), H * W);
  std::vector<Tensor> p;
  for (const Tensor& t : in) p.push_back(t.detach().to(dev).set_requires_grad());
  const ops::GridFilterResidual r{p[5], p[6], {1.25, 0.0}};
  Tensor y = ops::grid_filter(p[0], plan, weight.to(dev), p[1], p[2], p[3], p[4], H, W, &r);
  y.backward(g.to(dev));
  std::vector<Tensor> out{y.detach().to(Device::CPU)};
  for (Tensor& t : p) out.push_back(t.grad().to(Device::CPU));
  return out;
}

TEST(GridFilterCuda, MatchesTheCpuOnACropAndAWholeScan) {
  if (kernels::cuda::device_count() == 0) GTEST_SKIP() << "no CUDA device";
  const model::PreprocessConfig cfg = model::PreprocessConfig::semantickitti(true);
  const model::PreparedScan scan = test::kitti00_cells(cfg);
  const int64_t H = cfg.projections[0].grid0, W = cfg.projections[0].grid1, C = 16, B = 2;
  for (int64_t N : {int64_t(20000), scan.size()}) {
    SCOPED_TRACE(testing::Message() << N << " points");
    std::vector<int32_t> cells;
    for (int64_t b = 0; b < B; ++b) cells.insert(cells.end(), scan.cells.begin(), scan.cells.begin() + N);
    Generator gen(7);
    std::vector<Tensor> in;  // x, w1, b1 (+ 6: the ReLU's inputs clear of 0), w2, b2, residual, scale
    for (Shape s : {Shape{B, C, N}, Shape{C, 1, 3, 3}, Shape{C}, Shape{C, 1, 3, 3}, Shape{C}, Shape{B, C, N}, Shape{C, 1, 1}})
      in.push_back(randn(s, gen));
    in[2] = ops::add(in[2], Tensor::full({C}, 6.0, DType::F32, Device::CPU));
    const Tensor weight = rand_uniform({B, N}, 0.0, 1.0, gen), g = randn({B, C, N}, gen);
    const auto cpu = run(in, cells, weight, g, H, W, Device::CPU), gpu = run(in, cells, weight, g, H, W, Device::CUDA);
    const char* names[] = {"y", "x", "w1", "b1", "w2", "b2", "residual", "scale"};
    for (size_t i = 0; i < cpu.size(); ++i)  // fp32 roundings in other orders (sums in double on both)
      EXPECT_LE(test::rel_l2(gpu[i], cpu[i]), 1e-5) << names[i];
  }
}

}  // namespace
}  // namespace waffle
