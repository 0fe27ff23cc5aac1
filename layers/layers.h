// The network's building blocks as modules, named like PyTorch's: BatchNorm (1d/2d: the same
// math over the trailing dims), ChannelLayerNorm, Conv1x1 (Conv1d/Conv2d with kernel 1),
// DepthwiseConv3x3, LayerScale (a grouped Conv1d [C, 1, 1] without bias) and DropPath.
// Shapes: x [B, C, ...]. Parameters start at PyTorch's default initial values
// (convolutions: U(-1/sqrt(fan_in), 1/sqrt(fan_in)) for weights and biases).
#pragma once
#include <memory>

#include "engine/ops.h"
#include "engine/random.h"
#include "layers/module.h"

namespace waffle {

// A normalization over channels: BatchNorm or LayerNorm, chosen by the config.
class NormLayer : public Module {
 public:
  virtual Tensor forward(const Tensor& x) = 0;
};

class BatchNorm : public NormLayer {
 public:
  explicit BatchNorm(int64_t channels, double momentum = 0.1, double eps = 1e-5);
  Tensor forward(const Tensor& x) override;
  // Eval-mode y = scale * x + shift per channel, in double (for folding).
  void eval_affine(std::vector<double>& scale, std::vector<double>& shift) const;
  // The tensors of an op that normalizes with the batch's statistics (ops::channel_mix_train),
  // the batch counted as training forward counts it (not while recomputing: the first run did).
  ops::BatchNormArgs batch_args();
  Tensor &weight, &bias, &running_mean, &running_var;
  int64_t num_batches_tracked = 0;

 private:
  void collect_extra(const std::string& prefix, StateDict& out) const override;
  bool load_extra(const std::string& key, const Tensor& t) override;
  double momentum_, eps_;
};

class ChannelLayerNorm : public NormLayer {
 public:
  explicit ChannelLayerNorm(int64_t channels, double eps = 1e-5);
  Tensor forward(const Tensor& x) override { return ops::layer_norm(x, weight, bias, eps_); }
  Tensor &weight, &bias;

 private:
  double eps_;
};

std::unique_ptr<NormLayer> make_norm(int64_t channels, bool layer_norm);

class Conv1x1 : public Module {
  Tensor none_;  // the bias of a conv built without one (undefined); declared first

 public:
  // spatial_dims: 1 for Conv1d (weight [Co, Ci, 1]), 2 for Conv2d ([Co, Ci, 1, 1]).
  Conv1x1(int64_t in, int64_t out, bool bias, int spatial_dims, Generator& init);
  Tensor forward(const Tensor& x) const { return ops::conv1x1(x, weight, bias); }
  Tensor& weight;
  Tensor& bias;  // undefined when built without bias
};

class DepthwiseConv3x3 : public Module {
 public:
  DepthwiseConv3x3(int64_t channels, Generator& init);
  Tensor forward(const Tensor& x) const { return ops::conv_dw3x3(x, weight, bias); }
  Tensor &weight, &bias;  // [C, 1, 3, 3], [C]
};

class LayerScale : public Module {
 public:
  LayerScale(int64_t channels, Generator& init);
  Tensor forward(const Tensor& x) const { return ops::channel_scale(x, weight); }
  Tensor& weight;  // [C, 1, 1]
};

struct DropPath {
  double p = 0.0;
  Tensor forward(const Tensor& x, bool training, Generator& rng) const {
    return ops::drop_path(x, p, training, rng);
  }
  // The per-sample factors forward would draw (empty: all 1), for ops::scaled_residual.
  std::vector<double> factors(int64_t batch, bool training, Generator& rng) const {
    return ops::drop_path_factors(batch, p, training, rng);
  }
};

}  // namespace waffle
