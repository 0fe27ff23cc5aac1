// Where a forward's time goes, block by block (milliseconds; on CUDA each block is closed by a
// stream synchronization, so asking for these costs a little time). Filled by
// Segmenter::forward and Pipeline::segment when asked (SegmentOptions::profile).
#pragma once
#include <cstddef>
#include <vector>

namespace waffle {

struct BlockTimes {
  explicit BlockTimes(size_t projections = 0) : spatial_mix(projections, 0.0) {}
  // Adds another forward's times (e.g. to average over scans); the projection counts must match.
  BlockTimes& operator+=(const BlockTimes& o) {
    prepare += o.prepare;
    embedding += o.embedding;
    for (size_t i = 0; i < spatial_mix.size() && i < o.spatial_mix.size(); ++i) spatial_mix[i] += o.spatial_mix[i];
    channel_mix += o.channel_mix;
    head += o.head;
    return *this;
  }

  double prepare = 0;               // input checks, cell weights, scatter plans, neighbour index
  double embedding = 0;             // the point branch, the neighbourhood branch, the final conv
  std::vector<double> spatial_mix;  // summed over the layers of each projection, config order
  double channel_mix = 0;           // summed over every layer
  double head = 0;                  // the local-feature skip and the classifier
};

}  // namespace waffle
