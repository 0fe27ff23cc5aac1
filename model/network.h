// The WaffleAndRange / WaffleIron network of SPEC section 3, built only from engine ops, with
// parameters named exactly like the authors' PyTorch state dict (SPEC section 4).
// Inputs (NetworkInput): feats [B, 5, N], cells [B, P, N] int32 (one row per projection, in
// config order), occupied [B, N] (1 real point, 0 padding), neighbors [B, K+1, N] int32 (row 0
// = the point itself). Output: logits [B, classes, N].
#pragma once
#include <array>
#include <functional>
#include <memory>
#include <vector>

#include "engine/ops.h"
#include "engine/random.h"
#include "layers/layers.h"
#include "model/block_times.h"
#include "model/config.h"

namespace waffle {

struct NetworkInput {
  Tensor feats, cells, occupied, neighbors;
};

// What every layer of one forward reuses, computed once: per projection the cell index and
// the per-point weight occupied / (occupied points in the cell + 1e-6); neighbour indices.
struct PreparedInput {
  std::vector<Tensor> cell_idx;     // P x [B, N] int32
  std::vector<Tensor> cell_weight;  // P x [B, N] f32
  std::vector<ops::ScatterPlan> plans;  // P: the cell index sorted by cell, built once per forward
  Tensor nbr_idx;                   // [B, N*K] int32: neighbour k of point n at n*K + k
  int64_t B = 0, N = 0, K = 0;
};
// Validates shapes, dtypes and index ranges against the config (clear errors), on any device.
PreparedInput prepare_input(const NetworkInput& in, const ModelConfig& cfg);

// The embedding's output: tokens in the trunk's layout and storage, and the local features
// for the head's skip ([B, F, N] f32).
struct Embedded {
  Tensor tokens, local;
};

// A module that only names its children ("conv2.1", "mlp.0", "spatial_mix.7").
class Group : public Module {
 public:
  template <class M>
  M& add(const std::string& name, std::unique_ptr<M> m) { return child(name, std::move(m)); }
};

class Embedding : public Module {
 public:
  Embedding(int64_t in, int64_t channels, Generator& init);
  // Returns tokens (in `layout`: [B, F, N] or [B, N, F]; a transposed view unless folded on
  // CUDA, where the final conv writes them so) and the local (max over neighbours) features
  // [B, F, N]. recompute: the neighbourhood branch keeps none of its [B, F, N, K] intermediates
  // (engine/checkpoint.h). half_products: the folded branch's second product in fp16 (the CUDA
  // fp16 trunk; where the shapes allow it, see kernels::cuda::edge_conv_f16_supported).
  std::pair<Tensor, Tensor> forward(const Tensor& feats, const PreparedInput& p, bool recompute = false,
                                    bool half_products = false,
                                    ops::TokenLayout layout = ops::TokenLayout::ChannelsFirst);
  void fold();

 private:
  void on_to(Device d) override;
  Tensor neighbourhood(const Tensor& x, const Tensor& nbr_idx, int64_t B, int64_t N, int64_t K);
  BatchNorm *norm_, *bn_rel_, *bn_hidden_;  // norm, conv2.0, conv2.2
  Conv1x1 *conv1_, *conv_rel_, *conv_out_, *final_;  // conv1, conv2.1, conv2.4, final
  bool folded_ = false;
  Tensor folded_w_, folded_b_;  // BN(5) -> conv -> BN(F) as one conv, on raw differences
  Tensor half_w2_;              // conv_out_'s weight in f16, for half_products
  Tensor final_point_w_, final_local_w_, final_b_;  // the final conv with conv1 folded in
};

// How a training block runs: Fused, each mix as one op that keeps only its input and its hidden
// layer or grid cells for backward (ops::channel_mix_train; ops::spatial_mix_train with
// BatchNorm, or ops::grid_filter with the residual folded in under LayerNorm); Unfused, as
// separate ops (the same values, more memory).
// Auto is Fused on CUDA (H100, L48 B4 --tf32: 197.3 against 233.4 ms a step, 16.2 against 27.5
// GB) and Unfused on the CPU, where the fused channel mix forms its branch and xhat again in
// backward (L12 B1 step 4.29-4.42 s against 3.82-4.12 s, 1581 against 2332 MiB; bench/RESULTS.md).
enum class TrainingFusion { Auto, Fused, Unfused };
inline bool fuses(TrainingFusion f, Device d) {
  return f == TrainingFusion::Fused || (f == TrainingFusion::Auto && d == Device::CUDA);
}

class ChannelMix : public Module {
 public:
  ChannelMix(int64_t channels, double drop, bool layer_norm, Generator& init);
  // tokens [B, F, N], or [B, N, F] with TokenLayout::ChannelsLast (only when fused()).
  // gathered (fused, channels-last, no gradient): tokens are the spatial mix's input and its
  // output is made from them and the gathered grid (ops::channel_mlp's gathered residual).
  Tensor forward(const Tensor& tokens, Generator& rng, ops::TokenLayout layout = ops::TokenLayout::ChannelsFirst,
                 const ops::GatheredResidual* gathered = nullptr);
  void fold();
  // Whether forward is one ops::channel_mlp (folded, BatchNorm, eval).
  bool fused() const { return norm_folded_ && folded_ && !training(); }
  // In training with BatchNorm, fused: one ops::channel_mix_train (the same values as the
  // unfused ops, which keep three more [B, F, N] tensors for backward).
  void set_training_fusion(TrainingFusion f) { fusion_ = f; }

 protected:
  void on_to(Device d) override;

 private:
  // The fused op's w1, b1, w2, b2 (the f16 copies for f16 tokens).
  std::array<Tensor, 4> mlp(bool half) const {
    return half ? std::array<Tensor, 4>{half_w1_, half_b1_, half_w2_, half_b2_}
                : std::array<Tensor, 4>{fc1_->weight, fc1_->bias, fc2_->weight, fc2_->bias};
  }
  NormLayer* norm_;
  Conv1x1 *fc1_, *fc2_;  // mlp.0, mlp.2
  LayerScale* scale_;
  DropPath drop_;
  bool folded_ = false, norm_folded_ = false;
  TrainingFusion fusion_ = TrainingFusion::Auto;
  Tensor half_w1_, half_b1_, half_w2_, half_b2_;  // f16 copies of the folded products, for f16 tokens
  // The TF32 wgmma kernel's copy of the folded w1 and w2 (ops::tf32_mlp_weights), made at the
  // first fused TF32 forward of f32 CUDA tokens, dropped by fold and on_to (not remade each call).
  Tensor tf32_weights_;
  bool tf32_weights_tried_ = false;  // (undefined where that kernel does not serve)
};

class SpatialMix : public Module {
 public:
  SpatialMix(int64_t channels, Projection proj, double drop, bool layer_norm, Generator& init);
  // tokens [B, C, N], or [B, N, C] with TokenLayout::ChannelsLast (only when fused()).
  Tensor forward(const Tensor& tokens, const ops::ScatterPlan& plan, const Tensor& cell_weight, Generator& rng,
                 ops::TokenLayout layout = ops::TokenLayout::ChannelsFirst);
  // Channels-last tokens [B, N, C] (fused, no gradient) -> the filtered grid [B, H * W, C] that
  // forward gathers from (ops::spatial_mix_grid), for the channel mix's gathered residual.
  Tensor filtered_grid(const Tensor& tokens, const ops::ScatterPlan& plan, const Tensor& cell_weight) const;
  void fold();
  // Whether forward is one ops::spatial_mix (folded, BatchNorm, eval).
  bool fused() const { return folded_ && norm_scale_.defined() && !training(); }
  // Unfused, the grid branch runs as ops::grid_filter (its touched cells only) or through the
  // dense ops over whole grids (scatter_add, conv_dw3x3, relu, conv_dw3x3, gather): the same
  // values (tests/test_grid_filter.cpp). Auto: grid_filter for planes of 16,384 cells or more,
  // the dense ops for smaller ones (forward + backward of the XY plane and of the crowded 250 x 12
  // XZ plane: CPU F = 32 13.3 against 16.9 ms and 5.05 against 4.25; H100 F = 256 0.83 against
  // 1.30 ms and 0.66 against 0.47; the L48 B4 TF32 training step 211 against 261 ms). In the
  // fused training blocks (ops::spatial_mix_train) Auto takes grid_filter for every plane: it
  // folds BatchNorm and the residual in too (H100 XZ plane at B 4 x 20,000: 0.78 against 1.46 ms).
  enum class GridBranch { Auto, Sparse, Dense };
  void set_grid_branch(GridBranch g) { grid_branch_ = g; }
  // Fused (on the sparse branch): LayerScale, DropPath and the residual inside grid_filter.
  void set_training_fusion(TrainingFusion f) { fusion_ = f; }

 protected:
  void on_to(Device d) override;

 private:
  NormLayer* norm_;
  DepthwiseConv3x3 *dw1_, *dw2_;  // ffn.0, ffn.2
  LayerScale* scale_;
  Projection proj_;
  DropPath drop_;
  bool folded_ = false;
  GridBranch grid_branch_ = GridBranch::Auto;
  TrainingFusion fusion_ = TrainingFusion::Auto;
  Tensor norm_scale_, norm_shift_;  // folded BatchNorm as x * scale + shift (BatchNorm models)
};

class Segmenter : public Module {
 public:
  explicit Segmenter(const ModelConfig& cfg, uint64_t seed = 0);
  // times: when given, filled with the time of each block (the device is synchronized between blocks).
  Tensor forward(const NetworkInput& in, BlockTimes* times = nullptr);
  // Inference folding ("compress"): BatchNorms feeding linear layers and every LayerScale are
  // folded into the convolutions (in double, rounded once). Eval only; not reversible.
  void fold();
  bool folded() const { return folded_; }
  // Training with activation recomputation (engine/checkpoint.h): each mix block and the
  // embedding's neighbourhood branch keep only their inputs and run again in backward. Same
  // gradients and updates, a fraction of the memory, about one more forward of time.
  void set_recompute(bool on) { recompute_ = on; }
  bool recompute() const { return recompute_; }
  // The layout of the mixes' tokens when every block is fused (folded BatchNorm models in eval).
  // Auto: channels-last on CUDA (kernels/fused_last.h: coalesced scatters and gathers, the
  // biases in cuBLASLt's epilogues), channels-first on the CPU (whose kernels are tuned for it).
  // The others force a layout on either device (tests compare them).
  enum class TrunkLayout { Auto, ChannelsFirst, ChannelsLast };
  void set_trunk_layout(TrunkLayout l) { trunk_layout_ = l; }
  // Every mix's training form (TrainingFusion).
  void set_training_fusion(TrainingFusion f) {
    for (ChannelMix* c : channel_) c->set_training_fusion(f);
    for (SpatialMix* s : spatial_) s->set_training_fusion(f);
  }
  // Every spatial mix's grid branch (SpatialMix::GridBranch).
  void set_grid_branch(SpatialMix::GridBranch g) {
    for (SpatialMix* s : spatial_) s->set_grid_branch(g);
  }
  // fp16 storage for the channels-last trunk on CUDA (Precision::FP16): the tokens, grids and
  // hidden layers in f16, the arithmetic in fp32. No effect elsewhere.
  void set_cuda_trunk_f16(bool on) { trunk_f16_ = on; }
  const ModelConfig& config() const { return cfg_; }
  Generator& rng() { return rng_; }

 private:
  ModelConfig cfg_;
  Generator rng_;
  Embedding* embed_;
  std::vector<SpatialMix*> spatial_;
  std::vector<ChannelMix*> channel_;
  Conv1x1* classif_;
  bool folded_ = false, recompute_ = false, trunk_f16_ = false;
  TrunkLayout trunk_layout_ = TrunkLayout::Auto;
  // Whether this forward runs the mixes channels-last (see set_trunk_layout), in fp16 storage.
  bool trunk_last(Device d) const;
  bool trunk_f16(Device d) const;
  Embedded embed(const Tensor& feats, const PreparedInput& p);
  // block(x, rng), through checkpoint() when recomputing in training (random draws replayed).
  Tensor run_block(const char* name, std::function<Tensor(const Tensor&, Generator&)> block, const Tensor& x);
};

}  // namespace waffle
