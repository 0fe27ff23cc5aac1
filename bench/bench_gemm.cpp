// conv1x1 at the model's shapes: the channel-mix layer (F=256 -> 256 over 58,568 points) and
// the embedding's neighbourhood conv (F -> F over N*K = 937,088 columns).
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

BENCHMARK(BM_conv1x1_fwd_cpu)->UseRealTime()->Unit(benchmark::kMillisecond);
BENCHMARK(BM_conv1x1_fwd_cuda)->UseManualTime()->Unit(benchmark::kMillisecond);
BENCHMARK(BM_conv1x1_fwd_tf32_cuda)->UseManualTime()->Unit(benchmark::kMillisecond);
BENCHMARK(BM_conv1x1_fwd_neighbourhood_cuda)->UseManualTime()->Unit(benchmark::kMillisecond);
BENCHMARK(BM_conv1x1_bwd_cpu)->UseRealTime()->Unit(benchmark::kMillisecond);
BENCHMARK(BM_conv1x1_bwd_cuda)->UseManualTime()->Unit(benchmark::kMillisecond);

}  // namespace
}  // namespace waffle::bench


