// gather, scatter_add, their ScatterPlan, max_k and argmax_channels at the model's shapes
// (F = 256 channels, N points, K = 16). Cell indices come from the real scan semantickitti 00/000000 (voxel 0.1 m,
// crop, the XY 250 x 250 plane and the released code's 32 x 1024 range image inside a 64 x 1024
// grid), so the per-cell point counts are those of a real scan; found through $WAFFLE_DATA or
// shared/data relative to the working directory, else uniform random cells (the label says
// which). Neighbour indices are uniform random: no locality, an upper bound on gather cost.
// Bytes are those each kernel must move at least (every gathered element read once).
#include <algorithm>
#include <cmath>
#include <cstdlib>
#include <fstream>
#include <map>
#include <tuple>

#include "bench/bench_util.h"
#include "engine/autograd.h"
#include "engine/ops.h"

namespace waffle::bench {
namespace {

constexpr int64_t kF = 256, kK = 16, kXYCells = 250 * 250, kRangeCells = 64 * 1024,
                  kXZCells = 250 * 12;

struct ScanCells {
  int64_t N = 58568;
  std::vector<int32_t> xy, range, xz;  // xz: a 250 x 12 plane (long segments)
  std::string label;
};

std::string find_scan() {
  const char* env = std::getenv("WAFFLE_DATA");
  std::vector<std::string> roots = {env && *env ? env : "", "shared/data", "../shared/data", "/work/shared/data"};
  for (const auto& r : roots) {
    if (r.empty()) continue;
    std::string p = r + "/semantickitti/sequences/00/velodyne/000000.bin";
    if (std::ifstream(p).good()) return p;
  }
  return "";
}

// SPEC section 2 (steps 2-4), enough to get the real distribution of points over cells.
ScanCells load_cells() {
  ScanCells s;
  const std::string path = find_scan();
  std::ifstream f(path, std::ios::binary);
  std::vector<float> raw;
  if (f) {
    f.seekg(0, std::ios::end);
    raw.resize(static_cast<size_t>(f.tellg()) / sizeof(float));
    f.seekg(0);
    f.read(reinterpret_cast<char*>(raw.data()), raw.size() * sizeof(float));
  }
  const int64_t n_raw = static_cast<int64_t>(raw.size() / 4);
  if (n_raw == 0) {
    Generator g(5);
    for (int64_t n = 0; n < s.N; ++n) {
      s.xy.push_back(static_cast<int32_t>(g.next_u64() % kXYCells));
      s.range.push_back(static_cast<int32_t>(g.next_u64() % (32 * 1024)));
      s.xz.push_back(static_cast<int32_t>(g.next_u64() % kXZCells));
    }
    s.label = "random cells (scan 00/000000 not found; set WAFFLE_DATA)";
    return s;
  }
  float mn[3] = {INFINITY, INFINITY, INFINITY};
  for (int64_t i = 0; i < n_raw; ++i)
    for (int a = 0; a < 3; ++a) mn[a] = std::min(mn[a], raw[4 * i + a]);
  std::map<std::tuple<int64_t, int64_t, int64_t>, int64_t> first;  // sorted by voxel, as np.unique
  for (int64_t i = 0; i < n_raw; ++i) {
    int64_t q[3];
    for (int a = 0; a < 3; ++a) q[a] = static_cast<int64_t>((raw[4 * i + a] - mn[a]) / 0.1f);
    first.emplace(std::make_tuple(q[0], q[1], q[2]), i);
  }
  const double lo[3] = {-50, -50, -3}, hi[3] = {50, 50, 2};
  const float pi = float(M_PI), up = float(10 * M_PI / 180), down = float(-30 * M_PI / 180);
  for (const auto& kv : first) {
    const float* p = &raw[4 * kv.second];
    bool inside = true;
    for (int a = 0; a < 3; ++a) inside = inside && p[a] > lo[a] + 1e-4 && p[a] < hi[a] - 1e-4;
    if (!inside) continue;
    auto q = [](double v, double l, double r, int64_t g) {
      return std::clamp<int64_t>(static_cast<int64_t>((v - l) / r), 0, g - 1);
    };
    s.xy.push_back(static_cast<int32_t>(q(p[0], -50, 0.4, 250) * 250 + q(p[1], -50, 0.4, 250)));
    s.xz.push_back(static_cast<int32_t>(q(p[0], -50, 0.4, 250) * 12 + q(p[2], -3, 5.0 / 12, 12)));
    const float depth = std::sqrt((p[0] * p[0] + p[1] * p[1]) + p[2] * p[2]);
    const float yaw = -std::atan2(p[1], p[0]), pitch = depth > 0 ? std::asin(p[2] / depth) : 0.f;
    const float fov = std::fabs(up) + std::fabs(down);
    const int u = std::clamp(int(std::floor(0.5f * (yaw / pi + 1.f) * 1024)), 0, 1023);
    const int v = std::clamp(int(std::floor((1.f - (pitch + std::fabs(down)) / fov) * 32)), 0, 31);
    s.range.push_back(v * 1024 + u);
  }
  s.N = static_cast<int64_t>(s.xy.size());
  s.label = "scan 00/000000, N=" + std::to_string(s.N);
  return s;
}

const ScanCells& cells() {
  static ScanCells s = load_cells();
  return s;
}

// weight = occupied / (points in the cell + 1e-6), as the model computes it.
Tensor cell_weight(const std::vector<int32_t>& idx, int64_t ncells, Device d) {
  std::vector<int64_t> count(ncells, 0);
  for (int32_t c : idx) ++count[c];
  std::vector<float> w(idx.size());
  for (size_t i = 0; i < idx.size(); ++i) w[i] = float(1.0 / (count[idx[i]] + 1e-6));
  return Tensor::from_vector(w, {1, static_cast<int64_t>(idx.size())}, d);
}

Tensor as_index(const std::vector<int32_t>& v, Device d) {
  return Tensor::from_vector(v, {1, static_cast<int64_t>(v.size())}, d);
}

Tensor random_index(int64_t n, int64_t range, Device d) {
  Generator g(9);
  std::vector<int32_t> v(n);
  for (auto& x : v) x = static_cast<int32_t>(g.next_u64() % range);
  return as_index(v, d);
}

// Times fn per iteration: CUDA events on the GPU, wall time on the CPU (setup excluded).
void timed(benchmark::State& state, Device dev, const std::function<void()>& setup,
           const std::function<void()>& fn) {
  for (auto _ : state) {
    if (dev == Device::CUDA) {
      setup();
      cuda_time(state, fn);
    } else {
      state.PauseTiming();
      setup();
      state.ResumeTiming();
      fn();
    }
  }
}

// ---- gather ----
void run_gather_fwd(benchmark::State& state, Device dev, bool grid_cells) {
  if (dev == Device::CUDA && skip_without_cuda(state)) return;
  NoGradGuard ng;
  const ScanCells& sc = cells();
  const int64_t N = sc.N, M = grid_cells ? kXYCells : N, P = grid_cells ? N : N * kK;
  Tensor x = random_tensor({1, kF, M}, dev, 1);
  Tensor idx = grid_cells ? as_index(sc.xy, dev) : random_index(P, M, dev);
  timed(state, dev, [] {}, [&] { benchmark::DoNotOptimize(ops::gather(x, idx)); });
  report(state, 4.0 * (2 * kF * P + P));
  state.SetLabel(grid_cells ? sc.label : "random neighbours, N=" + std::to_string(N));
}

void run_gather_bwd(benchmark::State& state, Device dev, bool grid_cells) {
  if (dev == Device::CUDA && skip_without_cuda(state)) return;
  const ScanCells& sc = cells();
  const int64_t N = sc.N, M = grid_cells ? kXYCells : N, P = grid_cells ? N : N * kK;
  Tensor x = random_tensor({1, kF, M}, dev, 1).set_requires_grad();
  Tensor idx = grid_cells ? as_index(sc.xy, dev) : random_index(P, M, dev);
  Tensor g = random_tensor({1, kF, P}, dev, 2);
  Tensor y;
  // Backward = plan of idx (sort of P keys) + segment sums: reads g once, writes dx.
  timed(state, dev, [&] { x.zero_grad(); y = ops::gather(x, idx); }, [&] { y.backward(g); });
  report(state, 4.0 * (kF * P + kF * M + 4 * P + M));
  state.SetLabel(grid_cells ? sc.label : "random neighbours, N=" + std::to_string(N));
}

void BM_gather_fwd_cpu(benchmark::State& s) { run_gather_fwd(s, Device::CPU, false); }
void BM_gather_fwd_cuda(benchmark::State& s) { run_gather_fwd(s, Device::CUDA, false); }
void BM_gather_bwd_cpu(benchmark::State& s) { run_gather_bwd(s, Device::CPU, false); }
void BM_gather_bwd_cuda(benchmark::State& s) { run_gather_bwd(s, Device::CUDA, false); }
void BM_gather_cells_fwd_cuda(benchmark::State& s) { run_gather_fwd(s, Device::CUDA, true); }
void BM_gather_cells_bwd_cuda(benchmark::State& s) { run_gather_bwd(s, Device::CUDA, true); }

// ---- scatter_add and its plan ----
enum class Scatter { PerCall, Planned };

enum class Plane { XY, Range, XZ };

// C: channels (kF; 1 is the cells' point counts of prepare_input).
void run_scatter_fwd(benchmark::State& state, Device dev, Plane plane, Scatter mode, int64_t C = kF) {
  if (dev == Device::CUDA && skip_without_cuda(state)) return;
  NoGradGuard ng;
  const ScanCells& sc = cells();
  const auto& iv = plane == Plane::Range ? sc.range : plane == Plane::XZ ? sc.xz : sc.xy;
  const int64_t N = sc.N, ncells = plane == Plane::Range ? kRangeCells : plane == Plane::XZ ? kXZCells : kXYCells;
  Tensor x = random_tensor({1, C, N}, dev, 1);
  Tensor idx = as_index(iv, dev), w = cell_weight(iv, ncells, dev);
  ops::ScatterPlan plan = mode == Scatter::Planned ? ops::scatter_plan(idx, ncells) : ops::ScatterPlan();
  timed(state, dev, [] {}, [&] {
    benchmark::DoNotOptimize(mode == Scatter::Planned ? ops::scatter_add(x, plan, w)
                                                      : ops::scatter_add(x, idx, w, ncells));
  });
  report(state, 4.0 * (C * N + C * ncells + 3 * N + ncells));
  state.SetLabel(sc.label + (plane == Plane::Range ? ", range 64x1024" : plane == Plane::XZ ? ", XZ 250x12" : ", XY 250x250"));
}

void run_scatter_bwd(benchmark::State& state, Device dev) {
  if (dev == Device::CUDA && skip_without_cuda(state)) return;
  const ScanCells& sc = cells();
  const int64_t N = sc.N;
  Tensor x = random_tensor({1, kF, N}, dev, 1).set_requires_grad();
  Tensor idx = as_index(sc.xy, dev), w = cell_weight(sc.xy, kXYCells, dev);
  Tensor g = random_tensor({1, kF, kXYCells}, dev, 2);
  Tensor y;
  timed(state, dev, [&] { x.zero_grad(); y = ops::scatter_add(x, idx, w, kXYCells); },
        [&] { y.backward(g); });
  report(state, 4.0 * (2 * kF * N + 2 * N));
  state.SetLabel(sc.label + ", XY 250x250");
}

void run_plan_build(benchmark::State& state, bool neighbours) {
  if (skip_without_cuda(state)) return;
  const ScanCells& sc = cells();
  const int64_t N = sc.N, ncells = neighbours ? N : kXYCells;
  Tensor idx = neighbours ? random_index(N * kK, N, Device::CUDA) : as_index(sc.xy, Device::CUDA);
  // Includes the read-back of the bad-index word (one host synchronization).
  timed(state, Device::CUDA, [] {}, [&] { benchmark::DoNotOptimize(ops::scatter_plan(idx, ncells)); });
  const double n = static_cast<double>(idx.numel());
  report(state, 4.0 * (n * 6 + ncells));  // idx, keys, values and sort passes (at least)
  state.SetLabel(neighbours ? "neighbour index, " + std::to_string(idx.numel()) + " keys" : sc.label + ", XY");
}

void BM_scatter_add_fwd_cpu(benchmark::State& s) { run_scatter_fwd(s, Device::CPU, Plane::XY, Scatter::PerCall); }
void BM_scatter_add_fwd_cuda(benchmark::State& s) { run_scatter_fwd(s, Device::CUDA, Plane::XY, Scatter::PerCall); }
void BM_scatter_add_planned_fwd_cuda(benchmark::State& s) { run_scatter_fwd(s, Device::CUDA, Plane::XY, Scatter::Planned); }
// The cells' point counts (one channel): plane 0 XY 250 x 250, 1 range, 2 XZ 250 x 12.
void BM_scatter_add_counts_cuda(benchmark::State& s) {
  run_scatter_fwd(s, Device::CUDA, static_cast<Plane>(s.range(0)), Scatter::Planned, 1);
}
void BM_scatter_add_range_fwd_cuda(benchmark::State& s) { run_scatter_fwd(s, Device::CUDA, Plane::Range, Scatter::PerCall); }
void BM_scatter_add_range_planned_fwd_cuda(benchmark::State& s) {
  run_scatter_fwd(s, Device::CUDA, Plane::Range, Scatter::Planned);
}
void BM_scatter_add_bwd_cpu(benchmark::State& s) { run_scatter_bwd(s, Device::CPU); }
void BM_scatter_add_bwd_cuda(benchmark::State& s) { run_scatter_bwd(s, Device::CUDA); }
void BM_scatter_plan_build_cuda(benchmark::State& s) { run_plan_build(s, false); }
void BM_scatter_plan_build_neighbours_cuda(benchmark::State& s) { run_plan_build(s, true); }

// ---- max_k ----
void run_max_k_fwd(benchmark::State& state, Device dev) {
  if (dev == Device::CUDA && skip_without_cuda(state)) return;
  NoGradGuard ng;
  const int64_t R = kF * cells().N;
  Tensor x = random_tensor({1, kF, cells().N, kK}, dev, 1);
  timed(state, dev, [] {}, [&] { benchmark::DoNotOptimize(ops::max_k(x)); });
  report(state, 4.0 * (R * kK + R));
}

void run_max_k_bwd(benchmark::State& state, Device dev) {
  if (dev == Device::CUDA && skip_without_cuda(state)) return;
  const int64_t R = kF * cells().N;
  Tensor x = random_tensor({1, kF, cells().N, kK}, dev, 1).set_requires_grad();
  Tensor g = random_tensor({1, kF, cells().N}, dev, 2);
  Tensor y;
  timed(state, dev, [&] { x.zero_grad(); y = ops::max_k(x); }, [&] { y.backward(g); });
  report(state, 4.0 * (2 * R + R * kK));
}

void BM_max_k_fwd_cpu(benchmark::State& s) { run_max_k_fwd(s, Device::CPU); }
void BM_max_k_fwd_cuda(benchmark::State& s) { run_max_k_fwd(s, Device::CUDA); }
void BM_max_k_bwd_cpu(benchmark::State& s) { run_max_k_bwd(s, Device::CPU); }
void BM_max_k_bwd_cuda(benchmark::State& s) { run_max_k_bwd(s, Device::CUDA); }

// ---- argmax_channels: the labels of a scan's logits [1, 19, N] ----
void run_argmax(benchmark::State& state, Device dev) {
  if (dev == Device::CUDA && skip_without_cuda(state)) return;
  NoGradGuard ng;
  const int64_t N = cells().N, C = 19;
  Tensor x = random_tensor({1, C, N}, dev, 1);
  timed(state, dev, [] {}, [&] { benchmark::DoNotOptimize(ops::argmax_channels(x)); });
  report(state, 4.0 * (C * N + N));
}
void BM_argmax_channels_cpu(benchmark::State& s) { run_argmax(s, Device::CPU); }
void BM_argmax_channels_cuda(benchmark::State& s) { run_argmax(s, Device::CUDA); }

#define CPU_BENCH(f) BENCHMARK(f)->UseRealTime()->Unit(benchmark::kMillisecond)
#define CUDA_BENCH(f) BENCHMARK(f)->UseManualTime()->Unit(benchmark::kMicrosecond)
CPU_BENCH(BM_gather_fwd_cpu);
CUDA_BENCH(BM_gather_fwd_cuda);
CPU_BENCH(BM_gather_bwd_cpu);
CUDA_BENCH(BM_gather_bwd_cuda);
CUDA_BENCH(BM_gather_cells_fwd_cuda);
CUDA_BENCH(BM_gather_cells_bwd_cuda);
CPU_BENCH(BM_scatter_add_fwd_cpu);
CUDA_BENCH(BM_scatter_add_fwd_cuda);
CUDA_BENCH(BM_scatter_add_planned_fwd_cuda);
CUDA_BENCH(BM_scatter_add_counts_cuda)->ArgName("plane")->DenseRange(0, 2);
CUDA_BENCH(BM_scatter_add_range_fwd_cuda);
CUDA_BENCH(BM_scatter_add_range_planned_fwd_cuda);
CPU_BENCH(BM_scatter_add_bwd_cpu);
CUDA_BENCH(BM_scatter_add_bwd_cuda);
CUDA_BENCH(BM_scatter_plan_build_cuda);
CUDA_BENCH(BM_scatter_plan_build_neighbours_cuda);
CPU_BENCH(BM_max_k_fwd_cpu);
CUDA_BENCH(BM_max_k_fwd_cuda);
CPU_BENCH(BM_max_k_bwd_cpu);
CUDA_BENCH(BM_max_k_bwd_cuda);
CPU_BENCH(BM_argmax_channels_cpu);
CUDA_BENCH(BM_argmax_channels_cuda);

}  // namespace
}  // namespace waffle::bench
