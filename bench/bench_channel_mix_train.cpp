// A training layer's channel mix, forward and backward: ops::channel_mix_train (fused:1) against
// the unfused ops it replaces (fused:0: batch_norm, conv1x1, relu, conv1x1, scaled_residual), at
// the training shape on CUDA (B 4 x 20,000 points, F = H = 256; strict and TF32) and at one
// crop of 4,000 points on the CPU (the training shape takes seconds there). Bytes: the least
// traffic of the pair (x, y and h forward; dy, x, h and dx backward); FLOPs: the six products.
#include <benchmark/benchmark.h>

#include "bench/bench_util.h"
#include "engine/autograd.h"
#include "engine/ops.h"
#include "engine/precision.h"

namespace waffle::bench {
namespace {

void run_channel_mix(benchmark::State& state, Device dev, int64_t B, int64_t N) {
  if (dev == Device::CUDA && skip_without_cuda(state)) return;
  const bool fused = state.range(0) != 0, tf32 = state.range(1) != 0;
  MatmulPrecisionGuard pg(tf32 ? MatmulPrecision::TF32 : MatmulPrecision::Strict);
  constexpr int64_t F = 256;
  Tensor x = random_tensor({B, F, N}, dev, 1).set_requires_grad();
  Tensor bn_w = random_tensor({F}, dev, 2).set_requires_grad(), bn_b = random_tensor({F}, dev, 3).set_requires_grad();
  Tensor w1 = random_tensor({F, F, 1}, dev, 4).set_requires_grad(), b1 = random_tensor({F}, dev, 5).set_requires_grad();
  Tensor w2 = random_tensor({F, F, 1}, dev, 6).set_requires_grad(), b2 = random_tensor({F}, dev, 7).set_requires_grad();
  Tensor scale = random_tensor({F}, dev, 8).set_requires_grad(), up = random_tensor({B, F, N}, dev, 9);
  Tensor rm = Tensor::zeros({F}, DType::F32, dev), rv = Tensor::full({F}, 1.0, DType::F32, dev);
  auto step = [&] {
    Tensor y;
    if (fused) {
      y = ops::channel_mix_train(x, ops::BatchNormArgs{bn_w, bn_b, rm, rv}, w1, b1, w2, b2, scale, {});
    } else {
      Tensor h = ops::batch_norm(x, bn_w, bn_b, rm, rv, true);
      y = ops::scaled_residual(x, ops::conv1x1(ops::relu(ops::conv1x1(h, w1, b1)), w2, b2), scale, {});
    }
    y.backward(up);
    for (Tensor* t : {&x, &bn_w, &bn_b, &w1, &b1, &w2, &b2, &scale}) t->zero_grad();
  };
  time_steps(state, dev, step);
  report(state, 4.0 * B * N * F * 7, 12.0 * B * N * F * F);
  state.SetLabel(fused ? "channel_mix_train" : "unfused ops");
}

void BM_channel_mix_train_fwd_bwd_cpu(benchmark::State& s) { run_channel_mix(s, Device::CPU, 1, 4000); }
void BM_channel_mix_train_fwd_bwd_cuda(benchmark::State& s) { run_channel_mix(s, Device::CUDA, 4, 20000); }
BENCHMARK(BM_channel_mix_train_fwd_bwd_cpu)->ArgNames({"fused", "tf32"})->ArgsProduct({{0, 1}, {0}})
    ->UseRealTime()->Unit(benchmark::kMillisecond);
BENCHMARK(BM_channel_mix_train_fwd_bwd_cuda)->ArgNames({"fused", "tf32"})->ArgsProduct({{0, 1}, {0, 1}})
    ->UseManualTime()->Unit(benchmark::kMillisecond);

}  // namespace
}  // namespace waffle::bench
