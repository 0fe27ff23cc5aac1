// Activation recomputation ("gradient checkpointing"): a block's forward runs without recording
// its graph, so none of its intermediates are kept; only its inputs are saved. Its backward runs
// the block again with grad on and back-propagates through that copy. Training then holds one
// tensor per block instead of every intermediate (for WaffleIron's spatial mix: four grids), at
// the cost of a second forward of each block.
//
// The block must compute the same values both times: the engine's ops are deterministic, and
// random draws are replayed by the caller (it hands the block the same generator state twice).
// Parameters the block reads get their gradients accumulated as if the graph had been recorded.
// While a block is recomputed, recomputing() is true: layers with side effects in training
// (BatchNorm's running statistics) skip them, so they happen once per step, as without recompute.
#pragma once
#include <functional>
#include <vector>

#include "engine/tensor.h"

namespace waffle {

using BlockFn = std::function<Tensor(const std::vector<Tensor>& inputs)>;

// f(inputs) with recomputation in backward. Without grad mode it is just f(inputs).
Tensor checkpoint(const char* name, BlockFn f, const std::vector<Tensor>& inputs);

// True inside the second (recomputing) run of a checkpointed block.
bool recomputing();

}  // namespace waffle
