// Training of the segmenter with the authors' recipe (SPEC section 5), on CPU or one GPU.
//   loss     cross-entropy (ignore 255, mean over the valid points of the batch)
//            + cfg.train.lovasz x Lovasz-softmax on the softmax probabilities
//   AdamW    lr / weight decay from the config, betas 0.9 / 0.999, eps 1e-8, every parameter
//            (PyTorch's AdamW: decay applies to all of them, norms and biases included)
//   schedule per iteration: lr(i) = base * i / W for i < W (W = warm-up epochs x steps per
//            epoch), then min + (base - min) * (1 + cos(pi * (i - W) / (T - W))) / 2, T = the
//            last epoch x steps per epoch: the authors' LambdaLR(WarmupCosine); step i uses lr(i)
//   mixing   instance CutMix / PolarMix when the config or --mix asks (SemanticKITTI only):
//            the instance bank is cut from the training set when the trainer starts
//   model    training mode: BatchNorm batch statistics (running statistics updated), DropPath
//            with the config's drop (the model's own generator)
//   validation every N epochs on whole scans (eval mode), predictions up-sampled to every
//            original point (the authors' protocol): per-class IoU and mIoU
//   checkpoints RUN_DIR/last.safetensors after every epoch and when a run stops early; the
//            best validation mIoU also as RUN_DIR/best.safetensors; written atomically. They
//            hold "net.*" (the state dict), "adamw.m.*" / "adamw.v.*" and in the metadata the
//            step, epoch, batch, best mIoU, seed and the model generator's state, so that
//            --resume continues bit for bit. RUN_DIR/model.safetensors and best_model.safetensors
//            are the plain weights (format waffle-weights-1, config inside) for `waffle segment`.
//   metrics  RUN_DIR/metrics.csv: step,epoch,loss,ce,lovasz,lr,points_per_s,val_miou (one row
//            per step; validation rows carry only step, epoch and val_miou); per-class IoU of
//            every validation in RUN_DIR/val_iou.csv.
// A NaN or Inf loss stops the run (before the update) with an Error naming the step; the last
// checkpoint written before it is left as it was.
// Shapes: logits [B, C, N], labels [B, N] int32 (255 = ignored, also for padding).
#pragma once
#include <cstdint>
#include <cstdio>
#include <functional>
#include <memory>
#include <string>
#include <vector>

#include "engine/state_dict.h"
#include "model/config.h"
#include "model/metrics.h"
#include "model/dataset.h"
#include "model/loader.h"
#include "model/network.h"

namespace waffle::model {

struct Schedule {
  double base_lr = 2e-3, min_lr = 1e-5;
  int64_t warmup = 0, total = 1;  // iterations
  double lr(int64_t iteration) const;
};
// epochs > 0 replaces the config's max_epoch (warm-up scaled by the same factor).
Schedule make_schedule(const TrainConfig& t, int64_t steps_per_epoch, int64_t epochs = 0);

struct LossParts {
  Tensor total, ce, lovasz;  // 0-d
};
LossParts segmentation_loss(const Tensor& logits, const Tensor& labels, double lovasz_weight);


struct TrainOptions {
  std::string out_dir = "runs/train";
  Device device = Device::CPU;
  int64_t epochs = 0;      // 0: the config's max_epoch
  int64_t max_steps = 0;   // 0: no limit; else stop (with a checkpoint) after this many steps
  int64_t batch_size = 0;  // 0: the config's
  int workers = -1;        // -1: the config's num_workers
  bool resume = false;     // continue from out_dir/last.safetensors
  uint64_t seed = 0;
  int64_t val_every = 1;   // epochs; 0: never
  std::string init_weights;
  bool augment = true;     // false: no augmentation, no random voxel point or crop centre
  // Scene mixing (model/mix.h): "" = the config's augmentations.instance_cutmix (CutMix and
  // PolarMix) / polarmix; else none, cutmix, polarmix or both. SemanticKITTI only.
  std::string mix;
  bool shuffle = true;     // false: scans in dataset order every epoch
  bool tf32 = false;       // TF32 tensor cores for matrix products on the GPU
  bool recompute = false;  // activation recomputation (Segmenter::set_recompute)
  // The spatial mixes' grid branch: "auto", "sparse" (ops::grid_filter) or "dense" (see
  // SpatialMix::GridBranch).
  std::string grid = "auto";
  // The blocks' training form: "auto", "on" or "off" (TrainingFusion: Auto, Fused, Unfused).
  std::string fusion = "auto";
  bool progress = true;    // progress line on stderr
  bool quiet = false;      // no per-epoch lines on stdout either
  // Called before each step with the 0-based step number (tests; `waffle train --profile-ops`).
  std::function<void(int64_t, Segmenter&)> before_step;
};

struct TrainState {
  int64_t step = 0;            // optimizer steps done
  int64_t epoch = 0, batch = 0;  // position of the next batch
  double best_miou = -1, last_miou = -1;  // in [0, 1]; -1: no validation yet
};

struct StepResult {
  double loss = 0, ce = 0, lovasz = 0, lr = 0;
  int64_t points = 0;
};

class Trainer {
 public:
  // `val` may be null (no validation). Datasets must outlive the trainer.
  Trainer(const ModelConfig& cfg, TrainOptions opt, const Dataset& train, const Dataset* val);
  ~Trainer();

  TrainState run();
  // One optimizer step on a batch (forward, loss, backward, AdamW); advances state().step.
  StepResult train_step(const ReadyBatch& batch);
  IoU validate();

  void save_checkpoint(const std::string& path);
  void load_checkpoint(const std::string& path);
  void save_weights(const std::string& path) const;  // plain weights + config, for segment

  Segmenter& model() { return *net_; }
  const TrainState& state() const { return state_; }
  const Schedule& schedule() const { return sched_; }
  int64_t steps_per_epoch() const { return per_epoch_; }
  // Parameters, then "adamw.m.*" / "adamw.v.*" moments (CPU copies), for tests.
  StateDict optimizer_state() const;

 private:
  LoaderOptions loader_options(bool train) const;
  void prepare_mix();  // checks, and the CutMix instance bank
  void write_metrics_row(const std::string& row);
  void write_val_iou(const IoU& iou);
  void open_metrics();
  void end_of_epoch();
  static std::string fmt(double v);  // "%.9g"

  ModelConfig cfg_;
  TrainOptions opt_;
  const Dataset& train_;
  const Dataset* val_;
  PreprocessConfig prep_;
  AugmentConfig aug_;
  std::shared_ptr<const InstanceBank> bank_;  // CutMix only
  std::unique_ptr<Segmenter> net_;
  std::vector<std::pair<std::string, Tensor*>> params_;
  std::vector<Tensor> m_, v_;
  int64_t per_epoch_ = 0, max_epoch_ = 0, batch_size_ = 1;
  Schedule sched_;
  TrainState state_;
  int64_t last_saved_step_ = -1;  // step of the last checkpoint written or loaded
  std::FILE* metrics_ = nullptr;
};

}  // namespace waffle::model
