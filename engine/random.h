// Generator: the engine's explicit random source (no global RNG state), so a training run
// can save and restore it for an exact resume. Draws happen on the host.
#pragma once
#include <cstdint>
#include <random>
#include <string>

#include "engine/tensor.h"

namespace waffle {

class Generator {
 public:
  explicit Generator(uint64_t seed = 0) : engine_(seed) {}
  double uniform();                         // [0, 1)
  double uniform(double lo, double hi);     // [lo, hi)
  double normal();                          // N(0, 1)
  uint64_t next_u64() { return engine_(); }
  std::string state() const;                // serialized, for checkpoints
  void set_state(const std::string& s);

 private:
  std::mt19937_64 engine_;
};

// Host-drawn random tensors (then copied to `device`).
Tensor randn(const Shape& shape, Generator& g, DType dtype = DType::F32, Device device = Device::CPU);
Tensor rand_uniform(const Shape& shape, double lo, double hi, Generator& g,
                    DType dtype = DType::F32, Device device = Device::CPU);

}  // namespace waffle
