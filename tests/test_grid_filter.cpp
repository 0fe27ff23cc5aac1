// grid_filter (the spatial mix's grid branch on its touched cells) against the dense ops it
// replaces, gather(conv_dw3x3(relu(conv_dw3x3(scatter_add(x, plan, w), w1, b1)), w2, b2), plan),
// on the real cells of every projection of scan 00/000000: the same forward bit for bit (the
// same terms in the same order, absent cells adding nothing) and the same gradients up to the
// order of the double weight sums. The registry (tests/cases/grid_filter_cases.cpp) has its
// finite-difference and CUDA-vs-CPU checks.
#include <gtest/gtest.h>

#include "engine/autograd.h"
#include "engine/ops.h"
#include "engine/random.h"
#include "io/point_cloud.h"
#include "model/preprocess.h"
#include "tests/kitti00_cells.h"
#include "tests/op_registry.h"
#include "tests/test_util.h"

namespace waffle {
namespace {

struct Grads {
  Tensor y, gx, gw1, gb1, gw2, gb2;
};

Grads run(bool sparse, const Tensor& x0, const ops::ScatterPlan& plan, const Tensor& weight, const Tensor& w10,
          const Tensor& b10, const Tensor& w20, const Tensor& b20, const Tensor& g, int64_t H, int64_t W) {
  Tensor x = x0.detach().set_requires_grad(), w1 = w10.detach().set_requires_grad(), b1 = b10.detach().set_requires_grad(),
         w2 = w20.detach().set_requires_grad(), b2 = b20.detach().set_requires_grad();
  Tensor y;
  if (sparse) {
    y = ops::grid_filter(x, plan, weight, w1, b1, w2, b2, H, W);
  } else {
    const int64_t B = x.size(0), C = x.size(1);
    Tensor grid = ops::scatter_add(x, plan, weight).reshape({B, C, H, W});
    grid = ops::conv_dw3x3(ops::relu(ops::conv_dw3x3(grid, w1, b1)), w2, b2).reshape({B, C, H * W});
    y = ops::gather(grid, plan);
  }
  y.backward(g);
  return {y.detach(), x.grad(), w1.grad(), b1.grad(), w2.grad(), b2.grad()};
}

TEST(GridFilter, IsTheDenseOpsOnRealCells) {
  const model::PreprocessConfig cfg = model::PreprocessConfig::semantickitti(true);
  const model::PreparedScan scan = test::kitti00_cells(cfg);
  const int64_t N = scan.size(), C = 4;
  Generator gen(31);
  for (DType dt : {DType::F32, DType::F64})
    for (size_t p = 0; p < cfg.projections.size(); ++p) {
      SCOPED_TRACE(testing::Message() << "projection " << p << (dt == DType::F64 ? ", f64" : ", f32"));
      const int64_t H = cfg.projections[p].grid0, W = cfg.projections[p].grid1;
      std::vector<int32_t> cells(scan.cells.begin() + int64_t(p) * N, scan.cells.begin() + int64_t(p + 1) * N);
      const ops::ScatterPlan plan = ops::scatter_plan(Tensor::from_vector(cells, {1, N}), H * W);
      const Tensor x = randn({1, C, N}, gen).to(dt), weight = rand_uniform({1, N}, 0.0, 1.0, gen).to(dt);
      const Tensor w1 = randn({C, 1, 3, 3}, gen).to(dt), b1 = randn({C}, gen).to(dt),
                   w2 = randn({C, 1, 3, 3}, gen).to(dt), b2 = randn({C}, gen).to(dt), g = randn({1, C, N}, gen).to(dt);
      const Grads a = run(true, x, plan, weight, w1, b1, w2, b2, g, H, W),
                  d = run(false, x, plan, weight, w1, b1, w2, b2, g, H, W);
      EXPECT_TRUE(test::bitwise_equal(a.y, d.y)) << "forward, relative L2 " << test::rel_l2(a.y, d.y);
      const double tol = dt == DType::F64 ? 1e-13 : 1e-6;  // the weight sums' double order; f32 rounding of them
      EXPECT_LE(test::rel_l2(a.gx, d.gx), tol) << "x";
      EXPECT_LE(test::rel_l2(a.gw1, d.gw1), tol) << "w1";
      EXPECT_LE(test::rel_l2(a.gb1, d.gb1), tol) << "b1";
      EXPECT_LE(test::rel_l2(a.gw2, d.gw2), tol) << "w2";
      EXPECT_LE(test::rel_l2(a.gb2, d.gb2), tol) << "b2";
    }
}

// The residual folded in (LayerScale, DropPath, the add) against scaled_residual after the plain
// op: the same roundings, so the output and every gradient bit for bit, on the XY plane's real
// cells for a batch of two (the second sample dropped), f32 and f64.
TEST(GridFilter, TheFoldedResidualIsScaledResidualBitForBit) {
  const model::PreprocessConfig cfg = model::PreprocessConfig::semantickitti(true);
  const model::PreparedScan scan = test::kitti00_cells(cfg);
  const int64_t N = scan.size(), C = 3, B = 2, H = cfg.projections[0].grid0, W = cfg.projections[0].grid1;
  std::vector<int32_t> cells(scan.cells.begin(), scan.cells.begin() + N);
  cells.insert(cells.end(), scan.cells.begin(), scan.cells.begin() + N);
  const ops::ScatterPlan plan = ops::scatter_plan(Tensor::from_vector(cells, {B, N}), H * W);
  Generator gen(41);
  for (DType dt : {DType::F32, DType::F64})
    for (auto keep : {std::vector<double>{}, std::vector<double>{1.25, 0.0}}) {
      SCOPED_TRACE(testing::Message() << (dt == DType::F64 ? "f64" : "f32") << (keep.empty() ? "" : ", keep"));
      std::vector<Tensor> in;  // x, w1, b1, w2, b2, res, scale
      for (Shape s : {Shape{B, C, N}, Shape{C, 1, 3, 3}, Shape{C}, Shape{C, 1, 3, 3}, Shape{C}, Shape{B, C, N}, Shape{C, 1, 1}})
        in.push_back(randn(s, gen).to(dt));
      const Tensor weight = rand_uniform({B, N}, 0.0, 1.0, gen).to(dt), g = randn({B, C, N}, gen).to(dt);
      auto run_one = [&](bool folded) {
        std::vector<Tensor> p;
        for (const Tensor& t : in) p.push_back(t.detach().set_requires_grad());
        Tensor y;
        if (folded) {
          const ops::GridFilterResidual r{p[5], p[6], keep};
          y = ops::grid_filter(p[0], plan, weight, p[1], p[2], p[3], p[4], H, W, &r);
        } else {
          y = ops::scaled_residual(p[5], ops::grid_filter(p[0], plan, weight, p[1], p[2], p[3], p[4], H, W), p[6], keep);
        }
        y.backward(g);
        std::vector<Tensor> out{y.detach()};
        for (Tensor& t : p) out.push_back(t.grad());
        return out;
      };
      const auto a = run_one(true), b = run_one(false);
      const char* names[] = {"y", "x", "w1", "b1", "w2", "b2", "residual", "scale"};
      for (size_t i = 0; i < a.size(); ++i) {
        ASSERT_TRUE(a[i].defined() && b[i].defined()) << names[i];
        EXPECT_EQ(a[i].shape(), b[i].shape()) << names[i];
        EXPECT_TRUE(test::bitwise_equal(a[i], b[i])) << names[i] << ", relative L2 " << test::rel_l2(a[i], b[i]);
      }
    }
}

// The layers of a projection share its plan: the first grid_filter finds the cells, the others
// (and copies of the plan) reuse them, with the same results.
TEST(GridFilter, ThePlanKeepsItsCellsForTheNextLayer) {
  Generator gen(7);
  std::vector<int32_t> cells(40);
  for (auto& c : cells) c = int32_t(gen.next_u64() % 30);
  const ops::ScatterPlan plan = ops::scatter_plan(Tensor::from_vector(cells, {1, 40}), 30);
  const Tensor x = randn({1, 3, 40}, gen), w = rand_uniform({1, 40}, 0.0, 1.0, gen), k = randn({3, 1, 3, 3}, gen),
               b = randn({3}, gen);
  NoGradGuard ng;
  const Tensor first = ops::grid_filter(x, plan, w, k, b, k, b, 5, 6);
  const auto lists = plan.grid_cache->lists;
  ASSERT_TRUE(lists != nullptr);
  const ops::ScatterPlan copy = plan;
  const Tensor again = ops::grid_filter(x, copy, w, k, b, k, b, 5, 6);
  EXPECT_EQ(copy.grid_cache->lists, lists) << "the copy made the lists again";
  EXPECT_TRUE(test::bitwise_equal(again, first));
}

TEST(GridFilter, RefusesAPlanOfAnotherGrid) {
  const ops::ScatterPlan plan = ops::scatter_plan(Tensor::from_vector(std::vector<int32_t>{0, 1, 2}, {1, 3}), 6);
  const Tensor x = Tensor::zeros({1, 2, 3}), w = Tensor::zeros({1, 3}), k = Tensor::zeros({2, 1, 3, 3}),
               b = Tensor::zeros({2});
  const std::string m = test::error_of([&] { ops::grid_filter(x, plan, w, k, b, k, b, 3, 3); });
  EXPECT_NE(m.find("the plan must index x's 1 x 3 points into 3 x 3 cells"), std::string::npos) << m;
}

}  // namespace
}  // namespace waffle
