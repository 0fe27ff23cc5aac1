// batch_norm and layer_norm at the model's shapes: BatchNorm1d(F) / LayerNorm over the scan's
// F = 256 x 58,568 point features (every spatial and channel mix), and the embedding's
// BatchNorm2d(5) over [1, 5, N, K = 16]. Training mode (batch statistics, running-stat
// update). bytes/s counts one read of x and one write of y (forward), reads of x and dy and a
// write of dx (backward): the traffic an ideal kernel needs.
#include "bench/bench_util.h"
#include "engine/autograd.h"
#include "engine/ops.h"

namespace waffle::bench {
namespace {

constexpr int64_t kF = 256, kN = 58568, kK = 16;

enum class Norm { Batch, Layer };

Tensor run_norm(Norm kind, const Tensor& x, const Tensor& w, const Tensor& b, Tensor& rm, Tensor& rv) {
  return kind == Norm::Batch ? ops::batch_norm(x, w, b, rm, rv, true) : ops::layer_norm(x, w, b);
}

void norm_fwd(benchmark::State& state, Norm kind, Device dev, Shape shape) {
  if (dev == Device::CUDA && skip_without_cuda(state)) return;
  NoGradGuard ng;
  const int64_t C = shape[1];
  Tensor x = random_tensor(shape, dev, 1), w = random_tensor({C}, dev, 2), b = random_tensor({C}, dev, 3);
  Tensor rm = Tensor::zeros({C}, DType::F32, dev), rv = Tensor::full({C}, 1.0, DType::F32, dev);
  for (auto _ : state) {
    if (dev == Device::CUDA)
      cuda_time(state, [&] { benchmark::DoNotOptimize(run_norm(kind, x, w, b, rm, rv)); });
    else
      benchmark::DoNotOptimize(run_norm(kind, x, w, b, rm, rv));
  }
  report(state, 4.0 * 2 * x.numel());
}

void norm_bwd(benchmark::State& state, Norm kind, Device dev, Shape shape) {
  if (dev == Device::CUDA && skip_without_cuda(state)) return;
  const int64_t C = shape[1];
  Tensor x = random_tensor(shape, dev, 1).set_requires_grad();
  Tensor w = random_tensor({C}, dev, 2).set_requires_grad(), b = random_tensor({C}, dev, 3).set_requires_grad();
  Tensor rm = Tensor::zeros({C}, DType::F32, dev), rv = Tensor::full({C}, 1.0, DType::F32, dev);
  Tensor g = random_tensor(shape, dev, 4);
  for (auto _ : state) {
    Tensor y = run_norm(kind, x, w, b, rm, rv);
    if (dev == Device::CUDA)
      cuda_time(state, [&] { y.backward(g); });
    else
      y.backward(g);
    x.zero_grad(); w.zero_grad(); b.zero_grad();
  }
  report(state, 4.0 * 3 * x.numel());
}

void BM_batch_norm_fwd_cpu(benchmark::State& s) { norm_fwd(s, Norm::Batch, Device::CPU, {1, kF, kN}); }
void BM_batch_norm_fwd_cuda(benchmark::State& s) { norm_fwd(s, Norm::Batch, Device::CUDA, {1, kF, kN}); }
void BM_batch_norm_bwd_cpu(benchmark::State& s) { norm_bwd(s, Norm::Batch, Device::CPU, {1, kF, kN}); }
void BM_batch_norm_bwd_cuda(benchmark::State& s) { norm_bwd(s, Norm::Batch, Device::CUDA, {1, kF, kN}); }
void BM_batch_norm_fwd_embed_cuda(benchmark::State& s) { norm_fwd(s, Norm::Batch, Device::CUDA, {1, 5, kN, kK}); }
void BM_batch_norm_bwd_embed_cuda(benchmark::State& s) { norm_bwd(s, Norm::Batch, Device::CUDA, {1, 5, kN, kK}); }
void BM_layer_norm_fwd_cpu(benchmark::State& s) { norm_fwd(s, Norm::Layer, Device::CPU, {1, kF, kN}); }
void BM_layer_norm_fwd_cuda(benchmark::State& s) { norm_fwd(s, Norm::Layer, Device::CUDA, {1, kF, kN}); }
void BM_layer_norm_bwd_cpu(benchmark::State& s) { norm_bwd(s, Norm::Layer, Device::CPU, {1, kF, kN}); }
void BM_layer_norm_bwd_cuda(benchmark::State& s) { norm_bwd(s, Norm::Layer, Device::CUDA, {1, kF, kN}); }

BENCHMARK(BM_batch_norm_fwd_cpu)->UseRealTime()->Unit(benchmark::kMillisecond);
BENCHMARK(BM_batch_norm_fwd_cuda)->UseManualTime()->Unit(benchmark::kMicrosecond);
BENCHMARK(BM_batch_norm_bwd_cpu)->UseRealTime()->Unit(benchmark::kMillisecond);
BENCHMARK(BM_batch_norm_bwd_cuda)->UseManualTime()->Unit(benchmark::kMicrosecond);
BENCHMARK(BM_batch_norm_fwd_embed_cuda)->UseManualTime()->Unit(benchmark::kMicrosecond);
BENCHMARK(BM_batch_norm_bwd_embed_cuda)->UseManualTime()->Unit(benchmark::kMicrosecond);
BENCHMARK(BM_layer_norm_fwd_cpu)->UseRealTime()->Unit(benchmark::kMillisecond);
BENCHMARK(BM_layer_norm_fwd_cuda)->UseManualTime()->Unit(benchmark::kMicrosecond);
BENCHMARK(BM_layer_norm_bwd_cpu)->UseRealTime()->Unit(benchmark::kMillisecond);
BENCHMARK(BM_layer_norm_bwd_cuda)->UseManualTime()->Unit(benchmark::kMicrosecond);

}  // namespace
}  // namespace waffle::bench
