// Where a forward's time goes, block by block (milliseconds; on CUDA each block is closed by a
// stream synchronization, so asking for these costs a little time). Filled by
// Segmenter::forward and Pipeline::segment when asked (SegmentOptions::profile). Also the
// pre-processing stages of a scan (PreprocessTimes, filled by preprocess_scan).
#pragma once
#include <chrono>
#include <cstddef>
#include <utility>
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

namespace model {
// Milliseconds since the last lap (or since construction).
struct LapClock {
  std::chrono::steady_clock::time_point t = std::chrono::steady_clock::now();
  double lap() {
    const auto now = std::chrono::steady_clock::now();
    return std::chrono::duration<double, std::milli>(now - std::exchange(t, now)).count();
  }
};

// Where a scan's pre-processing time goes (milliseconds, wall clock on the host; the GPU
// stages include their transfers).
struct PreprocessTimes {
  double voxels = 0;     // the NaN check, the voxel choice, the kept points' rows and features
  double crop_cells = 0; // the field-of-view (and training) crop and every projection's cells
  double knn = 0;        // the neighbour graph (CUDA pipeline: queuing it, to run beside the cells,
                         // and the up-sampling search, to run beside the network)
  double upsample = 0;   // the nearest kept point of every original point (CUDA: the wait for it after the network, beside which it runs)
  PreprocessTimes& operator+=(const PreprocessTimes& o) {
    voxels += o.voxels, crop_cells += o.crop_cells, knn += o.knn, upsample += o.upsample;
    return *this;
  }
};
}  // namespace model

}  // namespace waffle
