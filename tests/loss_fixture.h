// Reads the text fixtures of tests/fixtures/loss (written by
// tools/reference/make_loss_fixtures.py from real PyTorch, float64): one tensor per two lines,
//   <name> <f64|i32> <ndim> <dims...>
//   <values...>
// and '#' comment lines. Also the comparison used by the loss tests.
#pragma once
#include <gtest/gtest.h>

#include <cmath>
#include <fstream>
#include <map>
#include <sstream>
#include <string>

#include "engine/tensor.h"

namespace waffle::test {

class LossFixture {
 public:
  explicit LossFixture(const std::string& file) {
    const std::string path = std::string(WAFFLE_SOURCE_DIR) + "/tests/fixtures/loss/" + file;
    std::ifstream in(path);
    WAFFLE_CHECK(in.good(), "cannot open fixture ", path, " (regenerate with tools/reference/make_loss_fixtures.py)");
    std::string line;
    while (std::getline(in, line)) {
      if (line.empty() || line[0] == '#') continue;
      std::istringstream head(line);
      std::string name, kind;
      int ndim = 0;
      head >> name >> kind >> ndim;
      Shape shape(ndim);
      for (auto& d : shape) head >> d;
      WAFFLE_CHECK(std::getline(in, line), "fixture ", path, ": no values for ", name);
      std::istringstream vals(line);
      const int64_t n = shape_numel(shape);
      if (kind == "i32") {
        std::vector<int32_t> v(n);
        for (auto& x : v) vals >> x;
        t_[name] = Tensor::from_vector(v, shape);
      } else {
        std::vector<double> v(n);
        for (auto& x : v) vals >> x;
        t_[name] = Tensor::from_vector(v, shape);
      }
      WAFFLE_CHECK(!vals.fail(), "fixture ", path, ": short or bad values for ", name);
    }
  }
  const Tensor& operator[](const std::string& name) const {
    auto it = t_.find(name);
    WAFFLE_CHECK(it != t_.end(), "fixture has no tensor ", name);
    return it->second;
  }

 private:
  std::map<std::string, Tensor> t_;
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
    if (!(err <= lim)) {
      if (bad++ < 5) ADD_FAILURE() << what << " element " << i << ": " << x[i] << " vs reference " << y[i];
    }
    worst = std::max(worst, err);
  }
  EXPECT_EQ(bad, 0) << what << ": " << bad << " of " << x.size() << " elements differ; worst |diff| " << worst;
}

}  // namespace waffle::test
