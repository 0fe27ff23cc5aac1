// Access to the loss fixtures of tests/fixtures/loss (tools/reference/make_loss_fixtures.py,
// real PyTorch in float64, shared text format of tests/fixture_text.h), and the elementwise
// comparison the loss tests use.
#pragma once
#include <gtest/gtest.h>

#include <cmath>
#include <string>
#include <vector>

#include "engine/tensor.h"
#include "tests/fixture_text.h"

namespace waffle::test {

class LossFixture {
 public:
  explicit LossFixture(const std::string& file)
      : file_(file), cases_(read_fixture(std::string(WAFFLE_SOURCE_DIR) + "/tests/fixtures/loss/" + file)) {}
  const FixtureCase& at(const std::string& name) const {
    for (const auto& c : cases_)
      if (c.name == name) return c;
    throw Error(str("fixture ", file_, " has no case ", name));
  }
  Tensor f64(const std::string& c, const std::string& t) const { return at(c).tensor(t, DType::F64); }
  // Labels are stored as exact floats: back to int32.
  Tensor i32(const std::string& c, const std::string& t) const {
    const auto& [shape, vals] = at(c).tensors.at(t);
    std::vector<int32_t> v(vals.begin(), vals.end());
    return Tensor::from_vector(v, shape);
  }
  double param(const std::string& c, const std::string& k) const { return at(c).param(k); }

 private:
  std::string file_;
  std::vector<FixtureCase> cases_;
};

// Elementwise |a - b| <= atol + rtol * |b| over every element (a, b converted to double).
inline void expect_close(const Tensor& a, const Tensor& b, double rtol, double atol, const std::string& what) {
  ASSERT_EQ(a.shape(), b.shape()) << what;
  auto x = a.detach().to(Device::CPU).to(DType::F64).contiguous().to_vector<double>();
  auto y = b.detach().to(Device::CPU).to(DType::F64).contiguous().to_vector<double>();
  int64_t bad = 0;
  double worst = 0;
  for (size_t i = 0; i < x.size(); ++i) {
    const double err = std::abs(x[i] - y[i]), lim = atol + rtol * std::abs(y[i]);
    if (!(err <= lim) && bad++ < 5) ADD_FAILURE() << what << " element " << i << ": " << x[i] << " vs reference " << y[i];
    worst = std::max(worst, err);
  }
  EXPECT_EQ(bad, 0) << what << ": " << bad << " of " << x.size() << " elements differ; worst |diff| " << worst;
}

}  // namespace waffle::test
