// Scan 00/000000 of SemanticKITTI (124,668 points -> 58,568 kept), read and pre-processed once
// per process for the benchmarks that need real data ($WAFFLE_DATA or the shared data folder).
#pragma once
#include <cstdlib>
#include <string>

#include "io/point_cloud.h"
#include "model/preprocess.h"

namespace waffle::bench {

inline const io::PointCloud& kitti_scan() {
  static const io::PointCloud c = [] {
    const char* env = std::getenv("WAFFLE_DATA");
    const std::string root = env ? env : WAFFLE_SHARED_DATA;
    return io::read_kitti_bin(root + "/semantickitti/sequences/00/velodyne/000000.bin");
  }();
  return c;
}

inline const model::PreparedScan& kitti_prepared() {
  static const model::PreparedScan s = model::preprocess_scan(kitti_scan().data.data(), kitti_scan().size(),
                                                              model::PreprocessConfig::semantickitti());
  return s;
}

}  // namespace waffle::bench
