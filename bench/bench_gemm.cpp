// conv1x1 at the model's shapes: the channel-mix layer (F=256 -> 256 over 58,568 points) and
// the embedding's neighbourhood conv (F -> F over N*K = 937,088 columns); linear_sum as the
// embedding's final conv (into fp16 channels-last tokens) and as the classifier (from them),
// against the ops it replaces.
#include "bench/bench_util.h"
#include "engine/autograd.h"
#include "engine/ops.h"
#include "engine/precision.h"
#include "kernels/gemm.h"

namespace waffle::bench {
namespace {

constexpr int64_t kF = 256, kN = 58568;

void run_conv(benchmark::State& state, Device dev, int64_t columns, bool tf32) {
  if (dev == Device::CUDA && skip_without_cuda(state)) return;
  NoGradGuard ng;
  MatmulPrecisionGuard pg(tf32 ? MatmulPrecision::TF32 : MatmulPrecision::Strict);
  Tensor x = random_tensor({1, kF, columns}, dev, 1), w = random_tensor({kF, kF, 1}, dev, 2),
         b = random_tensor({kF}, dev, 3);
  for (auto _ : state) {
    if (dev == Device::CUDA)
      cuda_time(state, [&] { benchmark::DoNotOptimize(ops::conv1x1(x, w, b)); });
    else
      benchmark::DoNotOptimize(ops::conv1x1(x, w, b));
  }
  report(state, 4.0 * (2 * kF * columns + kF * kF), 2.0 * kF * kF * columns);
}

void BM_conv1x1_fwd_cpu(benchmark::State& s) { run_conv(s, Device::CPU, kN, false); }
void BM_conv1x1_fwd_cuda(benchmark::State& s) { run_conv(s, Device::CUDA, kN, false); }
void BM_conv1x1_fwd_tf32_cuda(benchmark::State& s) { run_conv(s, Device::CUDA, kN, true); }
void BM_conv1x1_fwd_neighbourhood_cuda(benchmark::State& s) { run_conv(s, Device::CUDA, kN * 16, false); }

void run_conv_bwd(benchmark::State& state, Device dev) {
  if (dev == Device::CUDA && skip_without_cuda(state)) return;
  Tensor x = random_tensor({1, kF, kN}, dev, 1).set_requires_grad();
  Tensor w = random_tensor({kF, kF, 1}, dev, 2).set_requires_grad();
  Tensor b = random_tensor({kF}, dev, 3).set_requires_grad();
  Tensor g = random_tensor({1, kF, kN}, dev, 4);
  for (auto _ : state) {
    Tensor y = ops::conv1x1(x, w, b);
    if (dev == Device::CUDA)
      cuda_time(state, [&] { y.backward(g); });
    else
      y.backward(g);
    x.zero_grad(); w.zero_grad(); b.zero_grad();
  }
  report(state, 4.0 * (4 * kF * kN + 2 * kF * kF), 4.0 * kF * kF * kN);
}
void BM_conv1x1_bwd_cpu(benchmark::State& s) { run_conv_bwd(s, Device::CPU); }
void BM_conv1x1_bwd_cuda(benchmark::State& s) { run_conv_bwd(s, Device::CUDA); }

// fused = 1: linear_sum; 0: the ops before it (two conv1x1, add, the turn and cast; the turn
// and cast back, add, conv1x1). head = 0: the embedding's final conv, 1: the classifier. TF32.
void BM_linear_sum_cuda(benchmark::State& state) {
  if (skip_without_cuda(state)) return;
  NoGradGuard ng;
  MatmulPrecisionGuard pg(MatmulPrecision::TF32);
  const bool fused = state.range(0) != 0, head = state.range(1) != 0;
  const Device dev = Device::CUDA;
  constexpr int64_t kC = 5, kClasses = 19;
  using ops::TokenLayout;
  Tensor local = random_tensor({1, kF, kN}, dev, 1), x = random_tensor({1, kC, kN}, dev, 2);
  Tensor wl = random_tensor({kF, kF}, dev, 3), wx = random_tensor({kF, kC}, dev, 4), b = random_tensor({kF}, dev, 5);
  Tensor tokens = random_tensor({1, kN, kF}, dev, 6).to(DType::F16), wc = random_tensor({kClasses, kF, 1}, dev, 7),
         bc = random_tensor({kClasses}, dev, 8);
  auto run = [&] {
    if (head) {
      if (fused)
        return ops::linear_sum({{tokens, wc, TokenLayout::ChannelsLast}, {local, wc}}, bc, TokenLayout::ChannelsFirst);
      return ops::conv1x1(ops::add(tokens.transpose(1, 2).to(DType::F32), local), wc, bc);
    }
    if (fused) return ops::linear_sum({{local, wl}, {x, wx}}, b, TokenLayout::ChannelsLast).to(DType::F16);
    return ops::add(ops::conv1x1(local, wl, b), ops::conv1x1(x, wx)).transpose(1, 2).to(DType::F16);
  };
  warm_up(dev, run);
  for (auto _ : state) cuda_time(state, [&] { benchmark::DoNotOptimize(run()); });
  // the fused forms' traffic: local (and x) read, the tokens written in fp16 / read, the logits written
  report(state, head ? 2.0 * kF * kN + 4.0 * kF * kN + 4.0 * kClasses * kN : 4.0 * (kF + kC) * kN + 4.0 * kF * kN + 2.0 * kF * kN,
         2.0 * kN * (head ? 2 * kF * kClasses : kF * (kF + kC)));
}

BENCHMARK(BM_conv1x1_fwd_cpu)->UseRealTime()->Unit(benchmark::kMillisecond);
BENCHMARK(BM_conv1x1_fwd_cuda)->UseManualTime()->Unit(benchmark::kMillisecond);
BENCHMARK(BM_conv1x1_fwd_tf32_cuda)->UseManualTime()->Unit(benchmark::kMillisecond);
BENCHMARK(BM_conv1x1_fwd_neighbourhood_cuda)->UseManualTime()->Unit(benchmark::kMillisecond);
BENCHMARK(BM_conv1x1_bwd_cpu)->UseRealTime()->Unit(benchmark::kMillisecond);
BENCHMARK(BM_conv1x1_bwd_cuda)->UseManualTime()->Unit(benchmark::kMillisecond);
BENCHMARK(BM_linear_sum_cuda)->ArgNames({"fused", "head"})->ArgsProduct({{0, 1}, {0, 1}})->UseManualTime()
    ->Unit(benchmark::kMicrosecond);

}  // namespace
}  // namespace waffle::bench


