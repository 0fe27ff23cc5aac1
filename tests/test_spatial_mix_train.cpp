// spatial_mix_train (a training layer's whole spatial mix as one op) against the separate ops it
// replaces, batch_norm then grid_filter with the residual folded in (itself bit for bit
// scaled_residual after grid_filter: tests/test_grid_filter.cpp), on the real cells of scan
// 00/000000: the CPU bit for bit (output, every gradient, the running statistics), CUDA within
// fp32's roundings (it normalizes inside the cell sums and forms BatchNorm's input gradient on
// the fly, in other orders). The registry (tests/cases/spatial_mix_train_cases.cpp) has its
// finite-difference and CUDA-vs-CPU checks.
#include <gtest/gtest.h>

#include "engine/autograd.h"
#include "engine/ops.h"
#include "engine/random.h"
#include "kernels/device.h"
#include "model/preprocess.h"
#include "tests/kitti00_cells.h"
#include "tests/op_registry.h"
#include "tests/test_util.h"

namespace waffle {
namespace {

// x, bn weight, bn bias, w1, b1, w2, b2, scale; then the running statistics.
struct Inputs {
  std::vector<Tensor> p;
  Tensor weight, g, running_mean, running_var;
};

Inputs make_inputs(int64_t B, int64_t C, int64_t N, DType dt, Device dev, uint64_t seed) {
  Generator gen(seed);
  Inputs in;
  for (Shape s : {Shape{B, C, N}, Shape{C}, Shape{C}, Shape{C, 1, 3, 3}, Shape{C}, Shape{C, 1, 3, 3}, Shape{C},
                  Shape{C, 1, 1}})
    in.p.push_back(randn(s, gen, dt, dev));
  in.weight = rand_uniform({B, N}, 0.0, 1.0, gen, dt, dev);
  in.g = randn({B, C, N}, gen, dt, dev);
  in.running_mean = randn({C}, gen, dt, dev);
  in.running_var = rand_uniform({C}, 0.5, 2.0, gen, dt, dev);
  return in;
}

// y, the eight gradients, the running mean and variance after the step.
std::vector<Tensor> run(bool fused, const Inputs& in, const ops::ScatterPlan& plan, int64_t H, int64_t W,
                        const std::vector<double>& keep) {
  std::vector<Tensor> p;
  for (const Tensor& t : in.p) p.push_back(t.detach().clone().set_requires_grad());
  Tensor rm = in.running_mean.clone(), rv = in.running_var.clone();
  const ops::BatchNormArgs bn{p[1], p[2], rm, rv, 0.1, 1e-5};
  Tensor y;
  if (fused) {
    y = ops::spatial_mix_train(p[0], bn, plan, in.weight, p[3], p[4], p[5], p[6], H, W, p[7], keep);
  } else {
    const Tensor r = ops::batch_norm(p[0], p[1], p[2], rm, rv, true, 0.1, 1e-5);
    const ops::GridFilterResidual res{p[0], p[7], keep};
    y = ops::grid_filter(r, plan, in.weight, p[3], p[4], p[5], p[6], H, W, &res);
  }
  y.backward(in.g);
  std::vector<Tensor> out{y.detach()};
  for (Tensor& t : p) out.push_back(t.grad());
  out.push_back(rm);
  out.push_back(rv);
  return out;
}

const char* kNames[] = {"y", "x", "bn weight", "bn bias", "w1", "b1", "w2", "b2", "scale", "running mean",
                        "running var"};

// The scan's cells on projection `proj`, twice (a batch of two).
ops::ScatterPlan real_plan(int proj, Device dev, int64_t& N, int64_t& H, int64_t& W) {
  const model::PreprocessConfig cfg = model::PreprocessConfig::semantickitti(true);
  const model::PreparedScan scan = test::kitti00_cells(cfg);
  N = scan.size(), H = cfg.projections[proj].grid0, W = cfg.projections[proj].grid1;
  std::vector<int32_t> cells(scan.cells.begin() + proj * N, scan.cells.begin() + (proj + 1) * N);
  cells.insert(cells.end(), cells.begin(), cells.end());
  return ops::scatter_plan(Tensor::from_vector(cells, {2, N}).to(dev), H * W);
}

TEST(SpatialMixTrain, IsTheSeparateOpsBitForBitOnTheCpu) {
  int64_t N, H, W;
  const ops::ScatterPlan plan = real_plan(0, Device::CPU, N, H, W);
  for (DType dt : {DType::F32, DType::F64})
    for (auto keep : {std::vector<double>{}, std::vector<double>{1.25, 0.0}}) {
      SCOPED_TRACE(testing::Message() << (dt == DType::F64 ? "f64" : "f32") << (keep.empty() ? "" : ", keep"));
      const Inputs in = make_inputs(2, 3, N, dt, Device::CPU, 43);
      const auto a = run(true, in, plan, H, W, keep), b = run(false, in, plan, H, W, keep);
      for (size_t i = 0; i < a.size(); ++i) {
        ASSERT_TRUE(a[i].defined() && b[i].defined()) << kNames[i];
        EXPECT_EQ(a[i].shape(), b[i].shape()) << kNames[i];
        EXPECT_TRUE(test::bitwise_equal(a[i], b[i])) << kNames[i] << ", relative L2 " << test::rel_l2(a[i], b[i]);
      }
    }
}

// CUDA's fused form against the separate CUDA ops at the network's width, on the XY plane and
// the range image (both taken by grid_filter), one sample dropped.
TEST(SpatialMixTrain, CudaMatchesTheSeparateCudaOps) {
  if (kernels::cuda::device_count() == 0) GTEST_SKIP() << "no CUDA device";
  for (int proj : {0, 3}) {
    SCOPED_TRACE(testing::Message() << "projection " << proj);
    int64_t N, H, W;
    const ops::ScatterPlan plan = real_plan(proj, Device::CUDA, N, H, W);
    const Inputs in = make_inputs(2, 256, N, DType::F32, Device::CUDA, 44);
    const auto a = run(true, in, plan, H, W, {1.25, 0.0}), b = run(false, in, plan, H, W, {1.25, 0.0});
    for (size_t i = 0; i < a.size(); ++i)  // fp32's roundings in other orders
      EXPECT_LE(test::rel_l2(a[i].to(Device::CPU), b[i].to(Device::CPU)), 1e-5) << kNames[i];
  }
}

TEST(SpatialMixTrain, Errors) {
  int64_t N, H, W;
  const ops::ScatterPlan plan = real_plan(0, Device::CPU, N, H, W);
  const Inputs in = make_inputs(2, 3, N, DType::F32, Device::CPU, 45);
  const auto& p = in.p;
  const ops::BatchNormArgs bn{p[1], p[2], Tensor(), Tensor()};
  auto call = [&](const ops::BatchNormArgs& b, const ops::ScatterPlan& pl, const Tensor& scale, std::vector<double> keep) {
    return ops::spatial_mix_train(p[0], b, pl, in.weight, p[3], p[4], p[5], p[6], H, W, scale, keep);
  };
  EXPECT_NO_THROW(call(bn, plan, p[7], {}));
  const Tensor two = Tensor::zeros({2}), one = Tensor::zeros({1});
  auto says = [](const std::string& msg, const char* what) {
    EXPECT_NE(msg.find(what), std::string::npos) << msg;
  };
  says(test::error_of([&] { call(ops::BatchNormArgs{two, p[2], Tensor(), Tensor()}, plan, p[7], {}); }), "bn weight");
  says(test::error_of([&] { call(bn, plan, one, {}); }), "scale");
  says(test::error_of([&] { call(bn, plan, p[7], {1.0}); }), "sample factors");
  says(test::error_of([&] { call(bn, ops::scatter_plan(Tensor::zeros({2, N}, DType::I32), 10 * 10), p[7], {}); }), "plan");
  says(test::error_of([&] { call(ops::BatchNormArgs{p[1], p[2], Tensor(), Tensor(), 0.1, 0.0}, plan, p[7], {}); }), "eps");
}

}  // namespace
}  // namespace waffle
