// Pointwise, copy and reduction ops at the model's activation shape [1, 256, 58,568] (60 MB in
// fp32): every one is bound by memory, so each reports the bytes it must read and write.
#include "bench/bench_util.h"
#include "engine/autograd.h"
#include "engine/ops.h"

namespace waffle::bench {
namespace {

constexpr int64_t kF = 256, kN = 58568;
constexpr double kAct = 4.0 * kF * kN;  // bytes of one activation

// fn(x, y) -> result; `bytes`: activations read + written, in units of kAct.
template <class Fn>
void run(benchmark::State& state, Device dev, double acts, Fn fn) {
  if (dev == Device::CUDA && skip_without_cuda(state)) return;
  NoGradGuard ng;
  Tensor x = random_tensor({1, kF, kN}, dev, 1), y = random_tensor({1, kF, kN}, dev, 2);
  Tensor w = random_tensor({kF, 1, 1}, dev, 3);
  for (auto _ : state) {
    if (dev == Device::CUDA)
      cuda_time(state, [&] { benchmark::DoNotOptimize(fn(x, y, w)); });
    else
      benchmark::DoNotOptimize(fn(x, y, w));
  }
  report(state, acts * kAct);
}

#define WAFFLE_BENCH_PAIR(name, acts, expr)                                                          \
  void BM_##name##_cpu(benchmark::State& s) {                                                      \
    run(s, Device::CPU, acts, [](const Tensor& x, const Tensor& y, const Tensor& w) { return expr; });  \
  }                                                                                                \
  void BM_##name##_cuda(benchmark::State& s) {                                                     \
    run(s, Device::CUDA, acts, [](const Tensor& x, const Tensor& y, const Tensor& w) { return expr; }); \
  }                                                                                                \
  BENCHMARK(BM_##name##_cpu)->UseRealTime()->Unit(benchmark::kMicrosecond);                         \
  BENCHMARK(BM_##name##_cuda)->UseManualTime()->Unit(benchmark::kMicrosecond);

WAFFLE_BENCH_PAIR(relu_fwd, 2, ops::relu(x))
WAFFLE_BENCH_PAIR(gelu_fwd, 2, ops::gelu(x))
WAFFLE_BENCH_PAIR(add_fwd, 3, ops::add(x, y))
WAFFLE_BENCH_PAIR(mul_fwd, 3, ops::mul(x, y))
WAFFLE_BENCH_PAIR(scale_fwd, 2, ops::scale(x, 0.5))
WAFFLE_BENCH_PAIR(channel_scale_fwd, 2, ops::channel_scale(x, w))
WAFFLE_BENCH_PAIR(concat_fwd, 4, ops::concat({x, y}, 1))
WAFFLE_BENCH_PAIR(transpose_contiguous, 2, x.transpose(1, 2).contiguous())
WAFFLE_BENCH_PAIR(cast_f16, 1.5, x.to(DType::F16))
WAFFLE_BENCH_PAIR(transpose_cast_f16, 1.5, x.transpose(1, 2).to(DType::F16))  // the network's turn to fp16 tokens
WAFFLE_BENCH_PAIR(sum, 1, ops::sum(x))
#undef WAFFLE_BENCH_PAIR

// DropPath in training: a per-sample scale (batch 4 of 20,000-point crops, the training shape).
void run_drop_path(benchmark::State& state, Device dev) {
  if (dev == Device::CUDA && skip_without_cuda(state)) return;
  NoGradGuard ng;
  Tensor x = random_tensor({4, kF, 20000}, dev, 1);
  Generator g(5);
  for (auto _ : state) {
    if (dev == Device::CUDA)
      cuda_time(state, [&] { benchmark::DoNotOptimize(ops::drop_path(x, 0.2, true, g)); });
    else
      benchmark::DoNotOptimize(ops::drop_path(x, 0.2, true, g));
  }
  report(state, 2.0 * 4 * kF * 20000 * 4);
}
void BM_drop_path_fwd_cpu(benchmark::State& s) { run_drop_path(s, Device::CPU); }
void BM_drop_path_fwd_cuda(benchmark::State& s) { run_drop_path(s, Device::CUDA); }
BENCHMARK(BM_drop_path_fwd_cpu)->UseRealTime()->Unit(benchmark::kMicrosecond);
BENCHMARK(BM_drop_path_fwd_cuda)->UseManualTime()->Unit(benchmark::kMicrosecond);

// LayerScale's backward at the training shape (batch 4 of 20,000 points): dx = w dy and the
// per-channel reduction dw = sum x dy; reads x and dy, writes dx.
void BM_channel_scale_bwd_cuda(benchmark::State& state) {
  if (skip_without_cuda(state)) return;
  const Device dev = Device::CUDA;
  Tensor x = random_tensor({4, kF, 20000}, dev, 1).set_requires_grad();
  Tensor w = random_tensor({kF, 1, 1}, dev, 2).set_requires_grad(), g = random_tensor({4, kF, 20000}, dev, 3);
  for (auto _ : state) {
    Tensor y = ops::channel_scale(x, w);
    cuda_time(state, [&] { y.backward(g); });
    x.zero_grad();
    w.zero_grad();
  }
  report(state, 3.0 * 4 * kF * 20000 * 4);
}
BENCHMARK(BM_channel_scale_bwd_cuda)->UseManualTime()->Unit(benchmark::kMicrosecond);

// A block's end in training (batch 4 of 20,000 points, DropPath 0.2), forward and backward:
// scaled_residual (fused:1, one pass each way plus dw's reduction) against add(x,
// drop_path(channel_scale(h, w))) (fused:0). Bytes: the fused op's least (forward reads x, h and
// writes y; backward reads g, h and writes dh).
void run_block_end(benchmark::State& state, Device dev) {
  if (dev == Device::CUDA && skip_without_cuda(state)) return;
  const bool fused = state.range(0) != 0;
  Tensor x = random_tensor({4, kF, 20000}, dev, 1).set_requires_grad();
  Tensor h = random_tensor({4, kF, 20000}, dev, 2).set_requires_grad();
  Tensor w = random_tensor({kF, 1, 1}, dev, 3).set_requires_grad(), g = random_tensor({4, kF, 20000}, dev, 4);
  Generator rng(5);
  auto step = [&] {
    Tensor y = fused ? ops::scaled_residual(x, h, w, ops::drop_path_factors(4, 0.2, true, rng))
                     : ops::add(x, ops::drop_path(ops::channel_scale(h, w), 0.2, true, rng));
    y.backward(g);
  };
  for (auto _ : state) {
    if (dev == Device::CUDA)
      cuda_time(state, step);
    else
      step();
    for (Tensor* t : {&x, &h, &w}) t->zero_grad();
  }
  report(state, 6.0 * 4 * kF * 20000 * 4);
}
void BM_scaled_residual_fwd_bwd_cpu(benchmark::State& s) { run_block_end(s, Device::CPU); }
void BM_scaled_residual_fwd_bwd_cuda(benchmark::State& s) { run_block_end(s, Device::CUDA); }
BENCHMARK(BM_scaled_residual_fwd_bwd_cpu)->ArgName("fused")->Arg(0)->Arg(1)->UseRealTime()->Unit(benchmark::kMillisecond);
BENCHMARK(BM_scaled_residual_fwd_bwd_cuda)->ArgName("fused")->Arg(0)->Arg(1)->UseManualTime()->Unit(benchmark::kMicrosecond);

}  // namespace
}  // namespace waffle::bench
