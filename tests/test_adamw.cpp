// adamw_update against five steps of real torch.optim.AdamW (float64 fixtures from
// tools/reference/make_loss_fixtures.py): param and both moments after every step, for two
// hyper-parameter sets; the span-table entry point against per-tensor updates; errors.
#include <gtest/gtest.h>

#include "engine/ops.h"
#include "kernels/adamw.h"
#include "kernels/device.h"
#include "tests/loss_fixture.h"
#include "tests/op_registry.h"

namespace waffle::test {
namespace {

const LossFixture& fx() {
  static const LossFixture f("adamw.txt");
  return f;
}

void run_against_torch(const std::string& tag, DType dt, Device dev, double rtol, double atol) {
  ops::AdamWParams hp;
  hp.lr = fx().param(tag, "lr");
  hp.beta1 = fx().param(tag, "beta1");
  hp.beta2 = fx().param(tag, "beta2");
  hp.eps = fx().param(tag, "eps");
  hp.weight_decay = fx().param(tag, "weight_decay");
  Tensor p = fx().f64(tag, "p0").to(dt).to(dev).clone();
  Tensor m = Tensor::zeros(p.shape(), dt, dev), v = Tensor::zeros(p.shape(), dt, dev);
  for (int t = 1; t <= 5; ++t) {
    hp.step = t;
    const std::string s = std::to_string(t);
    ops::adamw_update(p, fx().f64(tag, "g" + s).to(dt).to(dev), m, v, hp);
    expect_close(p, fx().f64(tag, "p" + s), rtol, atol, tag + " param after step " + s);
    expect_close(m, fx().f64(tag, "m" + s), rtol, atol, tag + " m after step " + s);
    expect_close(v, fx().f64(tag, "v" + s), rtol, atol * 1e-2, tag + " v after step " + s);
  }
}

TEST(AdamW, MatchesTorchFloat64) {
  for (std::string tag : {"aw1", "aw2"}) run_against_torch(tag, DType::F64, Device::CPU, 1e-13, 1e-15);
}
TEST(AdamW, MatchesTorchFloat32) {
  for (std::string tag : {"aw1", "aw2"}) run_against_torch(tag, DType::F32, Device::CPU, 1e-5, 1e-6);
}
TEST(AdamW, CudaMatchesTorch) {
  if (!have_cuda()) GTEST_SKIP() << "no CUDA device";
  for (std::string tag : {"aw1", "aw2"}) run_against_torch(tag, DType::F32, Device::CUDA, 1e-5, 1e-6);
}

// Three tensors of odd sizes cut into spans of 5 elements: the span-table update must equal
// updating each tensor on its own, bit for bit.
struct ThreeTensors {
  std::vector<Tensor> p, g, m, v;
  explicit ThreeTensors(Device dev) {
    Generator gen(9);
    for (int64_t n : {13, 1, 22}) {
      p.push_back(randn({n}, gen, DType::F32, dev));
      g.push_back(randn({n}, gen, DType::F32, dev));
      m.push_back(randn({n}, gen, DType::F32, dev));
      v.push_back(rand_uniform({n}, 0.1, 2, gen, DType::F32, dev));
    }
  }
  std::vector<kernels::AdamWSpan<float>> spans() {
    std::vector<kernels::AdamWSpan<float>> t;
    for (size_t i = 0; i < p.size(); ++i)
      t.push_back({p[i].data<float>(), g[i].data<float>(), m[i].data<float>(), v[i].data<float>(), p[i].numel()});
    return kernels::adamw_split_spans(t, 5);
  }
};

TEST(AdamW, SpanTableMatchesPerTensorUpdates) {
  const auto s = kernels::adamw_scalars(1e-2, 0.9, 0.999, 1e-8, 5e-2, 3);
  ThreeTensors a(Device::CPU), b(Device::CPU);
  auto spans = a.spans();
  EXPECT_EQ(spans.size(), 3u + 1u + 5u);  // 13 -> 5+5+3, 1 -> 1, 22 -> 5*4+2
  kernels::cpu::adamw_update_spans(spans.data(), static_cast<int64_t>(spans.size()), s);
  for (size_t i = 0; i < b.p.size(); ++i)
    kernels::cpu::adamw_update(b.p[i].data<float>(), b.g[i].data<float>(), b.m[i].data<float>(),
                               b.v[i].data<float>(), b.p[i].numel(), s);
  for (size_t i = 0; i < a.p.size(); ++i) {
    EXPECT_TRUE(bitwise_equal(a.p[i], b.p[i])) << "param " << i;
    EXPECT_TRUE(bitwise_equal(a.m[i], b.m[i])) << "m " << i;
    EXPECT_TRUE(bitwise_equal(a.v[i], b.v[i])) << "v " << i;
  }
}

TEST(AdamW, CudaSpanTableMatchesPerTensorUpdates) {
  if (!have_cuda()) GTEST_SKIP() << "no CUDA device";
#ifdef WAFFLE_WITH_CUDA
  const auto s = kernels::adamw_scalars(1e-2, 0.9, 0.999, 1e-8, 5e-2, 3);
  ThreeTensors a(Device::CUDA), b(Device::CUDA);
  auto spans = a.spans();
  const size_t bytes = sizeof(spans[0]) * spans.size();
  Tensor table = Tensor::empty({static_cast<int64_t>(bytes)}, DType::U8, Device::CUDA);
  auto st = kernels::cuda::current_stream();
  kernels::cuda::memcpy_h2d(table.data_ptr(), spans.data(), bytes, st);
  kernels::cuda::adamw_update_spans(static_cast<const kernels::AdamWSpan<float>*>(table.data_ptr()),
                                    static_cast<int64_t>(spans.size()), s, st);
  for (size_t i = 0; i < b.p.size(); ++i)
    kernels::cuda::adamw_update(b.p[i].data<float>(), b.g[i].data<float>(), b.m[i].data<float>(),
                                b.v[i].data<float>(), b.p[i].numel(), s, st);
  kernels::cuda::synchronize(st);
  for (size_t i = 0; i < a.p.size(); ++i) {
    EXPECT_TRUE(bitwise_equal(a.p[i], b.p[i])) << "param " << i;
    EXPECT_TRUE(bitwise_equal(a.m[i], b.m[i])) << "m " << i;
    EXPECT_TRUE(bitwise_equal(a.v[i], b.v[i])) << "v " << i;
  }
#endif
}

TEST(AdamW, Errors) {
  Tensor p = Tensor::zeros({4}), g = Tensor::zeros({4}), m = Tensor::zeros({4}), v = Tensor::zeros({4});
  Tensor bad = Tensor::zeros({5});
  ops::AdamWParams hp;
  EXPECT_THROW(ops::adamw_update(p, bad, m, v, hp), Error);
  EXPECT_THROW(ops::adamw_update(p, g, bad, v, hp), Error);
  Tensor g64 = Tensor::zeros({4}, DType::F64);
  EXPECT_THROW(ops::adamw_update(p, g64, m, v, hp), Error);
  hp.step = 0;
  EXPECT_THROW(ops::adamw_update(p, g, m, v, hp), Error);
  hp.step = 1;
  Tensor strided = Tensor::zeros({4, 2}).transpose(0, 1);
  Tensor g2 = Tensor::zeros({2, 4}), m2 = Tensor::zeros({2, 4}), v2 = Tensor::zeros({2, 4});
  EXPECT_THROW(ops::adamw_update(strided, g2, m2, v2, hp), Error);
}

// The op over a model's slots (one launch through the span table) against the op on each,
// bit for bit, on each device; a slot on another device is refused.
TEST(AdamW, OneCallOverSlotsMatchesTheOpOnEach) {
  for (Device dev : {Device::CPU, Device::CUDA}) {
    if (dev == Device::CUDA && !have_cuda()) continue;
    ThreeTensors a(dev), b(dev);
    ops::AdamWParams hp;
    hp.lr = 1e-2, hp.weight_decay = 5e-2, hp.step = 3;
    std::vector<ops::AdamWSlot> slots;
    for (size_t i = 0; i < a.p.size(); ++i) slots.push_back({&a.p[i], a.g[i], &a.m[i], &a.v[i]});
    ops::adamw_update(slots, hp);
    for (size_t i = 0; i < b.p.size(); ++i) ops::adamw_update(b.p[i], b.g[i], b.m[i], b.v[i], hp);
    for (size_t i = 0; i < a.p.size(); ++i) {
      EXPECT_TRUE(bitwise_equal(a.p[i], b.p[i])) << device_name(dev) << " param " << i;
      EXPECT_TRUE(bitwise_equal(a.m[i], b.m[i])) << device_name(dev) << " m " << i;
      EXPECT_TRUE(bitwise_equal(a.v[i], b.v[i])) << device_name(dev) << " v " << i;
    }
  }
  ThreeTensors c(Device::CPU);
  Tensor g64 = c.g[1].to(DType::F64);
  std::vector<ops::AdamWSlot> mixed{{&c.p[0], c.g[0], &c.m[0], &c.v[0]}, {&c.p[1], g64, &c.m[1], &c.v[1]}};
  EXPECT_THROW(ops::adamw_update(mixed, ops::AdamWParams{}), Error);
}

}  // namespace
}  // namespace waffle::test
