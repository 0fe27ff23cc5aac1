// A scan pre-processed on the GPU (model::DeviceScan, model/preprocess.h): three small
// readbacks (the non-finite check, the voxel count, the crop's count and box) and nothing else
// between the upload and the network.
#include <algorithm>

#include "engine/error.h"
#include "kernels/device.h"
#include "kernels/scan_prep.h"
#include "kernels/voxel.h"
#include "model/preprocess.h"

namespace waffle::model {

DeviceScan preprocess_scan_cuda(const float* points, int64_t n, const PreprocessConfig& cfg) {
  cfg.validate();
  WAFFLE_CHECK(n >= 1 && points, "preprocess: the scan has no points");
  WAFFLE_CHECK(n < (int64_t(1) << 31), "preprocess (CUDA): ", n, " points exceed the int32 index");
  WAFFLE_CHECK(int(cfg.projections.size()) <= kernels::kMaxProjections, "preprocess (CUDA): ",
               cfg.projections.size(), " projections; at most ", kernels::kMaxProjections);
#ifdef WAFFLE_WITH_CUDA
  namespace kc = kernels::cuda;
  const kernels::Stream st = kc::current_stream();
  LapClock clock;
  DeviceScan s;
  s.n_original = n;
  // The points as read; the pool frees them in stream order, after the kernels below that read them.
  const Tensor raw = Tensor::from_host(points, {n, 4}, DType::F32, Device::CUDA);
  const float* pts = raw.data<float>();
  check_finite_points(kc::first_nonfinite(pts, n, 4, st), n);
  // The voxel heads, as model::voxelize chooses them (every point when voxel_size is 0; the
  // host's general sort for a scan too wide for the GPU's packed keys).
  Tensor heads = Tensor::empty({n}, DType::I32, Device::CUDA);
  int64_t nv = cfg.voxel_size > 0 ? kc::voxelize(pts, n, 4, float(cfg.voxel_size), heads.data<int32_t>(), st) : -1;
  if (nv < 0) {
    const std::vector<int64_t> v = voxelize(points, n, 4, cfg.voxel_size);
    const std::vector<int32_t> v32(v.begin(), v.end());
    nv = int64_t(v32.size());
    kc::memcpy_h2d(heads.data<int32_t>(), v32.data(), v32.size() * sizeof(int32_t), st);
  }
  s.n_voxels = nv;
  s.times.voxels = clock.lap();

  Tensor kept = Tensor::empty({nv}, DType::I32, Device::CUDA);
  const kc::CropResult crop = kc::crop_heads(pts, 4, heads.data<int32_t>(), nv, crop_box(cfg.box_lo, cfg.box_hi),
                                             kept.data<int32_t>(), st);
  check_some_kept(crop.kept, cfg);
  const int64_t N = crop.kept;
  const int P = int(cfg.projections.size());
  std::vector<kernels::ProjectionRule> rules;
  for (const Projection& p : cfg.projections) rules.push_back(projection_rule(p, cfg.box_lo, cfg.box_hi));
  s.kept = kept.narrow(0, 0, N);
  s.xyz = Tensor::empty({N, 3}, DType::F32, Device::CUDA);
  s.features = Tensor::empty({1, 5, N}, DType::F32, Device::CUDA);
  s.cells = Tensor::empty({1, int64_t(P), N}, DType::I32, Device::CUDA);
  kc::kept_rows(pts, 4, s.kept.data<int32_t>(), N, rules.data(), P, s.xyz.data<float>(), s.features.data<float>(),
                s.cells.data<int32_t>(), st);
  s.queries = Tensor::empty({n, 3}, DType::F32, Device::CUDA);
  kc::rows_xyz(pts, n, 4, s.queries.data<float>(), st);
  std::copy(crop.box, crop.box + 6, s.box);
  s.times.crop_cells = clock.lap();
  return s;
#else
  throw Error("preprocess_scan_cuda: waffle was built without CUDA; use preprocess_scan");
#endif
}

}  // namespace waffle::model
