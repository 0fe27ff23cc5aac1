// Pre-processing benchmarks on scan 00/000000 (124,668 points -> 58,568 kept): voxelization +
// FOV crop, projection cells, up-sampling (nearest kept point for every original point, then
// the gather of predictions) and the whole pipeline. Reports points/s of the input scan.
//   ./waffle_bench --benchmark_filter='voxelize|cells|upsample|preprocess'
#include <benchmark/benchmark.h>

#include <cstdlib>
#include <string>
#include <vector>

#include "bench/bench_scan.h"
#include "bench/bench_util.h"
#include "io/point_cloud.h"
#include "kernels/device.h"
#include "model/preprocess.h"

namespace {

using waffle::model::PreprocessConfig;

const waffle::io::PointCloud& scan() { return waffle::bench::kitti_scan(); }
const waffle::model::PreparedScan& prepared() { return waffle::bench::kitti_prepared(); }

void BM_voxelize_crop_cpu(benchmark::State& state) {
  const auto& c = scan();
  const auto cfg = PreprocessConfig::semantickitti();
  std::vector<float> xyz;
  for (auto _ : state) {
    const auto vox = waffle::model::voxelize(c.data.data(), c.size(), 4, cfg.voxel_size);
    xyz.resize(3 * vox.size());
    for (size_t i = 0; i < vox.size(); ++i)
      for (int a = 0; a < 3; ++a) xyz[3 * i + size_t(a)] = c.data[size_t(4 * vox[i] + a)];
    auto in = waffle::model::crop_to_box(xyz.data(), int64_t(vox.size()), 3, cfg.box_lo, cfg.box_hi);
    benchmark::DoNotOptimize(in.data());
  }
  state.SetItemsProcessed(state.iterations() * c.size());
}
BENCHMARK(BM_voxelize_crop_cpu)->Unit(benchmark::kMillisecond);

// The voxel choice alone, on each device (CUDA: upload of the scan, sort, download of the kept
// indices, as the pipeline runs it).
void run_voxelize(benchmark::State& state, waffle::Device d) {
  const auto& c = scan();
  const double voxel = PreprocessConfig::semantickitti().voxel_size;
  size_t kept = 0;
  for (auto _ : state) {
    const auto heads = waffle::model::voxelize_on(c.data.data(), c.size(), 4, voxel, d);
    benchmark::DoNotOptimize(heads.data());
    kept = heads.size();
  }
  state.SetItemsProcessed(state.iterations() * c.size());
  // The floor traffic: the scan's points read once, the kept points' indices written.
  waffle::bench::report(state, double(c.size()) * 4 * sizeof(float) + double(kept) * sizeof(int64_t));
}
void BM_voxelize_cpu(benchmark::State& s) { run_voxelize(s, waffle::Device::CPU); }
void BM_voxelize_cuda(benchmark::State& s) {
  if (waffle::bench::skip_without_cuda(s)) return;
  run_voxelize(s, waffle::Device::CUDA);
}
BENCHMARK(BM_voxelize_cpu)->Unit(benchmark::kMillisecond)->UseRealTime();
BENCHMARK(BM_voxelize_cuda)->Unit(benchmark::kMillisecond)->UseRealTime();

void BM_projection_cells_cpu(benchmark::State& state) {
  const auto& s = prepared();
  const auto cfg = PreprocessConfig::semantickitti();
  for (auto _ : state) {
    auto cells = waffle::model::all_projection_cells(s.xyz.data(), s.size(), 3, cfg);
    benchmark::DoNotOptimize(cells.data());
  }
  state.SetItemsProcessed(state.iterations() * s.size());
  state.counters["projections"] = double(cfg.projections.size());
}
BENCHMARK(BM_projection_cells_cpu)->Unit(benchmark::kMillisecond);

void upsample(benchmark::State& state, waffle::Device dev) {
  const auto& c = scan();
  const auto& s = prepared();
  const std::vector<float> orig = c.xyz();
  std::vector<int32_t> pred(size_t(s.size()), 3);
  for (auto _ : state) {
    waffle::model::PreparedScan t;
    t.upsample = waffle::model::nearest_index(s.xyz.data(), s.size(), orig.data(), c.size(), dev);
    auto full = waffle::model::upsample_predictions(pred, t);
    benchmark::DoNotOptimize(full.data());
  }
  state.SetItemsProcessed(state.iterations() * c.size());
}

void BM_upsample_cpu(benchmark::State& state) { upsample(state, waffle::Device::CPU); }
BENCHMARK(BM_upsample_cpu)->Unit(benchmark::kMillisecond)->UseRealTime();

// Host arrays in and out (copies included); the kernel alone is BM_knn_nearest_cuda.
void BM_upsample_cuda(benchmark::State& state) {
  if (waffle::bench::skip_without_cuda(state)) return;
  upsample(state, waffle::Device::CUDA);
}
BENCHMARK(BM_upsample_cuda)->Unit(benchmark::kMillisecond)->UseRealTime();

void BM_preprocess_scan_cpu(benchmark::State& state) {
  const auto& c = scan();
  const auto cfg = PreprocessConfig::semantickitti();
  for (auto _ : state) {
    auto s = waffle::model::preprocess_scan(c.data.data(), c.size(), cfg);
    benchmark::DoNotOptimize(s.neighbors.data());
  }
  state.SetItemsProcessed(state.iterations() * c.size());
}
BENCHMARK(BM_preprocess_scan_cpu)->Unit(benchmark::kMillisecond)->UseRealTime();

// The whole pipeline with kNN and up-sampling on the GPU (host arrays in and out).
void BM_preprocess_scan_cuda(benchmark::State& state) {
  if (waffle::bench::skip_without_cuda(state)) return;
  const auto& c = scan();
  const auto cfg = PreprocessConfig::semantickitti();
  waffle::model::PreprocessOptions o;
  o.knn_device = waffle::Device::CUDA;
  for (auto _ : state) {
    auto s = waffle::model::preprocess_scan(c.data.data(), c.size(), cfg, o);
    benchmark::DoNotOptimize(s.neighbors.data());
  }
  state.SetItemsProcessed(state.iterations() * c.size());
}
BENCHMARK(BM_preprocess_scan_cuda)->Unit(benchmark::kMillisecond)->UseRealTime();

}  // namespace

// What the CUDA pipeline needs before its network (kept points, features and cells on the GPU,
// the original points' x, y, z for the up-sampling search; the graph not included), made on the
// host and uploaded (host:1, the way before session 11: voxel sort on the GPU, the rest here)
// or made on the GPU (host:0, model::preprocess_scan_cuda). Synchronized at the end.
void BM_prepare_for_network_cuda(benchmark::State& state) {
  if (waffle::bench::skip_without_cuda(state)) return;
  const auto& c = scan();
  const auto cfg = PreprocessConfig::semantickitti(true);
  using waffle::Device, waffle::Tensor;
  waffle::model::PreprocessOptions o;
  o.knn_device = Device::CUDA;
  o.upsample = o.neighbors = false;
  for (auto _ : state) {
    if (state.range(0)) {
      const auto s = waffle::model::preprocess_scan(c.data.data(), c.size(), cfg, o);
      const Tensor xyz = Tensor::from_vector(s.xyz, {s.size(), 3}, Device::CUDA);
      const Tensor q = Tensor::from_vector(waffle::model::scan_xyz(c.data.data(), c.size()), {c.size(), 3}, Device::CUDA);
      const Tensor f = Tensor::from_vector(s.features, {1, 5, s.size()}, Device::CUDA);
      const Tensor cells = Tensor::from_vector(s.cells, {1, int64_t(cfg.projections.size()), s.size()}, Device::CUDA);
      benchmark::DoNotOptimize(cells.data_ptr());
    } else {
      const auto d = waffle::model::preprocess_scan_cuda(c.data.data(), c.size(), cfg);
      benchmark::DoNotOptimize(d.cells.data_ptr());
    }
    waffle::kernels::cuda::synchronize(waffle::kernels::cuda::current_stream());
  }
  state.SetItemsProcessed(state.iterations() * c.size());
}
BENCHMARK(BM_prepare_for_network_cuda)->ArgName("host")->Arg(0)->Arg(1)->Unit(benchmark::kMillisecond)->UseRealTime();
