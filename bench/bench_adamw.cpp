// AdamW over a flat buffer the size of the L48 F256 model (6.84 M parameters): one launch; and
// over the model's own parameter tensors (configs/WaffleAndRange-48-256__kitti.yaml, as the
// trainer holds them): one op call per tensor (slots:0) against one call over all (slots:1).
// Bytes: param, grad, m, v read (16 B) and param, m, v written (12 B) per parameter.
#include <cstdlib>

#include "bench/bench_util.h"
#include "engine/ops.h"
#include "model/config.h"
#include "model/network.h"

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

void run_adamw_model(benchmark::State& state, Device dev) {
  if (dev == Device::CUDA && skip_without_cuda(state)) return;
  const bool one_call = state.range(0) != 0;
  const char* src = std::getenv("WAFFLE_SOURCE");
  Segmenter net(load_model_config(std::string(src ? src : WAFFLE_SOURCE_DIR) +
                                                "/configs/WaffleAndRange-48-256__kitti.yaml"));
  net.to(dev);
  std::vector<Tensor> grads, m, v;
  int64_t n = 0;
  auto params = net.named_parameters();
  for (auto& [name, p] : params) {
    grads.push_back(random_tensor(p->shape(), dev, grads.size() + 1));
    m.push_back(Tensor::zeros(p->shape(), DType::F32, dev));
    v.push_back(Tensor::zeros(p->shape(), DType::F32, dev));
    n += p->numel();
  }
  ops::AdamWParams hp;
  auto step = [&] {
    ++hp.step;
    if (one_call) {
      std::vector<ops::AdamWSlot> slots;
      for (size_t i = 0; i < params.size(); ++i) slots.push_back({params[i].second, grads[i], &m[i], &v[i]});
      ops::adamw_update(slots, hp);
    } else {
      for (size_t i = 0; i < params.size(); ++i) ops::adamw_update(*params[i].second, grads[i], m[i], v[i], hp);
    }
  };
  time_steps(state, dev, step);
  report(state, 28.0 * n, 13.0 * n);
  state.SetLabel(std::to_string(params.size()) + " tensors, " + (one_call ? "one call" : "a call each"));
}

void BM_adamw_cpu(benchmark::State& s) { run_adamw(s, Device::CPU); }
void BM_adamw_cuda(benchmark::State& s) { run_adamw(s, Device::CUDA); }
BENCHMARK(BM_adamw_cpu)->UseRealTime()->Unit(benchmark::kMicrosecond);
BENCHMARK(BM_adamw_cuda)->UseManualTime()->Unit(benchmark::kMicrosecond);
void BM_adamw_model_cpu(benchmark::State& s) { run_adamw_model(s, Device::CPU); }
void BM_adamw_model_cuda(benchmark::State& s) { run_adamw_model(s, Device::CUDA); }
BENCHMARK(BM_adamw_model_cpu)->ArgNames({"slots"})->Arg(0)->Arg(1)->UseRealTime()->Unit(benchmark::kMicrosecond);
BENCHMARK(BM_adamw_model_cuda)->ArgNames({"slots"})->Arg(0)->Arg(1)->UseManualTime()->Unit(benchmark::kMicrosecond);

}  // namespace
}  // namespace waffle::bench
