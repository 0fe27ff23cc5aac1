// The product API: load a model once, segment many scans. A Pipeline owns the configuration,
// the network (folded for inference) and its device; segment() runs pre-processing (voxels,
// crop, cells, kNN), the network and the up-sampling to every original point.
// Thread safety: one Pipeline may serve several threads at once, each call with its own
// working memory; the network's weights are only read. (Tested in tests/test_pipeline.cpp.)
// Memory: after the first scan, later scans take their working memory from caches (host blocks
// recycled by size, the CUDA stream-ordered pool), not from the OS (tested, host side).
//
//   auto p = waffle::Pipeline::load("model.safetensors", "", waffle::Device::CUDA);
//   waffle::SegmentResult r = p.segment(points, n);   // points: n rows of x, y, z, intensity
//   r.labels[i]  // class of point i (0..classes-1), r.probabilities[i * classes + c] if asked
#pragma once
#include <memory>
#include <string>
#include <vector>

#include "engine/dtype.h"
#include "engine/state_dict.h"
#include "model/block_times.h"
#include "model/config.h"

namespace waffle {

class Segmenter;
struct NetworkInput;
namespace model {
struct PreprocessConfig;
}

// Milliseconds. On CUDA the scan is pre-processed on the GPU and the kNN graph queued there:
// preprocess is the host's time up to the network (the GPU's pre-processing, which reads back
// its counts, and the queuing of the graph), network the rest of the GPU's work up to the labels
// (with SegmentOptions::profile the device is synchronized first, so the graph is not in it);
// network_queued the host's share of network: until the forward's kernels are all queued (on
// CUDA, where it nears network the GPU waits on the host's launches).
struct StageTimes {
  double preprocess = 0, network = 0, network_queued = 0, upsample = 0, total = 0;
  model::PreprocessTimes preprocess_stages;  // what preprocess is made of
};

struct SegmentOptions {
  bool probabilities = false;  // also return per-class probabilities for every point
  bool profile = false;        // fill SegmentResult::blocks (synchronizes the GPU between blocks)
  // The network timed alone (CUDA): the pre-processing and the kNN graph finish before it
  // starts and the up-sampling search runs after it, so StageTimes::network is the forward's
  // own time (end to end is slower: nothing overlaps).
  bool isolate_network = false;
};

struct SegmentResult {
  std::vector<int32_t> labels;       // [n]: class index (0..classes-1) of every input point
  std::vector<float> probabilities;  // [n, classes] when asked
  int64_t kept_points = 0;           // points the network saw (after voxels and crop)
  StageTimes times;
  BlockTimes blocks;                 // the network's time per block, when SegmentOptions::profile
};

// Strict: fp32 everywhere (the default, the parity mode). TF32: TF32 tensor cores for the
// products. FP16 (CUDA): TF32 products, and the mixes' tokens stored in fp16 with fp32
// arithmetic (Segmenter::set_cuda_trunk_f16). On the CPU all three compute in fp32.
enum class Precision { Strict, TF32, FP16 };

class Pipeline {
 public:
  // weights: our .safetensors (its metadata may carry the config, then config_path may be "")
  // or a torch.save checkpoint (.pth / .pt), which needs config_path.
  static Pipeline load(const std::string& weights_path, const std::string& config_path, Device device,
                       Precision precision = Precision::Strict);
  Pipeline(ModelConfig cfg, const StateDict& weights, const std::string& source, Device device,
           Precision precision = Precision::Strict);
  Pipeline(Pipeline&&) noexcept;
  Pipeline& operator=(Pipeline&&) noexcept;
  ~Pipeline();

  SegmentResult segment(const float* points, int64_t n, const SegmentOptions& opt = {}) const;
  const ModelConfig& config() const { return cfg_; }
  Device device() const { return device_; }

 private:
  ModelConfig cfg_;
  Device device_;
  Precision precision_;
  std::unique_ptr<Segmenter> net_;
  std::unique_ptr<model::PreprocessConfig> prep_;

  struct Labels {
    std::vector<int32_t> pred;   // [N]
    std::vector<float> logits;   // [C, N] on the host, only for probabilities
  };
  Labels run_network(const NetworkInput& in, const SegmentOptions& opt, SegmentResult& r) const;
  SegmentResult segment_prepared_on_gpu(const float* points, int64_t n, const SegmentOptions& opt) const;
};

// Weights from either format (see Pipeline::load); `config_yaml` receives the config text
// stored in our files ("" when none).
StateDict load_weights(const std::string& path, std::string* config_yaml = nullptr);
// The pre-processing that goes with a model configuration.
model::PreprocessConfig preprocess_config(const ModelConfig& cfg);

}  // namespace waffle
