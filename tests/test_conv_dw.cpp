// conv_dw3x3 against PyTorch (torch.nn.functional.conv2d(groups=C, padding=1), float64), from
// tests/fixtures/conv_dw written by tools/reference/conv_dw_fixtures.py: the output and the
// gradients of sum(y * u), in float64 and float32. Also: bad inputs throw a waffle::Error.
#include <gtest/gtest.h>

#include "engine/autograd.h"
#include "engine/ops.h"
#include "tests/fixture_text.h"
#include "tests/op_registry.h"

namespace waffle::test {
namespace {

TEST(ConvDwReference, MatchesPyTorch) {
  auto cases = read_fixture(std::string(WAFFLE_SOURCE_DIR) + "/tests/fixtures/conv_dw/conv_dw3x3.txt");
  ASSERT_EQ(cases.size(), 5u);
  for (DType dt : {DType::F64, DType::F32})
    for (const auto& fc : cases) {
      const double tol = dt == DType::F64 ? 1e-12 : 1e-5;
      const bool bias = fc.param("bias") != 0;
      Tensor x = fc.tensor("x", dt).set_requires_grad(), w = fc.tensor("weight", dt).set_requires_grad();
      Tensor b = fc.tensor("bias", dt, bias);
      if (bias) b.set_requires_grad();
      Tensor y = ops::conv_dw3x3(x, w, b);
      EXPECT_LE(rel_l2(y, fc.tensor("y", DType::F64)), tol) << fc.name << " y " << dtype_name(dt);
      ops::sum(ops::mul(y, fc.tensor("u", dt))).backward();
      EXPECT_LE(rel_l2(x.grad(), fc.tensor("dx", DType::F64)), tol) << fc.name << " dx " << dtype_name(dt);
      EXPECT_LE(rel_l2(w.grad(), fc.tensor("dweight", DType::F64)), tol) << fc.name << " dw " << dtype_name(dt);
      if (bias) {
        EXPECT_LE(rel_l2(b.grad(), fc.tensor("dbias", DType::F64)), tol) << fc.name << " db " << dtype_name(dt);
      }
    }
}

TEST(ConvDwErrors, BadInputsThrow) {
  auto throws_naming_op = [](auto&& f) {
    try {
      f();
      ADD_FAILURE() << "expected a waffle::Error";
    } catch (const Error& e) {
      EXPECT_NE(std::string(e.what()).find("conv_dw3x3"), std::string::npos) << e.what();
    }
  };
  Tensor x = Tensor::zeros({1, 4, 5, 5});
  throws_naming_op([&] { ops::conv_dw3x3(x, Tensor::zeros({4, 1, 5, 5}), Tensor()); });
  throws_naming_op([&] { ops::conv_dw3x3(x, Tensor::zeros({3, 1, 3, 3}), Tensor()); });
  throws_naming_op([&] { ops::conv_dw3x3(x, Tensor::zeros({4, 1, 3, 3}), Tensor::zeros({5})); });
  throws_naming_op([&] { ops::conv_dw3x3(Tensor::zeros({4, 5, 5}), Tensor::zeros({4, 1, 3, 3}), Tensor()); });
}

}  // namespace
}  // namespace waffle::test
