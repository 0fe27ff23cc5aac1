// StateDict: named tensors in a fixed order (the order of the file they came from), the unit
// the checkpoint and weight readers return and the weight writer takes.
#pragma once
#include <string>
#include <utility>
#include <vector>

#include "engine/tensor.h"

namespace waffle::io {

using StateDict = std::vector<std::pair<std::string, Tensor>>;

inline const Tensor* find_tensor(const StateDict& sd, const std::string& name) {
  for (const auto& [n, t] : sd)
    if (n == name) return &t;
  return nullptr;
}

}  // namespace waffle::io
