// Where a forward's time goes, block by block (milliseconds; on CUDA each block is closed by a
// stream synchronization, so asking for these costs a little time). Filled by
// Segmenter::forward and Pipeline::segment when asked (SegmentOptions::profile).
#pragma once
#include <vector>

namespace waffle {

struct BlockTimes {
  double prepare = 0;               // input checks, cell weights, scatter plans, neighbour index
  double embedding = 0;             // the point branch, the neighbourhood branch, the final conv
  std::vector<double> spatial_mix;  // summed over the layers of each projection, config order
  double channel_mix = 0;           // summed over every layer
  double head = 0;                  // the local-feature skip and the classifier
};

}  // namespace waffle
