// Pipeline: pre-processing + network + up-sampling (see model/pipeline.h).
#include "model/pipeline.h"

#include <algorithm>
#include <chrono>
#include <cmath>
#include <optional>

#include "engine/autograd.h"
#include "engine/deferred_checks.h"
#include "engine/precision.h"
#include "io/safetensors.h"
#include "io/torch_checkpoint.h"
#include "kernels/device.h"
#include "model/network.h"
#include "model/preprocess.h"

namespace waffle {
namespace {
using Clock = std::chrono::steady_clock;
double ms_since(Clock::time_point t0) {
  return std::chrono::duration<double, std::milli>(Clock::now() - t0).count();
}
bool ends_with(const std::string& s, const std::string& suffix) {
  return s.size() >= suffix.size() && s.compare(s.size() - suffix.size(), suffix.size(), suffix) == 0;
}
}  // namespace

StateDict load_weights(const std::string& path, std::string* config_yaml) {
  if (config_yaml) config_yaml->clear();
  if (ends_with(path, ".safetensors")) {
    io::SafetensorsFile f = io::load_safetensors(path);
    for (auto& [k, v] : f.metadata)
      if (k == "config" && config_yaml) *config_yaml = v;
    return f.tensors;
  }
  WAFFLE_CHECK(ends_with(path, ".pth") || ends_with(path, ".pt") || ends_with(path, ".tar") ||
                   ends_with(path, ".ckpt"),
               "weights '", path, "': unknown file type; give our .safetensors or a torch.save "
               "checkpoint (.pth / .pt)");
  return io::load_torch_checkpoint(path).state;
}

model::PreprocessConfig preprocess_config(const ModelConfig& cfg) {
  model::PreprocessConfig p;
  p.voxel_size = cfg.voxel_size;
  p.box_lo = cfg.fov_lo;
  p.box_hi = cfg.fov_hi;
  p.k = static_cast<int>(cfg.neighbors);
  for (const Projection& pr : cfg.projections) {
    const int g0 = static_cast<int>(pr.grid_h), g1 = static_cast<int>(pr.grid_w);
    switch (pr.kind) {
      case Projection::AlongZ: p.projections.push_back(model::Projection::plane(2, g0, g1)); break;
      case Projection::AlongY: p.projections.push_back(model::Projection::plane(1, g0, g1)); break;
      case Projection::AlongX: p.projections.push_back(model::Projection::plane(0, g0, g1)); break;
      case Projection::Range:
        p.projections.push_back(model::Projection::range(
            g0, g1, static_cast<int>(cfg.range_image.height), static_cast<int>(cfg.range_image.width),
            cfg.range_image.fov_up_deg, cfg.range_image.fov_down_deg));
        break;
    }
  }
  p.validate();
  return p;
}

Pipeline::Pipeline(ModelConfig cfg, const StateDict& weights, const std::string& source, Device device,
                   Precision precision)
    : cfg_(std::move(cfg)), device_(device), precision_(precision) {
  prep_ = std::make_unique<model::PreprocessConfig>(preprocess_config(cfg_));
  net_ = std::make_unique<Segmenter>(cfg_);
  net_->load_state_dict(weights, source);
  net_->train(false);
  net_->fold();
  net_->to(device_);
  net_->set_cuda_trunk_f16(precision_ == Precision::FP16);
}

Pipeline::Pipeline(Pipeline&&) noexcept = default;
Pipeline& Pipeline::operator=(Pipeline&&) noexcept = default;
Pipeline::~Pipeline() = default;

Pipeline Pipeline::load(const std::string& weights_path, const std::string& config_path, Device device,
                        Precision precision) {
  std::string stored;
  StateDict w = load_weights(weights_path, &stored);
  ModelConfig cfg;
  if (!config_path.empty())
    cfg = load_model_config(config_path);
  else {
    WAFFLE_CHECK(!stored.empty(), "weights '", weights_path, "' carry no model config; pass --config "
                                  "with the model's YAML file");
    cfg = parse_model_config(stored, weights_path + " (stored config)");
  }
  return Pipeline(std::move(cfg), w, weights_path, device, precision);
}

namespace {
// The labels of every original point, and their probabilities when asked, from the network's
// labels and logits ([C, N], host) on the kept points and the up-sampling map.
void labels_to_points(const std::vector<int32_t>& pred, const std::vector<float>& logits, int64_t C, int64_t N,
                      const std::vector<int32_t>& upsample, SegmentResult& r) {
  r.labels = model::upsample_predictions(pred, upsample);
  if (logits.empty()) return;
  r.probabilities.resize(upsample.size() * C);
  for (size_t j = 0; j < upsample.size(); ++j) {
    const int64_t i = upsample[j];
    double mx = -INFINITY, z = 0;
    for (int64_t c = 0; c < C; ++c) mx = std::max<double>(mx, logits[c * N + i]);
    for (int64_t c = 0; c < C; ++c) z += std::exp(logits[c * N + i] - mx);
    for (int64_t c = 0; c < C; ++c)
      r.probabilities[j * C + c] = static_cast<float>(std::exp(logits[c * N + i] - mx) / z);
  }
}

void check_enough_kept(int64_t kept, int64_t neighbors) {
  WAFFLE_CHECK(kept > neighbors, "segment: only ", kept, " points remain after voxels and the field-of-view crop (",
               neighbors + 1, " needed); is the scan in metres, in the sensor frame?");
}
}  // namespace

Pipeline::Labels Pipeline::run_network(const NetworkInput& in, const SegmentOptions& opt, SegmentResult& r) const {
  Labels out;
  const auto t0 = Clock::now();
  const Tensor logits = net_->forward(in, opt.profile ? &r.blocks : nullptr);  // [1, C, N]
  r.times.network_queued = ms_since(t0);
  // The labels on the logits' device: a GPU sends back N labels, not C x N logits.
  out.pred = ops::argmax_channels(logits).to_vector<int32_t>();
  if (opt.probabilities) out.logits = logits.to_vector<float>();
  return out;
}

SegmentResult Pipeline::segment(const float* points, int64_t n, const SegmentOptions& opt) const {
  WAFFLE_CHECK(n > 0 && points, "segment: the scan has no points");  // NaN / Inf: preprocess_scan names it
  if (device_ == Device::CUDA) return segment_prepared_on_gpu(points, n, opt);
  const auto t0 = Clock::now();
  SegmentResult r;
  model::PreparedScan scan = model::preprocess_scan(points, n, *prep_);
  check_enough_kept(scan.size(), cfg_.neighbors);
  r.kept_points = scan.size();
  r.times.preprocess_stages = scan.times;
  r.times.preprocess = ms_since(t0);

  const auto t1 = Clock::now();
  const int64_t N = scan.size();
  Labels labels;
  {
    NoGradGuard ng;
    MatmulPrecisionGuard mp(precision_ == Precision::Strict ? MatmulPrecision::Strict : MatmulPrecision::TF32);
    NetworkInput in;
    in.feats = Tensor::from_vector(scan.features, {1, cfg_.size_input, N}, device_);
    in.cells = Tensor::from_vector(scan.cells, {1, static_cast<int64_t>(cfg_.projections.size()), N}, device_);
    in.occupied = Tensor::full({1, N}, 1.0, DType::F32, device_);
    in.neighbors = Tensor::from_vector(scan.neighbors, {1, cfg_.neighbors + 1, N}, device_);
    labels = run_network(in, opt, r);
  }
  r.times.network = ms_since(t1);

  const auto t2 = Clock::now();
  labels_to_points(labels.pred, labels.logits, cfg_.classes, N, scan.upsample, r);
  r.times.upsample = ms_since(t2);
  r.times.total = ms_since(t0);
  return r;
}

// The CUDA pipeline with the scan pre-processed on the GPU: the points go up once, everything
// after them is queued on the GPU (the neighbour graph, the up-sampling search on a stream of
// its own beside the network), and only the labels and the map come back.
SegmentResult Pipeline::segment_prepared_on_gpu(const float* points, int64_t n, const SegmentOptions& opt) const {
  const auto t0 = Clock::now();
  SegmentResult r;
  const MatmulPrecision matmul = precision_ == Precision::Strict ? MatmulPrecision::Strict : MatmulPrecision::TF32;
  NoGradGuard ng;
  MatmulPrecisionGuard mp(matmul);
  DeferIndexChecks deferred;  // the embedding's neighbour check is read with the labels
  model::DeviceScan scan = model::preprocess_scan_cuda(points, n, *prep_);
  const int64_t N = scan.size();
  check_enough_kept(N, cfg_.neighbors);
  r.kept_points = N;
  r.times.preprocess_stages = scan.times;
  const auto tk = Clock::now();
  NetworkInput in;
  in.feats = scan.features;
  in.cells = scan.cells;
  in.occupied = Tensor::full({1, N}, 1.0, DType::F32, device_);
  in.neighbors = model::knn_graph_tensor(scan.xyz, int(cfg_.neighbors), scan.box).reshape({1, cfg_.neighbors + 1, N});
  // The search goes beside the network unless the network is timed alone.
  std::optional<model::AsyncNearest> nearest;
  if (!opt.isolate_network) nearest.emplace(scan.xyz, scan.queries, scan.box);
  r.times.preprocess_stages.knn = ms_since(tk);
  if (opt.profile || opt.isolate_network)
    WAFFLE_CUDA_ONLY(kernels::cuda::synchronize(kernels::cuda::current_stream()));
  r.times.preprocess = ms_since(t0);

  const auto t1 = Clock::now();
  const Labels labels = run_network(in, opt, r);
  deferred.check();
  r.times.network = ms_since(t1);

  const auto t2 = Clock::now();
  if (opt.isolate_network) nearest.emplace(scan.xyz, scan.queries, scan.box);
  const std::vector<int32_t> upsample = nearest->wait();  // what the network did not hide of the search (or all)
  r.times.preprocess_stages.upsample = ms_since(t2);
  labels_to_points(labels.pred, labels.logits, cfg_.classes, N, upsample, r);
  r.times.upsample = ms_since(t2);
  r.times.total = ms_since(t0);
  return r;
}

}  // namespace waffle
