// conv_dw3x3 at the model's grids, F = 256 channels: the 250 x 250 XY plane, the 64 x 1024
// range image and the 250 x 12 side planes (arguments H, W). bytes/s counts one read of x and
// one write of y (forward); reads of x and dy and a write of dx (backward, input and weight
// gradients together). FLOP/s counts 2 x 9 per output (forward), twice that (backward).
#include "bench/bench_util.h"
#include "engine/autograd.h"
#include "engine/ops.h"

namespace waffle::bench {
namespace {

constexpr int64_t kF = 256;

void conv_fwd(benchmark::State& state, Device dev) {
  if (dev == Device::CUDA && skip_without_cuda(state)) return;
  NoGradGuard ng;
  const int64_t H = state.range(0), W = state.range(1), n = kF * H * W;
  Tensor x = random_tensor({1, kF, H, W}, dev, 1), w = random_tensor({kF, 1, 3, 3}, dev, 2),
         b = random_tensor({kF}, dev, 3);
  for (auto _ : state) {
    if (dev == Device::CUDA)
      cuda_time(state, [&] { benchmark::DoNotOptimize(ops::conv_dw3x3(x, w, b)); });
    else
      benchmark::DoNotOptimize(ops::conv_dw3x3(x, w, b));
  }
  report(state, 4.0 * 2 * n, 18.0 * n);
}

void conv_bwd(benchmark::State& state, Device dev) {
  if (dev == Device::CUDA && skip_without_cuda(state)) return;
  const int64_t H = state.range(0), W = state.range(1), n = kF * H * W;
  Tensor x = random_tensor({1, kF, H, W}, dev, 1).set_requires_grad();
  Tensor w = random_tensor({kF, 1, 3, 3}, dev, 2).set_requires_grad();
  Tensor b = random_tensor({kF}, dev, 3).set_requires_grad();
  Tensor g = random_tensor({1, kF, H, W}, dev, 4);
  for (auto _ : state) {
    Tensor y = ops::conv_dw3x3(x, w, b);
    if (dev == Device::CUDA)
      cuda_time(state, [&] { y.backward(g); });
    else
      y.backward(g);
    x.zero_grad(); w.zero_grad(); b.zero_grad();
  }
  report(state, 4.0 * 3 * n, 36.0 * n);
}

void BM_conv_dw3x3_fwd_cpu(benchmark::State& s) { conv_fwd(s, Device::CPU); }
void BM_conv_dw3x3_fwd_cuda(benchmark::State& s) { conv_fwd(s, Device::CUDA); }
void BM_conv_dw3x3_bwd_cpu(benchmark::State& s) { conv_bwd(s, Device::CPU); }
void BM_conv_dw3x3_bwd_cuda(benchmark::State& s) { conv_bwd(s, Device::CUDA); }

#define WAFFLE_GRIDS ->Args({250, 250})->Args({64, 1024})->Args({250, 12})
BENCHMARK(BM_conv_dw3x3_fwd_cpu) WAFFLE_GRIDS->UseRealTime()->Unit(benchmark::kMillisecond);
BENCHMARK(BM_conv_dw3x3_fwd_cuda) WAFFLE_GRIDS->UseManualTime()->Unit(benchmark::kMicrosecond);
BENCHMARK(BM_conv_dw3x3_bwd_cpu) WAFFLE_GRIDS->UseRealTime()->Unit(benchmark::kMillisecond);
BENCHMARK(BM_conv_dw3x3_bwd_cuda) WAFFLE_GRIDS->UseManualTime()->Unit(benchmark::kMicrosecond);
#undef WAFFLE_GRIDS

}  // namespace
}  // namespace waffle::bench
