// Generator draws and host-drawn random tensors.
#include "engine/random.h"

#include <sstream>

namespace waffle {

double Generator::uniform() { return std::uniform_real_distribution<double>(0.0, 1.0)(engine_); }
double Generator::uniform(double lo, double hi) {
  return std::uniform_real_distribution<double>(lo, hi)(engine_);
}
double Generator::normal() { return std::normal_distribution<double>(0.0, 1.0)(engine_); }

std::string Generator::state() const {
  std::ostringstream os;
  os << engine_;
  return os.str();
}
void Generator::set_state(const std::string& s) {
  std::istringstream is(s);
  is >> engine_;
  WAFFLE_CHECK(!is.fail(), "Generator::set_state: not a saved generator state");
}

namespace {
template <class F>
Tensor draw(const Shape& shape, DType dtype, Device device, F&& f) {
  std::vector<double> v(shape_numel(shape));
  for (double& x : v) x = f();
  Tensor t = Tensor::from_vector(v, shape);
  return t.to(dtype).to(device);
}
}  // namespace

Tensor randn(const Shape& shape, Generator& g, DType dtype, Device device) {
  return draw(shape, dtype, device, [&] { return g.normal(); });
}
Tensor rand_uniform(const Shape& shape, double lo, double hi, Generator& g, DType dtype,
                    Device device) {
  return draw(shape, dtype, device, [&] { return g.uniform(lo, hi); });
}

}  // namespace waffle
