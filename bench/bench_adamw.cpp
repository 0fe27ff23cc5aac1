// AdamW over a flat buffer the size of the L48 F256 model (6.84 M parameters): one launch.
// Bytes: param, grad, m, v read (16 B) and param, m, v written (12 B) per parameter.
#include "bench/bench_util.h"
#include "engine/ops.h"

namespace waffle::bench {
namespace {

constexpr int64_t kParams = 6840000;

void run_adamw(benchmark::State& state, Device dev) {
  if (dev == Device::CUDA && skip_without_cuda(state)) return;
  Tensor p = random_tensor({kParams}, dev, 1), g = random_tensor({kParams}, dev, 2);
  Tensor m = Tensor::zeros({kParams}, DType::F32, dev), v = Tensor::zeros({kParams}, DType::F32, dev);
  ops::AdamWParams hp;
  hp.lr = 2e-3;
  hp.weight_decay = 3e-3;
  for (auto _ : state) {
    ++hp.step;
    if (dev == Device::CUDA)
      cuda_time(state, [&] { ops::adamw_update(p, g, m, v, hp); });
    else
      ops::adamw_update(p, g, m, v, hp);
  }
  report(state, 28.0 * kParams, 13.0 * kParams);
}

void BM_adamw_cpu(benchmark::State& s) { run_adamw(s, Device::CPU); }
void BM_adamw_cuda(benchmark::State& s) { run_adamw(s, Device::CUDA); }
BENCHMARK(BM_adamw_cpu)->UseRealTime()->Unit(benchmark::kMicrosecond);
BENCHMARK(BM_adamw_cuda)->UseManualTime()->Unit(benchmark::kMicrosecond);

}  // namespace
}  // namespace waffle::bench
