// The fused inference blocks at the model's shapes (scan 00/000000: N = 58,568, K = 16, F = 256):
// edge_conv_max (the embedding's local branch, ~123 GFLOP, against the same work through the
// unfused ops) and channel_mlp (one channel mix, 15.4 GFLOP). FLOP counts: the two products.
#include "bench/bench_scan.h"
#include "bench/bench_util.h"
#include "engine/autograd.h"
#include "engine/ops.h"
#include "engine/precision.h"
#include "kernels/device.h"
#include "kernels/fused.h"
#include "kernels/fused_last.h"
#include "kernels/index.h"

namespace waffle::bench {
namespace {

constexpr int64_t kF = 256, kN = 58568, kK = 16, kC = 5;

Tensor random_neighbours(Device dev) {
  Generator g(7);
  std::vector<int32_t> v(kN * kK);
  for (auto& i : v) i = static_cast<int32_t>(g.next_u64() % kN);
  return Tensor::from_vector(v, {1, kN * kK}, dev);
}

double edge_flops() { return 2.0 * kN * kK * (kF * kC + kF * kF); }

// f16: w2 in f16, the one-kernel fp16 path (kernels/cuda/edge_conv_fused.cu).
void run_edge(benchmark::State& state, Device dev, bool fused, bool tf32 = false, bool f16 = false) {
  if (dev == Device::CUDA && skip_without_cuda(state)) return;
  NoGradGuard ng;
  MatmulPrecisionGuard pg(tf32 ? MatmulPrecision::TF32 : MatmulPrecision::Strict);
  Tensor x = random_tensor({1, kC, kN}, dev, 1), nbr = random_neighbours(dev);
  Tensor w1 = random_tensor({kF, kC}, dev, 2), b1 = random_tensor({kF}, dev, 3), w2 = random_tensor({kF, kF}, dev, 4);
  Tensor self_idx = ops::self_index(1, kN, kK, dev);
  auto unfused = [&] {
    Tensor rel = ops::sub(ops::gather(x, nbr), ops::gather(x, self_idx)).reshape({1, kC, kN, kK});
    return ops::max_k(ops::conv1x1(ops::relu(ops::conv1x1(rel, w1, b1)), w2));
  };
  const Tensor w2_used = f16 ? w2.to(DType::F16) : w2;
  auto run = [&] { return fused ? ops::edge_conv_max(x, nbr, w1, b1, w2_used) : unfused(); };
  warm_up(dev, run);
  for (auto _ : state) {
    if (dev == Device::CUDA)
      cuda_time(state, [&] { benchmark::DoNotOptimize(run()); });
    else
      benchmark::DoNotOptimize(run());
  }
  report(state, 4.0 * (kC * kN + kN * kK + kF * kF + kF * kN), edge_flops());
}

void BM_edge_conv_max_fwd_cpu(benchmark::State& s) { run_edge(s, Device::CPU, true); }
void BM_edge_conv_max_fwd_cuda(benchmark::State& s) { run_edge(s, Device::CUDA, true); }
void BM_edge_conv_max_fwd_tf32_cuda(benchmark::State& s) { run_edge(s, Device::CUDA, true, true); }
void BM_edge_conv_max_fwd_f16_cuda(benchmark::State& s) { run_edge(s, Device::CUDA, true, false, true); }
// The fp16 embedding with the wgmma form on (1, where it serves: Hopper) or off (0: the wmma
// kernel); overlap 1: the wgmma form with y in quarters.
void BM_edge_conv_f16_variant_cuda(benchmark::State& s) {
#ifdef WAFFLE_WITH_CUDA
  const kernels::cuda::ScopedWgmma setting(kernels::cuda::WgmmaKernel::kEmbedding, s.range(0) != 0);
  const bool overlap_before = kernels::cuda::set_edge_conv_wgmma_overlap(s.range(1) != 0);
#endif
  run_edge(s, Device::CUDA, true, false, true);
#ifdef WAFFLE_WITH_CUDA
  kernels::cuda::set_edge_conv_wgmma_overlap(overlap_before);
#endif
}
// The TF32 embedding with its wgmma form on (1, where it serves: Hopper) or off (0: cuBLAS's chunks).
void BM_edge_conv_tf32_variant_cuda(benchmark::State& s) {
#ifdef WAFFLE_WITH_CUDA
  const kernels::cuda::ScopedWgmma setting(kernels::cuda::WgmmaKernel::kEmbeddingTf32, s.range(0) != 0);
#endif
  run_edge(s, Device::CUDA, true, true);
}
void BM_edge_conv_unfused_fwd_cpu(benchmark::State& s) { run_edge(s, Device::CPU, false); }
void BM_edge_conv_unfused_fwd_cuda(benchmark::State& s) { run_edge(s, Device::CUDA, false); }

#ifdef WAFFLE_WITH_CUDA
// edge_conv_max's cuBLAS chunks at the kernel level, by chunk size (`chunk` columns), strict
// (tf32 = 0) or TF32 (tf32 = 1). (A wmma tile, 8.8 ms TF32, went in session 5; a SIMT tile,
// 7.2 ms strict, in session 6: bench/RESULTS.md.)
void BM_edge_conv_variant_cuda(benchmark::State& state) {
  if (skip_without_cuda(state)) return;
  const Device dev = Device::CUDA;
  const int tf32 = static_cast<int>(state.range(0));
  const int64_t chunk = state.range(1);
  Tensor x = random_tensor({1, kC, kN}, dev, 1), nbr = random_neighbours(dev);
  Tensor w1 = random_tensor({kF, kC}, dev, 2), b1 = random_tensor({kF}, dev, 3), w2 = random_tensor({kF, kF}, dev, 4);
  Tensor y = Tensor::empty({1, kF, kN}, DType::F32, dev);
  kernels::EdgeConvShape s;
  s.C = kC, s.N = kN, s.K = kK, s.F = kF, s.G = kF;
  Tensor scratch = Tensor::empty({kernels::cuda::edge_conv_gemm_scratch_floats(s, chunk)}, DType::F32, dev);
  const kernels::Stream st = kernels::cuda::current_stream();
  auto run = [&] {
    kernels::cuda::edge_conv_max_gemm_fwd(x.data<float>(), nbr.data<int32_t>(), w1.data<float>(), b1.data<float>(),
                                          w2.data<float>(), y.data<float>(), scratch.data<float>(), chunk, tf32 != 0,
                                          s, nullptr, st);
  };
  warm_up(dev, run);
  for (auto _ : state) cuda_time(state, run);
  report(state, 4.0 * (kC * kN + kN * kK + kF * kF + kF * kN), edge_flops());
}
BENCHMARK(BM_edge_conv_variant_cuda)
    ->ArgNames({"tf32", "chunk"})
    ->Args({0, 65536})->Args({0, 262144})
    ->Args({1, 16384})->Args({1, 65536})->Args({1, 262144})
    ->UseManualTime()->Unit(benchmark::kMillisecond);

#endif

constexpr auto kFirst = ops::TokenLayout::ChannelsFirst, kLast = ops::TokenLayout::ChannelsLast;
Shape tokens_shape(ops::TokenLayout l, int64_t n = kN) { return l == kLast ? Shape{1, n, kF} : Shape{1, kF, n}; }

// f16: the channels-last fp16 storage mode (tokens, weights and biases in f16); n tokens.
void run_mlp(benchmark::State& state, Device dev, bool tf32, ops::TokenLayout layout = kFirst, bool f16 = false,
             int64_t n = kN) {
  if (dev == Device::CUDA && skip_without_cuda(state)) return;
  NoGradGuard ng;
  MatmulPrecisionGuard pg(tf32 ? MatmulPrecision::TF32 : MatmulPrecision::Strict);
  auto store = [f16](Tensor t) { return f16 ? t.to(DType::F16) : t; };
  Tensor x = store(random_tensor(tokens_shape(layout, n), dev, 1)), w1 = store(random_tensor({kF, kF}, dev, 2)),
         b1 = store(random_tensor({kF}, dev, 3)), w2 = store(random_tensor({kF, kF}, dev, 4)),
         b2 = store(random_tensor({kF}, dev, 5));
  warm_up(dev, [&] { ops::channel_mlp(x, w1, b1, w2, b2, layout); });
  for (auto _ : state) {
    if (dev == Device::CUDA)
      cuda_time(state, [&] { benchmark::DoNotOptimize(ops::channel_mlp(x, w1, b1, w2, b2, layout)); });
    else
      benchmark::DoNotOptimize(ops::channel_mlp(x, w1, b1, w2, b2, layout));
  }
  report(state, (f16 ? 2.0 : 4.0) * (2 * kF * n + 2 * kF * kF), 4.0 * kF * kF * n);
}
void BM_channel_mlp_fwd_cpu(benchmark::State& s) { run_mlp(s, Device::CPU, false); }
void BM_channel_mlp_fwd_cuda(benchmark::State& s) { run_mlp(s, Device::CUDA, false); }
void BM_channel_mlp_fwd_tf32_cuda(benchmark::State& s) { run_mlp(s, Device::CUDA, true); }
void BM_channel_mlp_last_fwd_cpu(benchmark::State& s) { run_mlp(s, Device::CPU, false, kLast); }
void BM_channel_mlp_last_fwd_cuda(benchmark::State& s) { run_mlp(s, Device::CUDA, false, kLast); }
void BM_channel_mlp_last_fwd_tf32_cuda(benchmark::State& s) { run_mlp(s, Device::CUDA, true, kLast); }
void BM_channel_mlp_last_fwd_f16_cuda(benchmark::State& s) { run_mlp(s, Device::CUDA, false, kLast, true); }
// The fp16 channel mix with the one-kernel wgmma form on (1, where it serves: Hopper) or off
// (0: the two cuBLASLt products), its blocks in clusters of 1 or 2, staggered or not, its tiles
// in turn or balanced (the staggered form without clusters), for the A/B in one run.
void BM_channel_mlp_last_f16_variant_cuda(benchmark::State& s) {
#ifdef WAFFLE_WITH_CUDA
  const kernels::cuda::ScopedWgmma setting(kernels::cuda::WgmmaKernel::kChannelMix, s.range(0) != 0);
  const int before = kernels::cuda::set_channel_mlp_wgmma_cluster(static_cast<int>(s.range(1)));
  const bool stagger_before = kernels::cuda::set_channel_mlp_wgmma_stagger(s.range(2) != 0);
  const bool balanced_before = kernels::cuda::set_channel_mlp_wgmma_balanced(s.range(3) != 0);
  run_mlp(s, Device::CUDA, false, kLast, true);
  kernels::cuda::set_channel_mlp_wgmma_cluster(before);
  kernels::cuda::set_channel_mlp_wgmma_stagger(stagger_before);
  kernels::cuda::set_channel_mlp_wgmma_balanced(balanced_before);
#else
  run_mlp(s, Device::CUDA, false, kLast, true);
#endif
}

// One spatial mix on the real cell index of scan 00/000000 for projection `proj` (0 along z
// 250 x 250, 1 along y 250 x 12, 3 the range image 64 x 1024): the channels-last kernels skip
// empty cells, so the scan's occupancy, not a uniform random index, sets their work.
// grid_only: ops::spatial_mix_grid (channels-last), the mix stopped before its gather.
void run_spatial(benchmark::State& state, Device dev, int proj, ops::TokenLayout layout = kFirst, bool f16 = false,
                 bool grid_only = false) {
  if (dev == Device::CUDA && skip_without_cuda(state)) return;
  NoGradGuard ng;
  Generator g(11);
  const model::PreparedScan& scan = kitti_prepared();
  const model::Projection pr = model::PreprocessConfig::semantickitti().projections.at(proj);
  const int64_t H = pr.grid0, W = pr.grid1, N = scan.size();
  WAFFLE_CHECK(N == kN, "bench: scan 00/000000 kept ", N, " points, expected ", kN);
  std::vector<int32_t> cells(scan.cells.begin() + proj * N, scan.cells.begin() + (proj + 1) * N);
  Tensor idx = Tensor::from_vector(cells, {1, kN}, dev);
  ops::ScatterPlan plan = ops::scatter_plan(idx, H * W);
  Tensor x = random_tensor(tokens_shape(layout), dev, 1).to(f16 ? DType::F16 : DType::F32), weight = rand_uniform({1, kN}, 0.0, 1.0, g).to(dev);
  Tensor scale = random_tensor({kF}, dev, 2), shift = random_tensor({kF}, dev, 3);
  Tensor w1 = random_tensor({kF, 1, 3, 3}, dev, 4), b1 = random_tensor({kF}, dev, 5);
  Tensor w2 = random_tensor({kF, 1, 3, 3}, dev, 6), b2 = random_tensor({kF}, dev, 7);
  auto run = [&] {
    return grid_only ? ops::spatial_mix_grid(x, plan, weight, scale, shift, w1, b1, w2, b2, H, W)
                     : ops::spatial_mix(x, plan, weight, scale, shift, w1, b1, w2, b2, H, W, layout);
  };
  warm_up(dev, run);
  for (auto _ : state) {
    if (dev == Device::CUDA)
      cuda_time(state, [&] { benchmark::DoNotOptimize(run()); });
    else
      benchmark::DoNotOptimize(run());
  }
  // Bytes: the tokens in and out, the point index and weight, and a grid row per occupied cell
  // written and read twice (scatter, convolutions, gather) -- what the channels-last kernels
  // touch; the channels-first ones move the whole grids, so their rate is understated.
  std::vector<char> seen(H * W, 0);
  int64_t occupied = 0;
  for (int32_t c : cells) occupied += !seen[c]++;
  state.counters["occupied"] = double(occupied) / double(H * W);
  report(state, (f16 ? 2.0 : 4.0) * ((grid_only ? 1 : 2) * kF * kN + 4 * kF * occupied) + 8.0 * kN);
}
void BM_spatial_mix_fwd_cpu(benchmark::State& s) { run_spatial(s, Device::CPU, int(s.range(0))); }
void BM_spatial_mix_fwd_cuda(benchmark::State& s) { run_spatial(s, Device::CUDA, int(s.range(0))); }
void BM_spatial_mix_last_fwd_cpu(benchmark::State& s) { run_spatial(s, Device::CPU, int(s.range(0)), kLast); }
void BM_spatial_mix_last_fwd_cuda(benchmark::State& s) { run_spatial(s, Device::CUDA, int(s.range(0)), kLast); }
void BM_spatial_mix_last_fwd_f16_cuda(benchmark::State& s) { run_spatial(s, Device::CUDA, int(s.range(0)), kLast, true); }
BENCHMARK(BM_spatial_mix_fwd_cpu)->ArgName("proj")->Arg(0)->Arg(3)->Arg(1)->UseRealTime()->Unit(benchmark::kMillisecond);
BENCHMARK(BM_spatial_mix_fwd_cuda)->ArgName("proj")->Arg(0)->Arg(3)->Arg(1)->UseManualTime()->Unit(benchmark::kMillisecond);
BENCHMARK(BM_spatial_mix_last_fwd_cpu)->ArgName("proj")->Arg(0)->UseRealTime()->Unit(benchmark::kMillisecond);
BENCHMARK(BM_spatial_mix_last_fwd_cuda)->ArgName("proj")->Arg(0)->Arg(3)->Arg(1)->UseManualTime()->Unit(benchmark::kMillisecond);
BENCHMARK(BM_spatial_mix_last_fwd_f16_cuda)->ArgName("proj")->Arg(0)->Arg(3)->Arg(1)->UseManualTime()->Unit(benchmark::kMillisecond);
void BM_spatial_mix_grid_f16_cuda(benchmark::State& s) { run_spatial(s, Device::CUDA, int(s.range(0)), kLast, true, true); }
BENCHMARK(BM_spatial_mix_grid_f16_cuda)->ArgName("proj")->Arg(0)->Arg(3)->Arg(1)->UseManualTime()->Unit(benchmark::kMillisecond);

#ifdef WAFFLE_WITH_CUDA
// The channel mix with the spatial mix's gather and residual made in its tile loads (gather 1:
// channel_mlp's gathered residual in the fp16 or TF32 wgmma kernel) or by the gather pass first
// (gather 0: the gather pass, then the fp16 wgmma kernel; in TF32 cuBLASLt's two products), on
// the real cells of scan 00/000000 for projection `proj`; the filtered grid made once, outside
// the timing.
void run_gathered(benchmark::State& state, bool f16) {
  if (skip_without_cuda(state)) return;
  NoGradGuard ng;
  MatmulPrecisionGuard pg(f16 ? MatmulPrecision::Strict : MatmulPrecision::TF32);
  const int proj = static_cast<int>(state.range(0));
  const bool on = state.range(1) != 0;
  const bool before = kernels::cuda::set_channel_mlp_wgmma_gather(on);
  const kernels::cuda::ScopedWgmma tf32_kernel(kernels::cuda::WgmmaKernel::kChannelMixTf32, !f16 && on);
  const model::PreparedScan& scan = kitti_prepared();
  const model::Projection pr = model::PreprocessConfig::semantickitti().projections.at(proj);
  const int64_t H = pr.grid0, W = pr.grid1;
  std::vector<int32_t> cells(scan.cells.begin() + proj * kN, scan.cells.begin() + (proj + 1) * kN);
  const ops::ScatterPlan plan = ops::scatter_plan(Tensor::from_vector(cells, {1, kN}, Device::CUDA), H * W);
  Generator g(12);
  const Device dev = Device::CUDA;
  auto half = [f16](Tensor t) { return f16 ? t.to(DType::F16) : t; };
  const Tensor x = half(random_tensor(tokens_shape(kLast), dev, 1));
  const ops::GatheredResidual gathered{
      ops::spatial_mix_grid(x, plan, rand_uniform({1, kN}, 0.0, 1.0, g).to(dev), random_tensor({kF}, dev, 2),
                            random_tensor({kF}, dev, 3), random_tensor({kF, 1, 3, 3}, dev, 4), random_tensor({kF}, dev, 5),
                            random_tensor({kF, 1, 3, 3}, dev, 6), random_tensor({kF}, dev, 7), H, W),
      plan};
  const Tensor w1 = half(random_tensor({kF, kF}, dev, 8)), b1 = half(random_tensor({kF}, dev, 9)),
               w2 = half(random_tensor({kF, kF}, dev, 10)), b2 = half(random_tensor({kF}, dev, 11));
  auto run = [&] { benchmark::DoNotOptimize(ops::channel_mlp(x, w1, b1, w2, b2, kLast, &gathered)); };
  warm_up(dev, run);
  for (auto _ : state) cuda_time(state, run);
  kernels::cuda::set_channel_mlp_wgmma_gather(before);
  // Bytes: the tokens in and out and a grid row a point (what the fused kernel reads).
  report(state, (f16 ? 2.0 : 4.0) * 3 * kF * kN + 4.0 * kN, 4.0 * kF * kF * kN);
}
void BM_gathered_channel_mlp_f16_cuda(benchmark::State& s) { run_gathered(s, true); }
void BM_gathered_channel_mlp_tf32_cuda(benchmark::State& s) { run_gathered(s, false); }
BENCHMARK(BM_gathered_channel_mlp_f16_cuda)
    ->ArgNames({"proj", "gather"})
    ->Args({0, 0})->Args({0, 1})->Args({3, 0})->Args({3, 1})
    ->UseManualTime()->Unit(benchmark::kMillisecond);
BENCHMARK(BM_gathered_channel_mlp_tf32_cuda)
    ->ArgNames({"proj", "gather"})
    ->Args({0, 0})->Args({0, 1})
    ->UseManualTime()->Unit(benchmark::kMillisecond);
// The TF32 channel mix alone (no gather): cuBLASLt's products (wgmma 0) or the wgmma kernel (1),
// its x tile reloaded in halves (split 1) or whole (0), its tiles in turn (balanced 0) or in
// equal runs of halves (1), over `rows` tokens (the model's 58,568, or 4 whole rounds).
void BM_channel_mlp_last_tf32_variant_cuda(benchmark::State& s) {
  const kernels::cuda::ScopedWgmma setting(kernels::cuda::WgmmaKernel::kChannelMixTf32, s.range(0) != 0);
  const bool split = kernels::cuda::set_channel_mlp_tf32_wgmma_split(s.range(1) != 0);
  const bool balanced = kernels::cuda::set_channel_mlp_tf32_wgmma_balanced(s.range(2) != 0);
  run_mlp(s, Device::CUDA, true, kLast, false, s.range(3));
  kernels::cuda::set_channel_mlp_tf32_wgmma_split(split);
  kernels::cuda::set_channel_mlp_tf32_wgmma_balanced(balanced);
}
BENCHMARK(BM_channel_mlp_last_tf32_variant_cuda)
    ->ArgNames({"wgmma", "split", "balanced", "rows"})
    ->Args({0, 1, 0, kN})->Args({1, 0, 0, kN})->Args({1, 1, 0, kN})->Args({1, 1, 1, kN})
    ->Args({1, 1, 0, 67584})->Args({1, 1, 1, 67584})
    ->UseManualTime()->Unit(benchmark::kMillisecond);
// The channels-last channel mix (the default kernels: fp16 1, TF32 0) over `rows` tokens: 2, 3
// and 4 whole rounds of 128-row tiles on 132 SMs (33,792, 50,688, 67,584) and the model's
// 58,568 (3.47 rounds): whether the persistent blocks' last, partial round costs a whole one.
void BM_channel_mlp_last_rows_cuda(benchmark::State& s) {
  const bool f16 = s.range(0) != 0;
  run_mlp(s, Device::CUDA, !f16, kLast, f16, s.range(1));
}
BENCHMARK(BM_channel_mlp_last_rows_cuda)
    ->ArgNames({"f16", "rows"})
    ->ArgsProduct({{0, 1}, {33792, 50688, 58568, 67584}})
    ->UseManualTime()->Unit(benchmark::kMillisecond);
#endif

#ifdef WAFFLE_WITH_CUDA
// One pass of the channels-last spatial mix alone (stage 1 scatter, 2 the convolution pair,
// 4 the gather), on scan 00/000000's cells for projection `proj`, f32 or f16 storage: where the
// op's time goes. The grids hold a full run's values (one untimed run of all three first).
void run_spatial_stage(benchmark::State& state, int proj, unsigned stage, bool f16) {
  if (skip_without_cuda(state)) return;
  const Device dev = Device::CUDA;
  const model::PreparedScan& scan = kitti_prepared();
  const model::Projection pr = model::PreprocessConfig::semantickitti().projections.at(proj);
  const int64_t H = pr.grid0, W = pr.grid1;
  std::vector<int32_t> cells(scan.cells.begin() + proj * kN, scan.cells.begin() + (proj + 1) * kN);
  Tensor idx = Tensor::from_vector(cells, {1, kN}, dev);
  ops::ScatterPlan plan = ops::scatter_plan(idx, H * W);
  Generator g(11);
  const DType dt = f16 ? DType::F16 : DType::F32;
  Tensor x = random_tensor({1, kN, kF}, dev, 1).to(dt), weight = rand_uniform({1, kN}, 0.0, 1.0, g).to(dev);
  Tensor scale = random_tensor({kF}, dev, 2), shift = random_tensor({kF}, dev, 3);
  Tensor w1 = random_tensor({kF * 9}, dev, 4), b1 = random_tensor({kF}, dev, 5);
  Tensor w2 = random_tensor({kF * 9}, dev, 6), b2 = random_tensor({kF}, dev, 7);
  Tensor y = Tensor::empty({1, kN, kF}, dt, dev), grid = Tensor::empty({H * W * kF}, dt, dev),
         filtered = Tensor::empty({H * W * kF}, dt, dev);
  const kernels::SpatialMixShape sh{1, kF, kN, H, W};
  Tensor part = Tensor::empty({kernels::cuda::spatial_mix_last_part_floats(sh)}, DType::F32, dev);
  const kernels::ScatterPlanView v{plan.order.data<int32_t>(), plan.offsets.data<int32_t>(), 1, kN, H * W};
  const kernels::Stream st = kernels::cuda::current_stream();
  auto run = [&](unsigned stages) {
    if (f16)
      kernels::cuda::spatial_mix_last_fwd_f16(x.data_ptr(), idx.data<int32_t>(), v, weight.data<float>(),
                                              scale.data<float>(), shift.data<float>(), w1.data<float>(),
                                              b1.data<float>(), w2.data<float>(), b2.data<float>(), y.data_ptr(),
                                              grid.data_ptr(), filtered.data_ptr(), part.data<float>(), sh, st, stages);
    else
      kernels::cuda::spatial_mix_last_fwd(x.data<float>(), idx.data<int32_t>(), v, weight.data<float>(),
                                          scale.data<float>(), shift.data<float>(), w1.data<float>(), b1.data<float>(),
                                          w2.data<float>(), b2.data<float>(), y.data<float>(), grid.data<float>(),
                                          filtered.data<float>(), part.data<float>(), sh, st, stages);
  };
  warm_up(dev, [&] { run(kernels::cuda::kAllSpatialStages); });
  for (auto _ : state) cuda_time(state, [&] { run(stage); });
  // Bytes each pass must move at least: the scatter reads the tokens and writes a row per
  // occupied cell; the pair reads and writes those rows; the gather reads the tokens and the
  // rows and writes the tokens (plus the 4-byte index, order and weight per point).
  std::vector<char> seen(H * W, 0);
  int64_t occupied = 0;
  for (int32_t c : cells) occupied += !seen[c]++;
  const double e = f16 ? 2.0 : 4.0, row = e * kF;
  const bool scatter = (stage & kernels::cuda::kScatterStage) != 0;
  const double bytes = scatter ? row * (kN + occupied) + 12.0 * kN
                       : stage == kernels::cuda::kGatherStage ? row * (2 * kN + occupied) + 4.0 * kN
                                                             : row * 2 * occupied;
  report(state, bytes);
  state.SetLabel(stage == (kernels::cuda::kScatterStage | kernels::cuda::kPairStage) ? "scatter + pair"
                 : scatter                                                           ? "scatter"
                 : stage == kernels::cuda::kPairStage                                ? "convolution pair"
                                                                                     : "gather");
}
void BM_spatial_mix_last_stage_cuda(benchmark::State& state) {
  run_spatial_stage(state, int(state.range(0)), unsigned(state.range(1)), state.range(2) != 0);
}
// The convolution pair with 64 channels a block (two a lane, the default) or 32 (one a lane);
// half 1: the fp16 pair in half2 arithmetic (64 channels a block).
void BM_spatial_mix_pair_variant_cuda(benchmark::State& state) {
  const int before = kernels::cuda::set_spatial_mix_pair_channels(int(state.range(2)));
  const bool half_before = kernels::cuda::set_spatial_mix_pair_half_math(state.range(3) != 0);
  run_spatial_stage(state, int(state.range(0)), kernels::cuda::kPairStage, state.range(1) != 0);
  kernels::cuda::set_spatial_mix_pair_half_math(half_before);
  kernels::cuda::set_spatial_mix_pair_channels(before);
}
BENCHMARK(BM_spatial_mix_pair_variant_cuda)
    ->ArgNames({"proj", "f16", "channels", "half"})
    ->ArgsProduct({{0, 3, 1}, {0, 1}, {32, 64}, {0}})
    ->ArgsProduct({{0, 3, 1}, {1}, {64}, {1}})
    ->UseManualTime()->Unit(benchmark::kMicrosecond);
// The scatter with each chunk's rows asked into L2 first (prefetch 1) or not (0).
void BM_spatial_mix_scatter_variant_cuda(benchmark::State& state) {
  const bool before = kernels::cuda::set_spatial_mix_scatter_prefetch(state.range(2) != 0);
  run_spatial_stage(state, int(state.range(0)), kernels::cuda::kScatterStage, state.range(1) != 0);
  kernels::cuda::set_spatial_mix_scatter_prefetch(before);
}
BENCHMARK(BM_spatial_mix_scatter_variant_cuda)
    ->ArgNames({"proj", "f16", "prefetch"})
    ->ArgsProduct({{0, 3, 1}, {0, 1}, {0, 1}})
    ->UseManualTime()->Unit(benchmark::kMicrosecond);
// The scatter and the pair in one call (the network's spatial_mix_grid), the cut cells summed
// by the scatter's finisher (cut 0) or by the pair (1); bytes counted as the scatter's.
void BM_spatial_mix_grid_variant_cuda(benchmark::State& state) {
  const bool before = kernels::cuda::set_spatial_mix_cut_cells_in_pair(state.range(2) != 0);
  run_spatial_stage(state, int(state.range(0)), kernels::cuda::kScatterStage | kernels::cuda::kPairStage,
                    state.range(1) != 0);
  kernels::cuda::set_spatial_mix_cut_cells_in_pair(before);
}
BENCHMARK(BM_spatial_mix_grid_variant_cuda)
    ->ArgNames({"proj", "f16", "cut"})
    ->ArgsProduct({{0, 3, 1}, {0, 1}, {0, 1}})
    ->UseManualTime()->Unit(benchmark::kMicrosecond);
BENCHMARK(BM_spatial_mix_last_stage_cuda)
    ->ArgNames({"proj", "stage", "f16"})
    ->ArgsProduct({{0, 3, 1}, {1, 2, 4}, {0, 1}})
    ->UseManualTime()->Unit(benchmark::kMicrosecond);
#endif

// Backwards (a recompute through the unfused ops), on the GPU only: on this CPU they take seconds.
void BM_edge_conv_max_bwd_cuda(benchmark::State& state) {
  if (skip_without_cuda(state)) return;
  const Device dev = Device::CUDA;
  Tensor x = random_tensor({1, kC, kN}, dev, 1).set_requires_grad(), nbr = random_neighbours(dev);
  Tensor w1 = random_tensor({kF, kC}, dev, 2).set_requires_grad(), b1 = random_tensor({kF}, dev, 3).set_requires_grad();
  Tensor w2 = random_tensor({kF, kF}, dev, 4).set_requires_grad(), g = random_tensor({1, kF, kN}, dev, 5);
  for (auto _ : state) {
    Tensor y = ops::edge_conv_max(x, nbr, w1, b1, w2);
    cuda_time(state, [&] { y.backward(g); });
    x.zero_grad(); w1.zero_grad(); b1.zero_grad(); w2.zero_grad();
  }
  report(state, 4.0 * (kC * kN + kN * kK + kF * kF + kF * kN), 2.0 * edge_flops());
}
void BM_channel_mlp_bwd_cuda(benchmark::State& state) {
  if (skip_without_cuda(state)) return;
  const Device dev = Device::CUDA;
  Tensor x = random_tensor({1, kF, kN}, dev, 1).set_requires_grad();
  Tensor w1 = random_tensor({kF, kF}, dev, 2).set_requires_grad(), b1 = random_tensor({kF}, dev, 3).set_requires_grad();
  Tensor w2 = random_tensor({kF, kF}, dev, 4).set_requires_grad(), b2 = random_tensor({kF}, dev, 5).set_requires_grad();
  Tensor g = random_tensor({1, kF, kN}, dev, 6);
  for (auto _ : state) {
    Tensor y = ops::channel_mlp(x, w1, b1, w2, b2);
    cuda_time(state, [&] { y.backward(g); });
    x.zero_grad(); w1.zero_grad(); b1.zero_grad(); w2.zero_grad(); b2.zero_grad();
  }
  report(state, 4.0 * (4 * kF * kN + 2 * kF * kF), 12.0 * kF * kF * kN);  // recompute + 4 products
}

BENCHMARK(BM_edge_conv_max_fwd_cpu)->UseRealTime()->Unit(benchmark::kMillisecond);
BENCHMARK(BM_edge_conv_unfused_fwd_cpu)->UseRealTime()->Unit(benchmark::kMillisecond);
BENCHMARK(BM_edge_conv_max_fwd_cuda)->UseManualTime()->Unit(benchmark::kMillisecond);
BENCHMARK(BM_edge_conv_max_fwd_tf32_cuda)->UseManualTime()->Unit(benchmark::kMillisecond);
BENCHMARK(BM_edge_conv_max_fwd_f16_cuda)->UseManualTime()->Unit(benchmark::kMillisecond);
BENCHMARK(BM_edge_conv_f16_variant_cuda)->ArgNames({"wgmma", "overlap"})->Args({0, 0})->Args({1, 0})->Args({1, 1})
    ->UseManualTime()->Unit(benchmark::kMillisecond);
BENCHMARK(BM_edge_conv_tf32_variant_cuda)->ArgName("wgmma")->Arg(0)->Arg(1)->UseManualTime()->Unit(benchmark::kMillisecond);
BENCHMARK(BM_edge_conv_unfused_fwd_cuda)->UseManualTime()->Unit(benchmark::kMillisecond);
BENCHMARK(BM_edge_conv_max_bwd_cuda)->UseManualTime()->Unit(benchmark::kMillisecond);
BENCHMARK(BM_channel_mlp_fwd_cpu)->UseRealTime()->Unit(benchmark::kMillisecond);
BENCHMARK(BM_channel_mlp_fwd_cuda)->UseManualTime()->Unit(benchmark::kMillisecond);
BENCHMARK(BM_channel_mlp_fwd_tf32_cuda)->UseManualTime()->Unit(benchmark::kMillisecond);
BENCHMARK(BM_channel_mlp_bwd_cuda)->UseManualTime()->Unit(benchmark::kMillisecond);
BENCHMARK(BM_channel_mlp_last_fwd_cpu)->UseRealTime()->Unit(benchmark::kMillisecond);
BENCHMARK(BM_channel_mlp_last_fwd_cuda)->UseManualTime()->Unit(benchmark::kMillisecond);
BENCHMARK(BM_channel_mlp_last_fwd_tf32_cuda)->UseManualTime()->Unit(benchmark::kMillisecond);
BENCHMARK(BM_channel_mlp_last_fwd_f16_cuda)->UseManualTime()->Unit(benchmark::kMillisecond);
BENCHMARK(BM_channel_mlp_last_f16_variant_cuda)
    ->ArgNames({"wgmma", "cluster", "stagger", "balanced"})
    ->Args({0, 1, 0, 0})
    ->Args({1, 1, 0, 0})
    ->Args({1, 2, 0, 0})
    ->Args({1, 1, 1, 0})
    ->Args({1, 2, 1, 0})
    ->Args({1, 1, 1, 1})
    ->UseManualTime()
    ->Unit(benchmark::kMillisecond);

}  // namespace
}  // namespace waffle::bench
