// softmax, log_softmax and cross_entropy at the head's shapes: 19 classes over one scan's
// 58,568 points ([1, 19, 58568]) and a training batch of four 20,000-point crops
// ([4, 19, 20000]); Args are {B, N}. Bytes counted: every tensor read or written once.
#include "bench/bench_util.h"
#include "engine/autograd.h"
#include "engine/ops.h"

namespace waffle::bench {
namespace {

constexpr int64_t kC = 19;

Tensor random_labels(int64_t B, int64_t N, Device dev, uint64_t seed) {
  Generator g(seed);
  std::vector<int32_t> v(B * N);
  for (auto& x : v) x = g.uniform() < 0.1 ? 255 : static_cast<int32_t>(g.next_u64() % kC);
  return Tensor::from_vector(v, {B, N}).to(dev);
}

template <class F> void timed(benchmark::State& state, Device dev, F&& f) {
  for (auto _ : state) {
    if (dev == Device::CUDA)
      cuda_time(state, f);
    else
      f();
  }
}

void run_softmax(benchmark::State& state, Device dev, bool log, bool bwd) {
  if (dev == Device::CUDA && skip_without_cuda(state)) return;
  const int64_t B = state.range(0), N = state.range(1);
  Tensor x = random_tensor({B, kC, N}, dev, 1).set_requires_grad(bwd);
  Tensor g = random_tensor({B, kC, N}, dev, 2);
  if (!bwd) {
    NoGradGuard ng;
    timed(state, dev, [&] { benchmark::DoNotOptimize(log ? ops::log_softmax(x) : ops::softmax(x)); });
    report(state, 4.0 * 2 * B * kC * N);
    return;
  }
  for (auto _ : state) {
    Tensor y = log ? ops::log_softmax(x) : ops::softmax(x);
    if (dev == Device::CUDA)
      cuda_time(state, [&] { y.backward(g); });
    else
      y.backward(g);
    x.zero_grad();
  }
  report(state, 4.0 * 3 * B * kC * N);
}

void run_ce(benchmark::State& state, Device dev, bool bwd) {
  if (dev == Device::CUDA && skip_without_cuda(state)) return;
  const int64_t B = state.range(0), N = state.range(1);
  Tensor x = random_tensor({B, kC, N}, dev, 1).set_requires_grad(bwd);
  Tensor labels = random_labels(B, N, dev, 3);
  if (!bwd) {
    NoGradGuard ng;
    // includes the label check (and its 1-scalar device-to-host read)
    timed(state, dev, [&] { benchmark::DoNotOptimize(ops::cross_entropy(x, labels)); });
    report(state, 4.0 * (B * kC * N + 2 * B * N));
    return;
  }
  for (auto _ : state) {
    Tensor loss = ops::cross_entropy(x, labels);
    if (dev == Device::CUDA)
      cuda_time(state, [&] { loss.backward(); });
    else
      loss.backward();
    x.zero_grad();
  }
  report(state, 4.0 * (2 * B * kC * N + 2 * B * N));
}

void BM_softmax_fwd_cpu(benchmark::State& s) { run_softmax(s, Device::CPU, false, false); }
void BM_softmax_fwd_cuda(benchmark::State& s) { run_softmax(s, Device::CUDA, false, false); }
void BM_softmax_bwd_cpu(benchmark::State& s) { run_softmax(s, Device::CPU, false, true); }
void BM_softmax_bwd_cuda(benchmark::State& s) { run_softmax(s, Device::CUDA, false, true); }
void BM_log_softmax_fwd_cpu(benchmark::State& s) { run_softmax(s, Device::CPU, true, false); }
void BM_log_softmax_fwd_cuda(benchmark::State& s) { run_softmax(s, Device::CUDA, true, false); }
void BM_log_softmax_bwd_cpu(benchmark::State& s) { run_softmax(s, Device::CPU, true, true); }
void BM_log_softmax_bwd_cuda(benchmark::State& s) { run_softmax(s, Device::CUDA, true, true); }
void BM_cross_entropy_fwd_cpu(benchmark::State& s) { run_ce(s, Device::CPU, false); }
void BM_cross_entropy_fwd_cuda(benchmark::State& s) { run_ce(s, Device::CUDA, false); }
void BM_cross_entropy_bwd_cpu(benchmark::State& s) { run_ce(s, Device::CPU, true); }
void BM_cross_entropy_bwd_cuda(benchmark::State& s) { run_ce(s, Device::CUDA, true); }

#define SHAPES ->Args({1, 58568})->Args({4, 20000})->ArgNames({"B", "N"})->Unit(benchmark::kMicrosecond)
BENCHMARK(BM_softmax_fwd_cpu) SHAPES->UseRealTime();
BENCHMARK(BM_softmax_fwd_cuda) SHAPES->UseManualTime();
BENCHMARK(BM_softmax_bwd_cpu) SHAPES->UseRealTime();
BENCHMARK(BM_softmax_bwd_cuda) SHAPES->UseManualTime();
BENCHMARK(BM_log_softmax_fwd_cpu) SHAPES->UseRealTime();
BENCHMARK(BM_log_softmax_fwd_cuda) SHAPES->UseManualTime();
BENCHMARK(BM_log_softmax_bwd_cpu) SHAPES->UseRealTime();
BENCHMARK(BM_log_softmax_bwd_cuda) SHAPES->UseManualTime();
BENCHMARK(BM_cross_entropy_fwd_cpu) SHAPES->UseRealTime();
BENCHMARK(BM_cross_entropy_fwd_cuda) SHAPES->UseManualTime();
BENCHMARK(BM_cross_entropy_bwd_cpu) SHAPES->UseRealTime();
BENCHMARK(BM_cross_entropy_bwd_cuda) SHAPES->UseManualTime();

}  // namespace
}  // namespace waffle::bench
