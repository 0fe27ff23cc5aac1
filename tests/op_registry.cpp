// The op registry's storage, input generation and comparison helpers.
#include "tests/op_registry.h"

#include <cmath>
#include <cstring>

#include "engine/random.h"
#include "kernels/device.h"
#include "kernels/fused.h"

namespace waffle::test {

std::vector<OpCase>& op_registry() {
  static std::vector<OpCase> cases;
  return cases;
}
RegisterCases::RegisterCases(std::vector<OpCase> cases) {
  for (auto& c : cases) op_registry().push_back(std::move(c));
}

std::vector<Tensor> make_inputs(const OpCase& c, DType dtype, uint64_t seed) {
  Generator g(seed);
  std::vector<Tensor> r;
  for (const InputSpec& s : c.inputs) {
    switch (s.kind) {
      case InputSpec::Normal: r.push_back(randn(s.shape, g, dtype)); break;
      case InputSpec::Uniform01: r.push_back(rand_uniform(s.shape, 0.02, 0.98, g, dtype)); break;
      case InputSpec::Positive: r.push_back(rand_uniform(s.shape, 0.5, 2.0, g, dtype)); break;
      case InputSpec::Index:
      case InputSpec::Labels: {
        std::vector<int32_t> v(shape_numel(s.shape));
        for (auto& x : v) {
          x = static_cast<int32_t>(g.next_u64() % static_cast<uint64_t>(s.range));
          if (s.kind == InputSpec::Labels && g.uniform() < s.ignore_frac) x = 255;
        }
        r.push_back(Tensor::from_vector(v, s.shape));
        break;
      }
    }
  }
  return r;
}

const OpCase& find_case(const std::string& name) {
  for (const auto& c : op_registry())
    if (c.name == name) return c;
  throw Error("no op case named " + name);
}

std::vector<std::string> case_names() {
  std::vector<std::string> r;
  for (const auto& c : op_registry()) r.push_back(c.name);
  return r;
}

namespace {
std::vector<double> as_doubles(const Tensor& t) {
  Tensor h = t.detach().to(Device::CPU).contiguous();
  std::vector<double> v(h.numel());
  switch (h.dtype()) {
    case DType::F32: { auto f = h.to_vector<float>(); v.assign(f.begin(), f.end()); break; }
    case DType::F64: v = h.to_vector<double>(); break;
    case DType::I32: { auto f = h.to_vector<int32_t>(); v.assign(f.begin(), f.end()); break; }
    case DType::I64: { auto f = h.to_vector<int64_t>(); v.assign(f.begin(), f.end()); break; }
    default: { auto f = h.to(DType::F32).to_vector<float>(); v.assign(f.begin(), f.end()); break; }
  }
  return v;
}
}  // namespace

double rel_l2(const Tensor& a, const Tensor& b) {
  WAFFLE_CHECK(a.shape() == b.shape(), "rel_l2: shapes ", shape_str(a.shape()), " vs ", shape_str(b.shape()));
  auto x = as_doubles(a), y = as_doubles(b);
  double num = 0, den = 0;
  for (size_t i = 0; i < x.size(); ++i) {
    if (std::isnan(x[i]) != std::isnan(y[i])) return INFINITY;
    num += (x[i] - y[i]) * (x[i] - y[i]);
    den += y[i] * y[i];
  }
  if (std::isnan(num)) return INFINITY;
  return std::sqrt(num) / std::max(std::sqrt(den), 1e-30);
}

bool bitwise_equal(const Tensor& a, const Tensor& b) {
  if (a.shape() != b.shape() || a.dtype() != b.dtype()) return false;
  Tensor x = a.detach().to(Device::CPU).contiguous(), y = b.detach().to(Device::CPU).contiguous();
  return std::memcmp(x.data_ptr(), y.data_ptr(), x.nbytes()) == 0;
}

bool have_cuda() { return kernels::cuda::device_count() > 0; }

bool wgmma_expected() {
#ifdef WAFFLE_WITH_CUDA
  return have_cuda() && kernels::cuda::device_description().find("(sm_90,") != std::string::npos &&
         kernels::cuda::wgmma_built();
#else
  return false;
#endif
}

}  // namespace waffle::test
