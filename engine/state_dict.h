// StateDict: named tensors in a fixed order (a file's order, or a model's registration order,
// which is PyTorch's), the unit that checkpoint readers return, weight writers take and
// modules load.
#pragma once
#include <string>
#include <utility>
#include <vector>

#include "engine/tensor.h"

namespace waffle {

using StateDict = std::vector<std::pair<std::string, Tensor>>;

inline const Tensor* find_tensor(const StateDict& sd, const std::string& name) {
  for (const auto& [n, t] : sd)
    if (n == name) return &t;
  return nullptr;
}

}  // namespace waffle
