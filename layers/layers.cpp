// Building-block modules (see layers/layers.h).
#include "layers/layers.h"

#include <cmath>

#include "engine/checkpoint.h"

namespace waffle {
namespace {
Tensor uniform_init(const Shape& s, int64_t fan_in, Generator& g) {
  const double bound = 1.0 / std::sqrt(static_cast<double>(fan_in));
  return rand_uniform(s, -bound, bound, g);
}
}  // namespace

BatchNorm::BatchNorm(int64_t c, double momentum, double eps)
    : weight(param("weight", Tensor::full({c}, 1.0))),
      bias(param("bias", Tensor::zeros({c}))),
      running_mean(buffer("running_mean", Tensor::zeros({c}))),
      running_var(buffer("running_var", Tensor::full({c}, 1.0))),
      momentum_(momentum),
      eps_(eps) {}

Tensor BatchNorm::forward(const Tensor& x) {
  if (training() && recomputing()) {  // the first run of the block already updated the statistics
    Tensor none;
    return ops::batch_norm(x, weight, bias, none, none, true, momentum_, eps_);
  }
  if (training()) ++num_batches_tracked;
  return ops::batch_norm(x, weight, bias, running_mean, running_var, training(), momentum_, eps_);
}

ops::BatchNormArgs BatchNorm::batch_args() {
  ops::BatchNormArgs a{weight, bias, running_mean, running_var, momentum_, eps_};
  if (recomputing())
    a.running_mean = a.running_var = Tensor();
  else
    ++num_batches_tracked;
  return a;
}

void BatchNorm::eval_affine(std::vector<double>& scale, std::vector<double>& shift) const {
  auto w = weight.to(DType::F64).to_vector<double>(), b = bias.to(DType::F64).to_vector<double>();
  auto m = running_mean.to(DType::F64).to_vector<double>();
  auto v = running_var.to(DType::F64).to_vector<double>();
  scale.resize(w.size());
  shift.resize(w.size());
  for (size_t c = 0; c < w.size(); ++c) {
    scale[c] = w[c] / std::sqrt(v[c] + eps_);
    shift[c] = b[c] - m[c] * scale[c];
  }
}

void BatchNorm::collect_extra(const std::string& prefix, StateDict& out) const {
  out.emplace_back(prefix + "num_batches_tracked", Tensor::from_vector(std::vector<int64_t>{num_batches_tracked}, {}));
}
bool BatchNorm::load_extra(const std::string& key, const Tensor& t) {
  if (key != "num_batches_tracked") return false;
  WAFFLE_CHECK(t.numel() == 1 && is_index(t.dtype()), "BatchNorm: num_batches_tracked must be one "
                                                      "integer, got ", t.describe());
  num_batches_tracked = static_cast<int64_t>(t.item());
  return true;
}

ChannelLayerNorm::ChannelLayerNorm(int64_t c, double eps)
    : weight(param("weight", Tensor::full({c}, 1.0))), bias(param("bias", Tensor::zeros({c}))), eps_(eps) {}

std::unique_ptr<NormLayer> make_norm(int64_t channels, bool layer_norm) {
  if (layer_norm) return std::make_unique<ChannelLayerNorm>(channels);
  return std::make_unique<BatchNorm>(channels);
}

Conv1x1::Conv1x1(int64_t in, int64_t out, bool with_bias, int spatial_dims, Generator& g)
    : weight(param("weight", uniform_init(spatial_dims == 1 ? Shape{out, in, 1} : Shape{out, in, 1, 1}, in, g))),
      bias(with_bias ? param("bias", uniform_init({out}, in, g)) : none_) {}

DepthwiseConv3x3::DepthwiseConv3x3(int64_t c, Generator& g)
    : weight(param("weight", uniform_init({c, 1, 3, 3}, 9, g))), bias(param("bias", uniform_init({c}, 9, g))) {}

LayerScale::LayerScale(int64_t c, Generator& g) : weight(param("weight", uniform_init({c, 1, 1}, 1, g))) {}

}  // namespace waffle
