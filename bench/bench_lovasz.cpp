// lovasz_softmax at the head's shapes ([1, 19, 58568] and [4, 19, 20000]; Args are {B, N}).
// The forward is dominated by one radix sort of 19 * B * N (class, error) keys; bytes counted
// are the probabilities and labels read and the per-point weights written (the sort's own
// traffic is not counted, so the figure is a lower bound on what moves).
#include "bench/bench_util.h"
#include "engine/autograd.h"
#include "engine/ops.h"

namespace waffle::bench {
namespace {

constexpr int64_t kC = 19;

Tensor random_probs(int64_t B, int64_t N, Device dev) {
  NoGradGuard ng;
  return ops::softmax(random_tensor({B, kC, N}, dev, 1)).detach();
}

Tensor random_labels(int64_t B, int64_t N, Device dev) {
  Generator g(4);
  std::vector<int32_t> v(B * N);
  for (auto& x : v) x = g.uniform() < 0.1 ? 255 : static_cast<int32_t>(g.next_u64() % kC);
  return Tensor::from_vector(v, {B, N}).to(dev);
}

void run_lovasz(benchmark::State& state, Device dev, bool bwd) {
  if (dev == Device::CUDA && skip_without_cuda(state)) return;
  const int64_t B = state.range(0), N = state.range(1);
  Tensor p = random_probs(B, N, dev).set_requires_grad(bwd);
  Tensor labels = random_labels(B, N, dev);
  const double elems = double(B) * kC * N;
  if (!bwd) {
    NoGradGuard ng;
    for (auto _ : state) {
      if (dev == Device::CUDA)
        cuda_time(state, [&] { benchmark::DoNotOptimize(ops::lovasz_softmax(p, labels)); });
      else
        benchmark::DoNotOptimize(ops::lovasz_softmax(p, labels));
    }
    report(state, 4.0 * (2 * elems + B * N));
    return;
  }
  for (auto _ : state) {
    Tensor loss = ops::lovasz_softmax(p, labels);
    if (dev == Device::CUDA)
      cuda_time(state, [&] { loss.backward(); });
    else
      loss.backward();
    p.zero_grad();
  }
  report(state, 4.0 * (3 * elems + B * N));
}

void BM_lovasz_fwd_cpu(benchmark::State& s) { run_lovasz(s, Device::CPU, false); }
void BM_lovasz_fwd_cuda(benchmark::State& s) { run_lovasz(s, Device::CUDA, false); }
void BM_lovasz_bwd_cpu(benchmark::State& s) { run_lovasz(s, Device::CPU, true); }
void BM_lovasz_bwd_cuda(benchmark::State& s) { run_lovasz(s, Device::CUDA, true); }

#define SHAPES ->Args({1, 58568})->Args({4, 20000})->ArgNames({"B", "N"})->Unit(benchmark::kMicrosecond)
BENCHMARK(BM_lovasz_fwd_cpu) SHAPES->UseRealTime();
BENCHMARK(BM_lovasz_fwd_cuda) SHAPES->UseManualTime();
BENCHMARK(BM_lovasz_bwd_cpu) SHAPES->UseRealTime();
BENCHMARK(BM_lovasz_bwd_cuda) SHAPES->UseManualTime();

}  // namespace
}  // namespace waffle::bench
