// batch_norm and layer_norm against PyTorch (torch.nn.functional.batch_norm / layer_norm over
// channels, float64), from tests/fixtures/norm written by tools/reference/norm_fixtures.py:
// outputs, the in-place running-statistics update, and the gradients of sum(y * u). Run in
// float64 (agreement to rounding) and float32 (agreement to fp32 rounding). Also: bad inputs
// throw a waffle::Error that names the op.
#include <gtest/gtest.h>

#include "engine/autograd.h"
#include "engine/ops.h"
#include "tests/fixture_text.h"
#include "tests/op_registry.h"

namespace waffle::test {
namespace {

const std::string kDir = std::string(WAFFLE_SOURCE_DIR) + "/tests/fixtures/norm/";

double tol_for(DType dt) { return dt == DType::F64 ? 1e-12 : 1e-5; }

void expect_close(const Tensor& got, const FixtureCase& fc, const std::string& name, DType dt) {
  ASSERT_TRUE(got.defined()) << fc.name << ": no " << name;
  EXPECT_LE(rel_l2(got, fc.tensor(name, DType::F64)), tol_for(dt)) << fc.name << " " << name << " in "
                                                                     << dtype_name(dt);
}

TEST(NormReference, BatchNormMatchesPyTorch) {
  auto cases = read_fixture(kDir + "batch_norm.txt");
  ASSERT_EQ(cases.size(), 7u);
  for (DType dt : {DType::F64, DType::F32})
    for (const auto& fc : cases) {
      const bool training = fc.param("training") != 0, affine = fc.param("affine") != 0;
      Tensor x = fc.tensor("x", dt).set_requires_grad();
      Tensor w = fc.tensor("weight", dt, affine), b = fc.tensor("bias", dt, affine);
      if (affine) {
        w.set_requires_grad();
        b.set_requires_grad();
      }
      Tensor rm = fc.tensor("running_mean", dt), rv = fc.tensor("running_var", dt);
      Tensor y = ops::batch_norm(x, w, b, rm, rv, training, fc.param("momentum"), fc.param("eps"));
      expect_close(y, fc, "y", dt);
      expect_close(rm, fc, "running_mean_after", dt);
      expect_close(rv, fc, "running_var_after", dt);
      ops::sum(ops::mul(y, fc.tensor("u", dt))).backward();
      expect_close(x.grad(), fc, "dx", dt);
      if (affine) {
        expect_close(w.grad(), fc, "dweight", dt);
        expect_close(b.grad(), fc, "dbias", dt);
      }
    }
}

TEST(NormReference, LayerNormMatchesPyTorch) {
  auto cases = read_fixture(kDir + "layer_norm.txt");
  ASSERT_EQ(cases.size(), 3u);
  for (DType dt : {DType::F64, DType::F32})
    for (const auto& fc : cases) {
      const bool affine = fc.param("affine") != 0;
      Tensor x = fc.tensor("x", dt).set_requires_grad();
      Tensor w = fc.tensor("weight", dt, affine), b = fc.tensor("bias", dt, affine);
      if (affine) {
        w.set_requires_grad();
        b.set_requires_grad();
      }
      Tensor y = ops::layer_norm(x, w, b, fc.param("eps"));
      expect_close(y, fc, "y", dt);
      ops::sum(ops::mul(y, fc.tensor("u", dt))).backward();
      expect_close(x.grad(), fc, "dx", dt);
      if (affine) {
        expect_close(w.grad(), fc, "dweight", dt);
        expect_close(b.grad(), fc, "dbias", dt);
      }
    }
}

// The running statistics keep averaging across calls: two steps equal the recurrence applied
// twice to the batch statistics (computed here by brute force).
TEST(NormReference, BatchNormRunningStatsAccumulate) {
  const int64_t B = 3, C = 2, S = 4;
  std::vector<double> xv(B * C * S);
  for (size_t i = 0; i < xv.size(); ++i) xv[i] = std::sin(0.7 * double(i)) * 3 + double(i % 5);
  Tensor x = Tensor::from_vector(xv, {B, C, S});
  Tensor rm = Tensor::from_vector(std::vector<double>{0.5, -1.0}, {C});
  Tensor rv = Tensor::from_vector(std::vector<double>{2.0, 0.25}, {C});
  const double m = 0.2;
  std::vector<double> em = rm.to_vector<double>(), ev = rv.to_vector<double>();
  for (int step = 0; step < 2; ++step) {
    ops::batch_norm(x, Tensor(), Tensor(), rm, rv, true, m);
    for (int64_t c = 0; c < C; ++c) {
      double s = 0, s2 = 0;
      for (int64_t b = 0; b < B; ++b)
        for (int64_t k = 0; k < S; ++k) s += xv[(b * C + c) * S + k];
      const double mean = s / double(B * S);
      for (int64_t b = 0; b < B; ++b)
        for (int64_t k = 0; k < S; ++k) s2 += std::pow(xv[(b * C + c) * S + k] - mean, 2);
      em[c] = (1 - m) * em[c] + m * mean;
      ev[c] = (1 - m) * ev[c] + m * s2 / double(B * S - 1);
    }
  }
  auto gm = rm.to_vector<double>(), gv = rv.to_vector<double>();
  for (int64_t c = 0; c < C; ++c) {
    EXPECT_NEAR(gm[c], em[c], 1e-12);
    EXPECT_NEAR(gv[c], ev[c], 1e-12);
  }
}

template <class F>
void expect_error_naming(F&& f, const std::string& op) {
  try {
    f();
    ADD_FAILURE() << "expected a waffle::Error from " << op;
  } catch (const Error& e) {
    EXPECT_NE(std::string(e.what()).find(op), std::string::npos) << e.what();
  }
}

TEST(NormErrors, BadInputsThrow) {
  Tensor x = Tensor::zeros({2, 3, 4});
  Tensor rm = Tensor::zeros({3}), rv = Tensor::full({3}, 1.0), none;
  Tensor w4 = Tensor::zeros({4});
  expect_error_naming([&] { ops::batch_norm(x, w4, Tensor(), rm, rv, true); }, "batch_norm");
  expect_error_naming([&] { ops::batch_norm(x, Tensor(), Tensor(), none, none, false); }, "batch_norm");
  Tensor one = Tensor::zeros({1, 3, 1});
  expect_error_naming([&] { ops::batch_norm(one, Tensor(), Tensor(), rm, rv, true); }, "batch_norm");
  Tensor rm_f64 = Tensor::zeros({3}, DType::F64);
  expect_error_naming([&] { ops::batch_norm(x, Tensor(), Tensor(), rm_f64, rv, true); }, "batch_norm");
  expect_error_naming([&] { ops::layer_norm(Tensor::zeros({2, 3, 4, 5}), Tensor(), Tensor()); }, "layer_norm");
  expect_error_naming([&] { ops::layer_norm(x, w4, Tensor()); }, "layer_norm");
}

}  // namespace
}  // namespace waffle::test
