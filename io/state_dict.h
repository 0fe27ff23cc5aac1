// io's name for the engine's StateDict (engine/state_dict.h): named tensors in file order.
#pragma once
#include "engine/state_dict.h"

namespace waffle::io {
using waffle::find_tensor;
using waffle::StateDict;
}  // namespace waffle::io
