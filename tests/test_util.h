// Small helpers shared by test files.
#pragma once
#include <gtest/gtest.h>

#include <cmath>
#include <functional>
#include <string>
#include <vector>

#include "engine/error.h"
#include "engine/random.h"
#include "engine/tensor.h"

namespace waffle::test {

// The message of the waffle::Error that fn throws; a test failure if it throws nothing.
inline std::string error_of(const std::function<void()>& fn) {
  try {
    fn();
  } catch (const Error& e) {
    return e.what();
  }
  ADD_FAILURE() << "expected a waffle::Error";
  return "";
}

// A file of tests/fixtures/pth (the torch.save fixtures).
inline std::string pth_fixture(const std::string& name) {
  return std::string(WAFFLE_SOURCE_DIR) + "/tests/fixtures/pth/" + name;
}

// |t| elementwise, as a contiguous CPU f64 tensor (the absolute sums of rounding-error bounds).
inline Tensor abs_f64(const Tensor& t) {
  Tensor a = t.contiguous().to(Device::CPU).to(DType::F64), r = Tensor::empty(a.shape(), DType::F64);
  const double* p = a.data<double>();
  double* q = r.data<double>();
  for (int64_t i = 0; i < a.numel(); ++i) q[i] = std::fabs(p[i]);
  return r;
}

// A CPU f32 tensor of standard normal values from its own seed.
inline Tensor randn_cpu(const Shape& s, uint64_t seed) {
  Generator g(seed);
  return randn(s, g, DType::F32, Device::CPU);
}

// A CPU i32 index tensor of values in [0, range) from its own seed.
inline Tensor random_index(const Shape& s, int64_t range, uint64_t seed) {
  Generator g(seed);
  int64_t n = 1;
  for (auto d : s) n *= d;
  std::vector<int32_t> v(n);
  for (auto& i : v) i = static_cast<int32_t>(g.next_u64() % range);
  return Tensor::from_vector(v, s);
}

}  // namespace waffle::test
