// kNN benchmarks at the model's real shape: scan 00/000000 after voxelization + crop
// (58,568 points), K = 16 + self, build + query; and the up-sampling query (every original
// point -> its nearest kept point). Reports points/s. CUDA runs are timed with events.
//   ./waffle_bench --benchmark_filter=knn
#include <benchmark/benchmark.h>

#include <algorithm>
#include <cstdlib>
#include <string>
#include <utility>
#include <vector>

#include "bench/bench_util.h"
#include "io/point_cloud.h"
#include "kernels/device.h"
#include "kernels/knn.h"
#include "model/preprocess.h"

namespace {

struct KnnData {
  std::vector<float> orig;  // [M, 3]
  std::vector<float> xyz;   // [N, 3] voxelized + cropped
};

const KnnData& knn_data() {
  static const KnnData d = [] {
    KnnData k;
    const char* env = std::getenv("WAFFLE_DATA");
    const std::string root = env ? env : WAFFLE_SHARED_DATA;
    const auto c =
        waffle::io::read_kitti_bin(root + "/semantickitti/sequences/00/velodyne/000000.bin");
    const auto cfg = waffle::model::PreprocessConfig::semantickitti();
    k.orig = c.xyz();
    const auto vox = waffle::model::voxelize(c.data.data(), c.size(), 4, cfg.voxel_size);
    std::vector<float> v;
    for (int64_t i : vox)
      for (int a = 0; a < 3; ++a) v.push_back(c.data[size_t(4 * i + a)]);
    for (int64_t i :
         waffle::model::crop_to_box(v.data(), int64_t(vox.size()), 3, cfg.box_lo, cfg.box_hi))
      for (int a = 0; a < 3; ++a) k.xyz.push_back(v[size_t(3 * i + a)]);
    return k;
  }();
  return d;
}

waffle::kernels::KnnParams graph_params(int64_t n) {
  waffle::kernels::KnnParams p;
  p.n_points = p.n_queries = n;
  p.k = 16;
  p.exclude_self = p.self_first = p.neighbour_major = true;
  return p;
}

// The floor traffic (bench_util.h's report): the points read once, the neighbour lists written.
void report_graph(benchmark::State& state, int64_t n) {
  waffle::bench::report(state, double(n) * (3 + waffle::kernels::knn_columns(graph_params(n))) * 4);
}
void report_nearest(benchmark::State& state, int64_t n, int64_t m) {
  waffle::bench::report(state, double(3 * n + 3 * m + m) * 4);
}

void BM_knn_cpu(benchmark::State& state) {
  const KnnData& d = knn_data();
  const int64_t n = int64_t(d.xyz.size() / 3);
  const auto p = graph_params(n);
  std::vector<int32_t> idx(size_t(17 * n));
  for (auto _ : state) {
    waffle::kernels::cpu::knn(d.xyz.data(), d.xyz.data(), p, idx.data(), nullptr);
    benchmark::DoNotOptimize(idx.data());
  }
  state.SetItemsProcessed(state.iterations() * n);
  state.counters["points"] = double(n);
  report_graph(state, n);
}
BENCHMARK(BM_knn_cpu)->Unit(benchmark::kMillisecond)->UseRealTime();  // OpenMP: wall time

void BM_knn_grid_cpu(benchmark::State& state) {
  const KnnData& d = knn_data();
  const int64_t n = int64_t(d.xyz.size() / 3);
  const auto p = graph_params(n);
  std::vector<int32_t> idx(size_t(17 * n));
  for (auto _ : state) {
    waffle::kernels::cpu::knn_grid(d.xyz.data(), d.xyz.data(), p, idx.data(), nullptr);
    benchmark::DoNotOptimize(idx.data());
  }
  state.SetItemsProcessed(state.iterations() * n);
  report_graph(state, n);
}
BENCHMARK(BM_knn_grid_cpu)->Unit(benchmark::kMillisecond)->UseRealTime();

void BM_knn_nearest_cpu(benchmark::State& state) {
  const KnnData& d = knn_data();
  const int64_t n = int64_t(d.xyz.size() / 3), m = int64_t(d.orig.size() / 3);
  std::vector<int32_t> idx(static_cast<size_t>(m));
  for (auto _ : state) {
    waffle::kernels::cpu::nearest(d.xyz.data(), n, d.orig.data(), m, idx.data(), nullptr);
    benchmark::DoNotOptimize(idx.data());
  }
  state.SetItemsProcessed(state.iterations() * m);
  report_nearest(state, n, m);
}
BENCHMARK(BM_knn_nearest_cpu)->Unit(benchmark::kMillisecond)->UseRealTime();

#ifdef WAFFLE_WITH_CUDA
namespace kc = waffle::kernels::cuda;

// Device copies of the benchmark data, made once.
struct DeviceData {
  float* xyz = nullptr;
  float* orig = nullptr;
  int32_t* idx = nullptr;
  int64_t n = 0, m = 0;
};
const DeviceData& device_data() {
  static const DeviceData dd = [] {
    const KnnData& d = knn_data();
    DeviceData r;
    r.n = int64_t(d.xyz.size() / 3);
    r.m = int64_t(d.orig.size() / 3);
    const auto s = kc::current_stream();
    r.xyz = static_cast<float*>(kc::malloc_async(d.xyz.size() * 4, s));
    r.orig = static_cast<float*>(kc::malloc_async(d.orig.size() * 4, s));
    r.idx = static_cast<int32_t*>(kc::malloc_async(size_t(17 * std::max(r.n, r.m)) * 4, s));
    kc::memcpy_h2d(r.xyz, d.xyz.data(), d.xyz.size() * 4, s);
    kc::memcpy_h2d(r.orig, d.orig.data(), d.orig.size() * 4, s);
    return r;
  }();
  return dd;
}

#endif

#ifdef WAFFLE_WITH_CUDA
// The search's shape from the benchmark's arguments (lanes, points a cell x 100), put back after.
struct ScopedTuning {
  kc::KnnTuning before;
  explicit ScopedTuning(const benchmark::State& state)
      : before(kc::set_knn_tuning({int(state.range(0)), double(state.range(1)) / 100})) {}
  ~ScopedTuning() { kc::set_knn_tuning(before); }
};
#endif
// lanes x points a cell (x 100): the default (8, 4) first, then the session 16 form's shape
// (1, 0.25), then neighbours of the default (session 17 swept 1-16 lanes x 4-32 points).
void knn_tuning_args(benchmark::internal::Benchmark* b) {
  b->ArgNames({"lanes", "cell_points_x100"});
  for (auto [lanes, cell] : {std::pair{8, 400}, {1, 25}, {8, 25}, {4, 400}, {16, 400}, {8, 200}, {8, 800}})
    b->Args({lanes, cell});
}

void BM_knn_cuda(benchmark::State& state) {
  if (waffle::bench::skip_without_cuda(state)) return;
#ifdef WAFFLE_WITH_CUDA
  const ScopedTuning tuning(state);
  const DeviceData& d = device_data();
  const auto p = graph_params(d.n);
  auto run = [&] { kc::knn(d.xyz, d.xyz, p, d.idx, nullptr, kc::current_stream()); };
  run();  // warm-up: memory pool, module load
  for (auto _ : state) waffle::bench::cuda_time(state, run);
  state.SetItemsProcessed(state.iterations() * d.n);
  report_graph(state, d.n);
#endif
}
BENCHMARK(BM_knn_cuda)->Apply(knn_tuning_args)->UseManualTime()->Unit(benchmark::kMillisecond);

void BM_knn_nearest_cuda(benchmark::State& state) {
  if (waffle::bench::skip_without_cuda(state)) return;
#ifdef WAFFLE_WITH_CUDA
  const ScopedTuning tuning(state);
  const DeviceData& d = device_data();
  auto run = [&] { kc::nearest(d.xyz, d.n, d.orig, d.m, d.idx, nullptr, kc::current_stream()); };
  run();
  for (auto _ : state) waffle::bench::cuda_time(state, run);
  state.SetItemsProcessed(state.iterations() * d.m);
  report_nearest(state, d.n, d.m);
#endif
}
BENCHMARK(BM_knn_nearest_cuda)->Apply(knn_tuning_args)->UseManualTime()->Unit(benchmark::kMillisecond);

}  // namespace
