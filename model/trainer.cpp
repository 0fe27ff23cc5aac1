// The training loop: schedule, loss, AdamW steps, validation, the run's control flow (see
// model/trainer.h). Checkpoints and metrics files are in model/trainer_files.cpp.
#include "model/trainer.h"

#include <algorithm>
#include <chrono>
#include <cmath>
#include <cstdio>
#include <filesystem>

#include "engine/autograd.h"
#include "engine/ops.h"
#include "engine/precision.h"
#include "engine/storage.h"
#include "kernels/device.h"
#include "model/augment.h"
#include "model/pipeline.h"

namespace waffle::model {
namespace fs = std::filesystem;
using Clock = std::chrono::steady_clock;

namespace {

constexpr double kPi = 3.14159265358979323846;

std::string duration_text(double s) {
  if (!(s >= 0) || s > 1e8) return "?";
  const int64_t t = int64_t(s + 0.5);
  char b[32];
  if (t >= 3600) std::snprintf(b, sizeof b, "%lldh%02lldm", (long long)(t / 3600), (long long)(t % 3600 / 60));
  else if (t >= 60) std::snprintf(b, sizeof b, "%lldm%02llds", (long long)(t / 60), (long long)(t % 60));
  else std::snprintf(b, sizeof b, "%llds", (long long)t);
  return b;
}

NetworkInput to_input(const BatchTensors& t) { return {t.features, t.cells, t.occupied, t.neighbors}; }

}  // namespace

double Schedule::lr(int64_t i) const {
  if (i < warmup) return base_lr * double(i) / double(warmup);
  if (total <= warmup) return base_lr;
  // The authors' WarmupCosine factor, multiplied by the base rate (LambdaLR).
  const double fmin = min_lr / base_lr;
  const double t = double(i - warmup) / double(total - warmup) * kPi;
  return base_lr * (fmin + 0.5 * (1.0 - fmin) * (1.0 + std::cos(t)));
}

Schedule make_schedule(const TrainConfig& t, int64_t steps_per_epoch, int64_t epochs) {
  WAFFLE_CHECK(steps_per_epoch > 0, "schedule: ", steps_per_epoch, " steps per epoch");
  WAFFLE_CHECK(t.lr > 0 && t.min_lr >= 0 && t.max_epoch > 0 && t.epoch_warmup >= 0, "schedule: optim.lr ", t.lr,
               ", scheduler.min_lr ", t.min_lr, ", max_epoch ", t.max_epoch, ", epoch_warmup ", t.epoch_warmup,
               " (need lr > 0, min_lr >= 0, max_epoch > 0, epoch_warmup >= 0)");
  Schedule s;
  s.base_lr = t.lr;
  s.min_lr = t.min_lr;
  const int64_t e = epochs > 0 ? epochs : t.max_epoch;
  const double warm_epochs = epochs > 0 ? double(t.epoch_warmup) * double(epochs) / double(t.max_epoch)
                                        : double(t.epoch_warmup);
  s.total = e * steps_per_epoch;
  s.warmup = std::min<int64_t>(s.total, int64_t(std::llround(warm_epochs * double(steps_per_epoch))));
  return s;
}

LossParts segmentation_loss(const Tensor& logits, const Tensor& labels, double lovasz_weight) {
  LossParts p;
  p.ce = ops::cross_entropy(logits, labels, 255);
  if (lovasz_weight == 0) {
    NoGradGuard ng;  // still reported
    p.lovasz = ops::lovasz_softmax(ops::softmax(logits), labels, 255);
    p.total = p.ce;
    return p;
  }
  p.lovasz = ops::lovasz_softmax(ops::softmax(logits), labels, 255);
  p.total = ops::add(p.ce, lovasz_weight == 1 ? p.lovasz : ops::scale(p.lovasz, lovasz_weight));
  return p;
}


Trainer::Trainer(const ModelConfig& cfg, TrainOptions opt, const Dataset& train, const Dataset* val)
    : cfg_(cfg), opt_(std::move(opt)), train_(train), val_(val) {
  if (!opt_.mix.empty()) {  // validated and spelled as checkpoints record it
    MixConfig m;
    m.set_mode(opt_.mix);
    opt_.mix = m.mode();
  }
  prep_ = preprocess_config(cfg_);
  aug_ = AugmentConfig::from_yaml(cfg_.yaml.empty() ? std::string("{}") : cfg_.yaml, "config");
  if (!aug_.from_config) aug_ = AugmentConfig::recipe();  // no section: SPEC 5's recipe
  WAFFLE_CHECK(train_.classes() == cfg_.classes, "train: the dataset has ", train_.classes(),
               " classes but the config's classif.nb_class is ", cfg_.classes);
  batch_size_ = opt_.batch_size > 0 ? opt_.batch_size : cfg_.train.batch_size;
  WAFFLE_CHECK(train_.size() >= batch_size_, "train: ", train_.size(), " training scans cannot fill a batch of ",
               batch_size_, " (the last partial batch of an epoch is dropped)");
  per_epoch_ = train_.size() / batch_size_;
  max_epoch_ = opt_.epochs > 0 ? opt_.epochs : cfg_.train.max_epoch;
  sched_ = make_schedule(cfg_.train, per_epoch_, opt_.epochs);

  net_ = std::make_unique<Segmenter>(cfg_, opt_.seed);
  const std::string last = (fs::path(opt_.out_dir) / "last.safetensors").string();
  if (!opt_.resume && !opt_.init_weights.empty()) {
    std::string yaml;
    StateDict w = load_weights(opt_.init_weights, &yaml), net;
    for (auto& [k, t] : w)  // a training checkpoint: take its network
      if (k.rfind("net.", 0) == 0) net.emplace_back(k.substr(4), t);
    net_->load_state_dict(net.empty() ? w : net, opt_.init_weights);
  }
  net_->to(opt_.device);
  net_->set_requires_grad(true);
  net_->train(true);
  net_->set_recompute(opt_.recompute);
  WAFFLE_CHECK(opt_.grid == "auto" || opt_.grid == "sparse" || opt_.grid == "dense", "train: grid branch '",
               opt_.grid, "'; use auto, sparse or dense");
  net_->set_grid_branch(opt_.grid == "sparse"  ? SpatialMix::GridBranch::Sparse
                        : opt_.grid == "dense" ? SpatialMix::GridBranch::Dense
                                               : SpatialMix::GridBranch::Auto);
  WAFFLE_CHECK(opt_.fusion == "auto" || opt_.fusion == "on" || opt_.fusion == "off", "train: fusion '", opt_.fusion,
               "'; use auto, on or off");
  net_->set_training_fusion(opt_.fusion == "on"    ? TrainingFusion::Fused
                            : opt_.fusion == "off" ? TrainingFusion::Unfused
                                                   : TrainingFusion::Auto);
  params_ = net_->named_parameters();
  for (auto& [name, p] : params_) {
    m_.push_back(Tensor::zeros(p->shape(), p->dtype(), opt_.device));
    v_.push_back(Tensor::zeros(p->shape(), p->dtype(), opt_.device));
  }
  if (opt_.resume) {
    WAFFLE_CHECK(fs::exists(last), "train --resume: no checkpoint ", last, " (start the run without --resume)");
    load_checkpoint(last);  // may restore opt_.mix
  } else {
    WAFFLE_CHECK(!fs::exists(last), "train: ", opt_.out_dir, " already holds a run (", last,
                 "); pass --resume to continue it or choose another --out");
  }
  if (!opt_.mix.empty()) aug_.mix.set_mode(opt_.mix);
  opt_.mix = aug_.mix.mode();  // what the checkpoints record
  if (opt_.augment && aug_.mix.any()) prepare_mix();
}

void Trainer::prepare_mix() {
  WAFFLE_CHECK(train_.kind() == DatasetKind::SemanticKitti, "train: instance CutMix / PolarMix (the config's "
               "augmentations.instance_cutmix, or --mix ", aug_.mix.mode(), ") are implemented for SemanticKITTI "
               "only, as in the authors' code; set instance_cutmix: False or pass --mix none for ",
               dataset_kind_name(train_.kind()));
  for (int c : aug_.mix.classes)
    WAFFLE_CHECK(c < cfg_.classes, "train: augmentations.instance_classes names class ", c, " but the config has ",
                 cfg_.classes, " classes");
  if (!aug_.mix.cutmix) return;
  const auto t0 = Clock::now();
  const int threads = std::max(1, int(opt_.workers >= 0 ? opt_.workers : cfg_.train.num_workers));
  if (!opt_.quiet) {
    std::printf("instance CutMix: cutting the instances of the %lld training scans...\n", (long long)train_.size());
    std::fflush(stdout);
  }
  auto progress = [&](int64_t done) {
    if (opt_.progress && (done % 200 == 0 || done == train_.size())) {
      std::fprintf(stderr, "\rinstance bank: %lld/%lld scans", (long long)done, (long long)train_.size());
      if (done == train_.size()) std::fprintf(stderr, "\n");
    }
  };
  auto bank = std::make_shared<InstanceBank>(build_instance_bank(train_, aug_.mix, threads, progress));
  if (!opt_.quiet) {
    std::string per;
    for (size_t s = 0; s < bank->classes.size(); ++s)
      per += str(s ? ", " : "", train_.class_name(bank->classes[s]), " ", bank->by_class[s].size());
    std::printf("instance bank: %lld instances (%s), %.1f MiB, in %.1f s%s\n", (long long)bank->instances(),
                per.c_str(), bank->total_points() * 16.0 / 1048576.0,
                std::chrono::duration<double>(Clock::now() - t0).count(),
                bank->dropped ? str("; ", bank->dropped, " left out to stay within the point budget").c_str() : "");
    if (bank->instances() == 0)
      std::fprintf(stderr, "waffle train: warning: no instance of the mixed classes in the training set: CutMix "
                           "pastes nothing\n");
    std::fflush(stdout);
  }
  bank_ = std::move(bank);
}

Trainer::~Trainer() {
  if (metrics_) std::fclose(metrics_);
}

LoaderOptions Trainer::loader_options(bool train) const {
  LoaderOptions o;
  o.batch_size = train ? batch_size_ : 1;
  o.workers = int(opt_.workers >= 0 ? opt_.workers : cfg_.train.num_workers);
  o.train = train;
  o.shuffle = opt_.shuffle;
  o.random_data = opt_.augment;
  o.max_points = cfg_.train.max_points;
  if (opt_.augment) {
    o.augment = aug_;
    o.bank = bank_;
  }
  o.seed = opt_.seed;
  return o;
}

StepResult Trainer::train_step(const ReadyBatch& rb) {
  MatmulPrecisionGuard mp(opt_.tf32 ? MatmulPrecision::TF32 : MatmulPrecision::Strict);
  const Device dev = opt_.device;
  BatchTensors bt = batch_to_tensors(rb.batch, dev);
  Tensor labels = Tensor::from_vector(rb.labels, {rb.batch.batch, rb.batch.n_max}, dev);
  net_->train(true);
  for (auto& [name, p] : params_) p->zero_grad();
  Tensor logits = net_->forward(to_input(bt));
  LossParts L = segmentation_loss(logits, labels, cfg_.train.lovasz);
  StepResult r;
  r.loss = L.total.item();
  r.ce = L.ce.item();
  r.lovasz = L.lovasz.item();
  r.lr = sched_.lr(state_.step);
  r.points = rb.points();
  if (!std::isfinite(r.loss)) {
    std::string scans;
    for (int64_t s : rb.scans) scans += (scans.empty() ? "" : ", ") + train_.entry(s).name;
    throw Error(str("training stopped: the loss is ", r.loss, " (cross-entropy ", r.ce, ", Lovasz ", r.lovasz,
                    ") at step ", state_.step, " (epoch ", rb.epoch, ", batch ", rb.index, ": ", scans,
                    "); this step was not applied. The last checkpoint ",
                    last_saved_step_ >= 0 ? str("(step ", last_saved_step_, ") ") : std::string("(none yet) "),
                    "is kept in ", opt_.out_dir, ". Lower optim.lr or check these scans, then --resume"));
  }
  L.total.backward();
  ops::AdamWParams hp;
  hp.lr = r.lr;
  hp.beta1 = 0.9;
  hp.beta2 = 0.999;
  hp.eps = 1e-8;
  hp.weight_decay = cfg_.train.weight_decay;
  hp.step = state_.step + 1;
  {
    NoGradGuard ng;
    std::vector<ops::AdamWSlot> slots;  // the whole model in one launch
    for (size_t i = 0; i < params_.size(); ++i) {
      Tensor g = params_[i].second->grad();
      if (!g.defined()) continue;  // as torch.optim: a parameter without gradient is not updated
      slots.push_back({params_[i].second, g, &m_[i], &v_[i]});
    }
    ops::adamw_update(slots, hp);
  }
  for (auto& [name, p] : params_) p->zero_grad();
  ++state_.step;
  return r;
}

IoU Trainer::validate() {
  WAFFLE_CHECK(val_ && !val_->empty(), "validate: no validation scans");
  MatmulPrecisionGuard mp(opt_.tf32 ? MatmulPrecision::TF32 : MatmulPrecision::Strict);
  const int C = int(cfg_.classes);
  std::vector<int64_t> conf(size_t(C) * C, 0);
  LoaderOptions lo = loader_options(false);
  Loader loader(*val_, prep_, lo, 0, 0, (val_->size() + lo.batch_size - 1) / lo.batch_size);
  net_->train(false);
  {
    NoGradGuard ng;
    ReadyBatch rb;
    while (loader.next(rb)) {
      Tensor logits = net_->forward(to_input(batch_to_tensors(rb.batch, opt_.device)));
      // The labels as `waffle segment` takes them, on the logits' device: [B, N] back, not [B, C, N].
      const std::vector<int32_t> pred = ops::argmax_channels(logits).to_vector<int32_t>();
      const int64_t N = rb.batch.n_max;
      for (size_t s = 0; s < rb.scans.size(); ++s) {
        const int32_t* ps = pred.data() + s * N;
        const auto& up = rb.upsample[s];
        const auto& lab = rb.full_labels[s];
        for (size_t i = 0; i < lab.size(); ++i)
          if (lab[i] != io::kIgnoreLabel) ++conf[size_t(lab[i]) * C + ps[up[i]]];
      }
    }
  }
  net_->train(true);
  return iou_from_confusion(conf, C);
}

TrainState Trainer::run() {
  open_metrics();
  const int64_t total = max_epoch_ * per_epoch_;
  int64_t end = total;
  if (opt_.max_steps > 0) end = std::min(end, opt_.max_steps);
  if (state_.step >= end) return state_;
  if (!opt_.quiet)
    std::printf("training %s L%lld F%lld (%.3f M parameters) on %lld scans, batch %lld: %lld steps per epoch, "
                "epochs %lld..%lld, steps %lld..%lld, lr %.3g -> %.3g (warm-up %lld steps), %s\n",
                arch_name(cfg_.arch), (long long)cfg_.depth, (long long)cfg_.channels,
                net_->parameter_count() / 1e6, (long long)train_.size(), (long long)batch_size_,
                (long long)per_epoch_, (long long)state_.epoch, (long long)max_epoch_ - 1, (long long)state_.step,
                (long long)end, sched_.base_lr, sched_.min_lr, (long long)sched_.warmup,
                device_name(opt_.device));
  std::fflush(stdout);
  Loader loader(train_, prep_, loader_options(true), state_.epoch, state_.batch, end - state_.step);
  const auto t_run = Clock::now();
  auto t_prev = t_run;
  const int64_t first_step = state_.step;
  double epoch_loss = 0;
  int64_t epoch_steps = 0, epoch_points = 0;
  double epoch_seconds = 0;
  ReadyBatch rb;
  std::vector<double> step_times, wait_times, step_readbacks;  // for the run summary
  reset_peak_memory(opt_.device);
  for (;;) {
    const auto t_wait = Clock::now();
    if (state_.step >= end || !loader.next(rb)) break;
    wait_times.push_back(std::chrono::duration<double>(Clock::now() - t_wait).count());
    WAFFLE_CHECK(rb.epoch == state_.epoch && rb.index == state_.batch, "train: internal error, the loader "
                 "delivered batch ", rb.index, " of epoch ", rb.epoch, " where ", state_.batch, " of ",
                 state_.epoch, " was due");
    if (opt_.before_step) opt_.before_step(state_.step, *net_);
    const int64_t readbacks0 = kernels::cuda::readbacks();  // 0 throughout on the CPU
    StepResult r = train_step(rb);
    step_readbacks.push_back(double(kernels::cuda::readbacks() - readbacks0));
    const auto now = Clock::now();
    const double dt = std::chrono::duration<double>(now - t_prev).count();
    t_prev = now;
    step_times.push_back(dt);
    const double pps = dt > 0 ? double(r.points) / dt : 0.0;
    write_metrics_row(str(state_.step, ",", state_.epoch, ",", fmt(r.loss), ",", fmt(r.ce), ",", fmt(r.lovasz), ",",
                          fmt(r.lr), ",", fmt(pps), ","));
    epoch_loss += r.loss;
    ++epoch_steps;
    epoch_points += r.points;
    epoch_seconds += dt;
    if (opt_.progress) {
      const double elapsed = std::chrono::duration<double>(now - t_run).count();
      const double eta = elapsed / double(state_.step - first_step) * double(end - state_.step);
      const int width = 24, fill = int(width * (state_.batch + 1) / per_epoch_);
      std::fprintf(stderr, "\repoch %lld/%lld [%s%s] %lld/%lld  loss %.4f  lr %.2e  %.1fk pts/s  ETA %s   ",
                   (long long)state_.epoch + 1, (long long)max_epoch_, std::string(size_t(fill), '=').c_str(),
                   std::string(size_t(width - fill), ' ').c_str(), (long long)state_.batch + 1,
                   (long long)per_epoch_, r.loss, r.lr, pps / 1e3, duration_text(eta).c_str());
      std::fflush(stderr);
    }
    if (++state_.batch == per_epoch_) {
      state_.batch = 0;
      ++state_.epoch;
      if (opt_.progress) std::fprintf(stderr, "\n");
      if (!opt_.quiet)
        std::printf("epoch %lld/%lld: mean loss %.4f over %lld steps, %.1fk points/s\n", (long long)state_.epoch,
                    (long long)max_epoch_, epoch_loss / double(epoch_steps), (long long)epoch_steps,
                    epoch_seconds > 0 ? epoch_points / epoch_seconds / 1e3 : 0.0);
      std::fflush(stdout);
      epoch_loss = 0;
      epoch_steps = epoch_points = 0;
      epoch_seconds = 0;
      end_of_epoch();
      t_prev = Clock::now();  // validation and checkpoints are not training throughput
    }
  }
  if (opt_.progress && state_.batch != 0) std::fprintf(stderr, "\n");
  if (!opt_.quiet && !step_times.empty()) {
    auto median = [](std::vector<double> v) {
      if (v.empty()) return 0.0;
      std::nth_element(v.begin(), v.begin() + v.size() / 2, v.end());
      return v[v.size() / 2];
    };
    // The first steps include start-up (allocations, the loader filling its queue).
    const size_t skip = std::min<size_t>(3, step_times.size() - 1);
    std::vector<double> st(step_times.begin() + skip, step_times.end());
    std::vector<double> wt(wait_times.begin() + skip, wait_times.end());
    // Readbacks: the host waiting on the GPU within a step (each drains the GPU's queue).
    std::vector<double> rbs(step_readbacks.begin() + skip, step_readbacks.end());
    std::printf("run: %zu steps in %.1f s; median step %.1f ms (waiting for data %.1f ms), peak %s memory of "
                "tensors %.1f MiB%s\n", step_times.size(),
                std::chrono::duration<double>(Clock::now() - t_run).count(), 1e3 * median(st), 1e3 * median(wt),
                device_name(opt_.device), memory_stats(opt_.device).peak_bytes / 1048576.0,
                opt_.device == Device::CUDA ? str("; ", median(rbs), " GPU readbacks a step").c_str() : "");
  }
  if (last_saved_step_ != state_.step) {  // stopped inside an epoch: keep the resume point
    save_checkpoint((fs::path(opt_.out_dir) / "last.safetensors").string());
    save_weights((fs::path(opt_.out_dir) / "model.safetensors").string());
  }
  std::fflush(stdout);
  return state_;
}

void Trainer::end_of_epoch() {
  const fs::path dir(opt_.out_dir);
  if (val_ && !val_->empty() && opt_.val_every > 0 && state_.epoch % opt_.val_every == 0) {
    const auto t0 = Clock::now();
    IoU iou = validate();
    state_.last_miou = iou.miou;
    write_metrics_row(str(state_.step, ",", state_.epoch - 1, ",,,,,,", fmt(100 * iou.miou)));
    write_val_iou(iou);
    const bool best = iou.miou > state_.best_miou;
    if (best) state_.best_miou = iou.miou;
    if (!opt_.quiet) {
      char best_text[48];
      std::snprintf(best_text, sizeof best_text, " (best %.2f%%)", 100 * state_.best_miou);
      std::printf("validation after epoch %lld (%lld scans, %lld labeled points, %.1f s): mIoU %.2f%%%s\n  IoU %%:",
                  (long long)state_.epoch, (long long)val_->size(), (long long)iou.points,
                  std::chrono::duration<double>(Clock::now() - t0).count(), 100 * iou.miou,
                  best ? " (best so far)" : best_text);
      for (int c = 0; c < int(cfg_.classes); ++c)
        std::printf(" %s %.1f", val_->class_name(c).c_str(), 100 * iou.per_class[size_t(c)]);
      std::printf("\n");
      std::fflush(stdout);
    }
    if (best) {
      save_checkpoint((dir / "best.safetensors").string());
      save_weights((dir / "best_model.safetensors").string());
    }
  }
  save_checkpoint((dir / "last.safetensors").string());
  save_weights((dir / "model.safetensors").string());
  std::fflush(stdout);
}

}  // namespace waffle::model
