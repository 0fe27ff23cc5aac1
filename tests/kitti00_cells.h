// Scan 00/000000 pre-processed with cfg for the tests that need its real cells only (no kNN
// graph or up-sampling map).
#pragma once
#include <string>

#include "io/point_cloud.h"
#include "model/preprocess.h"

namespace waffle::test {

inline model::PreparedScan kitti00_cells(const model::PreprocessConfig& cfg) {
  const io::PointCloud c =
      io::read_kitti_bin(std::string(WAFFLE_SHARED_DATA) + "/semantickitti/sequences/00/velodyne/000000.bin");
  model::PreprocessOptions po;
  po.upsample = false;
  po.neighbors = false;
  return model::preprocess_scan(c.data.data(), c.size(), cfg, po);
}

}  // namespace waffle::test
