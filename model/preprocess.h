// Pre-processing of one scan (SPEC section 2), bit-exact with tools/reference/preprocess_ref.py
// (rules in notes/preprocess_numerics.md), then batching (SPEC 2.7) and up-sampling (2.6).
// Shapes: points [N, 4] rows (x, y, z, intensity) or xyz [N, 3] rows with a row stride;
// features [5, N] channel-major (intensity, x, y, z, radius); cells [P, N] (one row per
// projection, config order); neighbours [K + 1, N] int32 with row 0 = the point itself;
// batches [B, 5, Nmax], [B, P, Nmax], [B, Nmax], [B, K + 1, Nmax].
// The core works on std::vector; model/preprocess_tensor.cpp turns results into Tensors.
#pragma once
#include <array>
#include <cstdint>
#include <string>
#include <vector>

#include "engine/dtype.h"
#include "engine/tensor.h"
#include "kernels/common.h"
#include "kernels/scan_prep.h"
#include "model/block_times.h"

namespace waffle {
class Generator;
}

namespace waffle::model {

// Clouds of at least this many points run the per-point loops of pre-processing on OpenMP
// threads (each point independent, so the results do not depend on the thread count).
inline constexpr int64_t kParallelPoints = 16384;

enum class ProjectionKind : uint8_t { Plane, Range };

// One projection of the backbone. grid0 x grid1 is the 2-D grid the spatial-mix layer sees.
// Plane: cells of the plane orthogonal to `axis` (0 x, 1 y, 2 z; the config's dim_proj):
//   along z -> (x, y), along y -> (x, z), along x -> (y, z).
// Range: cells of an height x width range image with the given vertical field of view, which
//   may differ from the grid (the released code: 32 x 1024, +10 / -30 deg, grid 64 x 1024).
struct Projection {
  ProjectionKind kind = ProjectionKind::Plane;
  int axis = 2;
  int grid0 = 250, grid1 = 250;
  int height = 32, width = 1024;
  double fov_up_deg = 10.0, fov_down_deg = -30.0;

  static Projection plane(int axis, int grid0, int grid1);
  static Projection range(int grid0, int grid1, int height = 32, int width = 1024,
                          double fov_up_deg = 10.0, double fov_down_deg = -30.0);
  int64_t cells() const { return int64_t(grid0) * grid1; }
  std::string describe() const;  // "plane along z 250x250", "range 32x1024 (+10/-30 deg) on 64x1024"
};

struct PreprocessConfig {
  double voxel_size = 0.1;
  std::array<double, 3> box_lo{-50, -50, -3}, box_hi{50, 50, 2};  // FOV crop and plane extent
  std::vector<Projection> projections;
  int k = 16;  // neighbours besides the point itself

  // WaffleAndRange on SemanticKITTI: along z 250x250, y 250x12, x 250x12, range (64x1024 grid,
  // 32x1024 image, +10/-30 deg). with_range = false gives the WaffleIron three planes.
  static PreprocessConfig semantickitti(bool with_range = true);
  // The authors' nuScenes config: box +-50 x +-50 x +-5, 166x166, 166x16, 166x16 (+ range).
  static PreprocessConfig nuscenes(bool with_range = true);
  void validate() const;  // throws waffle::Error on an inconsistent config
};

// --- stages (usable one by one, e.g. by training with augmentations in between) ---

// points [N, 4] -> features [5, N]: intensity, x, y, z, radius = sqrtf((x*x + y*y) + z*z).
std::vector<float> point_features(const float* points, int64_t n);

// Voxel down-sampling of xyz rows (row stride `stride` floats): original indices of the first
// point of every occupied voxel, voxels in lexicographic (qx, qy, qz) order.
std::vector<int64_t> voxelize(const float* xyz, int64_t n, int64_t stride, double voxel_size);
// The same on `device`: CUDA sorts on the GPU (kernels/voxel.h), with the host's result, and
// takes the host path for a scan over 2^21 voxels wide.
std::vector<int64_t> voxelize_on(const float* xyz, int64_t n, int64_t stride, double voxel_size, Device device);
// Training: points are randomly permuted first, so the kept point of a voxel is random.
std::vector<int64_t> voxelize_random(const float* xyz, int64_t n, int64_t stride,
                                     double voxel_size, uint64_t seed);
std::vector<int64_t> voxelize_random(const float* xyz, int64_t n, int64_t stride,
                                     double voxel_size, Generator& gen);

// Positions (0..n-1) of the points strictly inside (lo + 1e-4, hi - 1e-4) on every axis.
std::vector<int64_t> crop_to_box(const float* xyz, int64_t n, int64_t stride,
                                 const std::array<double, 3>& lo, const std::array<double, 3>& hi);

// The crop box's bounds with the 1e-4 margin applied (crop_to_box's test, and the GPU's).
kernels::CropBox crop_box(const std::array<double, 3>& lo, const std::array<double, 3>& hi);

// A projection's cell rule with its constants (plane cell sizes, the range image's field of view).
kernels::ProjectionRule projection_rule(const Projection& proj, const std::array<double, 3>& lo,
                                        const std::array<double, 3>& hi);

// Cell index of every point for one projection -> out [n].
void projection_cells(const float* xyz, int64_t n, int64_t stride, const Projection& proj,
                      const std::array<double, 3>& lo, const std::array<double, 3>& hi,
                      int32_t* out);
// All projections of the config -> [P, n].
std::vector<int32_t> all_projection_cells(const float* xyz, int64_t n, int64_t stride,
                                          const PreprocessConfig& cfg);

// Neighbour lists [k + 1, n] of xyz [n, 3]: row 0 = self, rows 1..k the k nearest others
// (ascending). A cloud of n <= k points repeats the point itself in the missing rows.
std::vector<int32_t> knn_graph(const float* xyz, int64_t n, int k, Device device = Device::CPU);

// x, y, z of each point of a scan [n, 4] (x, y, z, intensity) -> [n, 3].
std::vector<float> scan_xyz(const float* points, int64_t n);
// For every query point [m, 3], the index of its nearest point of xyz [n, 3] -> [m].
std::vector<int32_t> nearest_index(const float* xyz, int64_t n, const float* queries, int64_t m,
                                   Device device = Device::CPU);
// Sum over queries of the float64 Euclidean distance to xyz[index[i]].
double nearest_distance_sum(const float* xyz, const float* queries, int64_t m,
                            const std::vector<int32_t>& index);

// Training crop (SPEC 5): positions (0..n-1) of the max_points points nearest (squared xyz
// distance in float32, ties by position) to a random point, nearest first; all points, in
// order, when n <= max_points. center (if given) receives the chosen point (-1 when none).
std::vector<int64_t> training_crop(const float* xyz, int64_t n, int64_t stride,
                                   int64_t max_points, uint64_t seed, int64_t* center = nullptr);
std::vector<int64_t> training_crop(const float* xyz, int64_t n, int64_t stride,
                                   int64_t max_points, Generator& gen, int64_t* center = nullptr);

// --- a whole scan ---

struct PreparedScan {
  int64_t n_original = 0;
  int64_t n_voxels = 0;            // occupied voxels before the FOV crop
  int k = 16;
  int projections = 0;
  std::vector<int64_t> kept;       // [N] original index of each kept point
  std::vector<float> xyz;          // [N, 3]
  std::vector<float> features;     // [5, N]
  std::vector<int32_t> cells;      // [P, N]
  std::vector<int32_t> neighbors;  // [K + 1, N]
  std::vector<int32_t> upsample;   // [n_original] -> kept point (empty unless asked)
  PreprocessTimes times;
  int64_t size() const { return int64_t(kept.size()); }
};

struct PreprocessOptions {
  bool upsample = true;         // compute PreparedScan::upsample (evaluation, inference)
  bool random_voxel = false;    // training: permute before voxelization, with `seed`
  uint64_t seed = 0;
  int64_t max_points = 0;       // > 0: training crop to this many points after the FOV crop
  Device knn_device = Device::CPU;  // where the kNN, the up-sampling search and the voxel sort run
  bool neighbors = true;        // false: leave PreparedScan::neighbors empty (the caller builds the
                                // graph itself, e.g. on the GPU with knn_graph_tensor)
};

// points [n, 4] -> features, voxelization, crop, (training crop), cells, kNN, up-sampling map.
PreparedScan preprocess_scan(const float* points, int64_t n, const PreprocessConfig& cfg,
                             const PreprocessOptions& opt = {});
// The stages after voxelization, for callers that augment the voxelized points themselves:
// xyz [N, 3] and features [5, N] of the voxelized points, their original indices -> crop,
// cells, kNN (no up-sampling map; n_original is left 0).
PreparedScan prepare_voxelized(std::vector<float> xyz, std::vector<float> features,
                               std::vector<int64_t> original_index, const PreprocessConfig& cfg,
                               Device knn_device = Device::CPU, bool neighbors = true);

// Every original point takes the prediction of its nearest kept point: pred [N] -> [n_original],
// through the up-sampling map (PreparedScan::upsample, or AsyncNearest's on the GPU).
template <class T>
std::vector<T> upsample_predictions(const std::vector<T>& pred, const std::vector<int32_t>& upsample) {
  std::vector<T> out(upsample.size());
  for (size_t i = 0; i < out.size(); ++i) out[i] = pred[size_t(upsample[i])];
  return out;
}
template <class T>
std::vector<T> upsample_predictions(const std::vector<T>& pred, const PreparedScan& scan) {
  return upsample_predictions(pred, scan.upsample);
}

// --- batching (SPEC 2.7) ---

struct Batch {
  int64_t batch = 0, n_max = 0;
  int projections = 0, k = 16;
  std::vector<float> features;     // [B, 5, Nmax], 0 for padding
  std::vector<int32_t> cells;      // [B, P, Nmax], 0 for padding
  std::vector<float> occupied;     // [B, Nmax], 1 real point / 0 padding
  std::vector<int32_t> neighbors;  // [B, K + 1, Nmax], Nmax - 1 for padding
  std::vector<int64_t> sizes;      // [B] real points per cloud
};
// Pads every scan to the largest N (or to n_pad when larger than it).
Batch collate(const std::vector<const PreparedScan*>& scans, int64_t n_pad = 0);

struct BatchTensors {
  Tensor features;   // f32 [B, 5, Nmax]
  Tensor cells;      // i32 [B, P, Nmax]
  Tensor occupied;   // f32 [B, Nmax]
  Tensor neighbors;  // i32 [B, K + 1, Nmax]
};
BatchTensors batch_to_tensors(const Batch& b, Device device = Device::CPU);
// kNN graph of xyz (f32 [N, 3], CPU or CUDA) on its device -> i32 [K + 1, N] on that device.
// bounds: xyz's bounding box on the host (kernels::points_bounds), or null (see KnnParams::bounds).
Tensor knn_graph_tensor(const Tensor& xyz, int k, const float* bounds = nullptr);

// A scan pre-processed on the GPU (inference): the points go up once, as read; the non-finite
// check, voxel choice, crop, rows, features and cells are computed there, and only the counts
// and the kept points' box come back. The same scan as preprocess_scan's (kernels/scan_prep.h
// says where a range cell may differ), without the neighbours and the up-sampling map, which
// the caller queues on the GPU (knn_graph_tensor, AsyncNearest).
struct DeviceScan {
  int64_t n_original = 0, n_voxels = 0;
  Tensor kept;      // i32 [N]: the original index of each kept point
  Tensor xyz;       // f32 [N, 3]
  Tensor queries;   // f32 [n, 3]: every point's x, y, z (the up-sampling search's queries)
  Tensor features;  // f32 [1, 5, N]
  Tensor cells;     // i32 [1, P, N]
  float box[6];     // xyz's bounds, on the host (KnnParams::bounds)
  PreprocessTimes times;  // voxels: upload, check, voxel choice; crop_cells: crop, rows and cells
  int64_t size() const { return xyz.defined() ? xyz.size(0) : 0; }
};
DeviceScan preprocess_scan_cuda(const float* points, int64_t n, const PreprocessConfig& cfg);

// The errors both pre-processings give: a non-finite point (bad < n), no point in the crop box.
void check_finite_points(int64_t bad, int64_t n);
void check_some_kept(int64_t kept, const PreprocessConfig& cfg);

// The up-sampling map (PreparedScan::upsample: the nearest kept point of every original point)
// searched on the GPU on a stream of its own, so that it runs beside the network on the
// thread's stream: the constructor queues it after the thread's stream's work so far and returns
// without waiting for the GPU; wait() gives the map.
// kept_xyz: CUDA f32 [N, 3]; queries: the original points' x, y, z, CUDA f32 [n, 3] (uploaded
// before the thread's stream is given long work: an upload syncs the stream); kept_bounds:
// kept_xyz's bounding box on the host, or null (then the constructor waits for the thread's
// stream: see KnnParams::bounds).
class AsyncNearest {
 public:
  AsyncNearest(const Tensor& kept_xyz, const Tensor& queries, const float* kept_bounds = nullptr);
  ~AsyncNearest();
  AsyncNearest(const AsyncNearest&) = delete;
  AsyncNearest& operator=(const AsyncNearest&) = delete;
  std::vector<int32_t> wait();

 private:
  kernels::Stream stream_ = nullptr;
  Tensor kept_, queries_, idx_;  // alive until the search is done
  bool done_ = false;
};

}  // namespace waffle::model
