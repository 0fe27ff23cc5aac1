// Small helpers shared by test files.
#pragma once
#include <gtest/gtest.h>

#include <cmath>
#include <functional>
#include <string>
#include <vector>

#include "engine/error.h"
#include "engine/random.h"
#include "engine/tensor.h"

namespace waffle::test {

// The message of the waffle::Error that fn throws; a test failure if it throws nothing.
inline std::string error_of(const std::function<void()>& fn) {
  try {
    fn();
  } catch (const Error& e) {
    return e.what();
  }
  ADD_FAILURE() << "expected a waffle::Error";
  return "";
}

// A file of tests/fixtures/pth (the torch.save fixtures).
inline std::string pth_fixture(const std::string& name) {
  return std::string(WAFFLE_SOURCE_DIR) + "/tests/fixtures/pth/" + name;
}

// |t| elementwise, as a contiguous CPU f64 tensor (the absolute sums of rounding-error bounds).
inline Tensor abs_f64(const Tensor& t) {
  Tensor a = t.contiguous().to(Device::CPU).to(DType::F64), r = Tensor::empty(a.shape(), DType::F64);
  const double* p = a.data<double>();
  double* q = r.data<double>();
  for (int64_t i = 0; i < a.numel(); ++i) q[i] = std::fabs(p[i]);
  return r;
}

// A CPU f32 tensor of standard normal values from its own seed.
inline Tensor randn_cpu(const Shape& s, uint64_t seed) {
  Generator g(seed);
  return randn(s, g, DType::F32, Device::CPU);
}

// A CPU i32 index tensor of values in [0, range) from its own seed.
inline Tensor random_index(const Shape& s, int64_t range, uint64_t seed) {
  Generator g(seed);
  int64_t n = 1;
  for (auto d : s) n *= d;
  std::vector<int32_t> v(n);
  for (auto& i : v) i = static_cast<int32_t>(g.next_u64() % range);
  return Tensor::from_vector(v, s);
}

// Every whole scan of the shared data that read_point_cloud reads (the *_tiny folders hold
// excerpts of 40-50 points; squeezeseg_kitti_raw's .npy is a range image, not a point list).
inline std::vector<std::string> real_scans() {
  std::vector<std::string> v;
  for (const char* f : {"000000", "000001", "000002", "000003", "000004", "000005"})
    v.push_back(std::string("semantickitti/sequences/00/velodyne/") + f + ".bin");
  v.push_back("semantickitti/sequences/07/velodyne/000964.bin");
  for (int i = 0; i < 10; ++i) v.push_back("nuscenes_lidarseg/data/data" + std::to_string(i) + "/points.bin");
  v.push_back("nuscenes_mmdet3d_demo/samples/LIDAR_TOP/n015-2018-07-24-11-22-45+0800__LIDAR_TOP__1532402927647951.pcd.bin");
  for (const char* f : {"velodyne/000000.bin", "velodyne/000001.bin", "velodyne/000002.bin", "velodyne_reduced/000008.bin"})
    v.push_back(std::string("kitti_object/training/") + f);
  v.push_back("rellis3d/example/000104.bin");
  v.push_back("semantickitti_open3d_npy/kitti_01_points_000000.npy");
  return v;
}

}  // namespace waffle::test
