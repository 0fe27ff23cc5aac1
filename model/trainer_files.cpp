// The trainer's files: checkpoints (save / load for --resume), plain weights, metrics.csv and
// val_iou.csv (see model/trainer.h for their content).
#include <cmath>
#include <cstdio>
#include <filesystem>
#include <fstream>
#include <map>
#include <sstream>

#include "io/safetensors.h"
#include "model/trainer.h"

namespace waffle::model {
namespace fs = std::filesystem;

namespace {

constexpr const char* kFormat = "waffle-train-1";
constexpr const char* kMetricsHeader = "step,epoch,loss,ce,lovasz,lr,points_per_s,val_miou";

std::string g17(double v) {
  char b[40];
  std::snprintf(b, sizeof b, "%.17g", v);
  return b;
}

int64_t meta_int(const std::map<std::string, std::string>& m, const std::string& k, const std::string& path) {
  auto it = m.find(k);
  WAFFLE_CHECK(it != m.end(), "checkpoint '", path, "': metadata has no '", k, "'; not a waffle training checkpoint");
  try {
    return std::stoll(it->second);
  } catch (const std::exception&) {
    throw Error(str("checkpoint '", path, "': metadata '", k, "' = '", it->second, "' is not an integer"));
  }
}

// Rows after the checkpoint were made by steps that run again on resume: drop them.
void trim_rows(const fs::path& path, int64_t last_step) {
  if (!fs::exists(path)) return;
  std::ifstream in(path);
  std::string line, kept;
  if (std::getline(in, line)) kept = line + "\n";  // header
  while (std::getline(in, line)) {
    long long step = -1;
    if (std::sscanf(line.c_str(), "%lld", &step) == 1 && step <= last_step) kept += line + "\n";
  }
  in.close();
  std::ofstream out(path, std::ios::trunc);
  out << kept;
}

}  // namespace

std::string Trainer::fmt(double v) {
  char b[40];
  std::snprintf(b, sizeof b, "%.9g", v);
  return b;
}

void Trainer::save_weights(const std::string& path) const {
  io::save_safetensors(path, net_->state_dict(), {{"format", "waffle-weights-1"}, {"config", cfg_.yaml}});
}

void Trainer::save_checkpoint(const std::string& path) {
  StateDict sd;
  for (auto& [k, t] : net_->state_dict()) sd.emplace_back("net." + k, t);
  for (size_t i = 0; i < params_.size(); ++i) {
    sd.emplace_back("adamw.m." + params_[i].first, m_[i]);
    sd.emplace_back("adamw.v." + params_[i].first, v_[i]);
  }
  io::Metadata meta{{"format", kFormat},
                    {"config", cfg_.yaml},
                    {"step", std::to_string(state_.step)},
                    {"epoch", std::to_string(state_.epoch)},
                    {"batch", std::to_string(state_.batch)},
                    {"best_miou", g17(state_.best_miou)},
                    {"last_miou", g17(state_.last_miou)},
                    {"seed", std::to_string(opt_.seed)},
                    {"rng_model", net_->rng().state()},
                    {"steps_per_epoch", std::to_string(per_epoch_)},
                    {"batch_size", std::to_string(batch_size_)},
                    {"train_scans", std::to_string(train_.size())},
                    {"augment", opt_.augment ? "1" : "0"},
                    {"mix", opt_.mix},
                    {"shuffle", opt_.shuffle ? "1" : "0"},
                    {"max_epoch", std::to_string(max_epoch_)}};
  io::save_safetensors(path, sd, meta);
  last_saved_step_ = state_.step;
}

void Trainer::load_checkpoint(const std::string& path) {
  io::SafetensorsFile f = io::load_safetensors(path);
  std::map<std::string, std::string> meta(f.metadata.begin(), f.metadata.end());
  WAFFLE_CHECK(meta.count("format") && meta["format"] == kFormat, "checkpoint '", path, "' is not a waffle "
               "training checkpoint (metadata format '", meta.count("format") ? meta["format"] : "", "', expected ",
               kFormat, "); to start from weights use --init");
  StateDict net;
  std::map<std::string, Tensor> opt;
  for (auto& [k, t] : f.tensors) {
    if (k.rfind("net.", 0) == 0) net.emplace_back(k.substr(4), t);
    else if (k.rfind("adamw.", 0) == 0) opt.emplace(k, t);
    else throw Error(str("checkpoint '", path, "': unexpected tensor '", k, "'"));
  }
  net_->load_state_dict(net, path);
  for (size_t i = 0; i < params_.size(); ++i)
    for (auto [prefix, dst] : {std::pair<std::string, Tensor*>{"adamw.m.", &m_[i]},
                               std::pair<std::string, Tensor*>{"adamw.v.", &v_[i]}}) {
      auto it = opt.find(prefix + params_[i].first);
      WAFFLE_CHECK(it != opt.end(), "checkpoint '", path, "' lacks ", prefix, params_[i].first);
      WAFFLE_CHECK(it->second.shape() == dst->shape() && it->second.dtype() == dst->dtype(), "checkpoint '", path,
                   "': ", it->first, " is ", it->second.describe(), ", expected ", dst->describe());
      dst->copy_(it->second.to(dst->device()));
    }
  const int64_t spe = meta_int(meta, "steps_per_epoch", path), bs = meta_int(meta, "batch_size", path);
  WAFFLE_CHECK(spe == per_epoch_ && bs == batch_size_, "checkpoint '", path, "' was written by a run with ", spe,
               " steps per epoch at batch ", bs, "; this run has ", per_epoch_, " at batch ", batch_size_,
               " (the training set or the batch size changed): resuming would not continue the same run");
  if (meta["config"] != cfg_.yaml && !opt_.quiet)
    std::fprintf(stderr, "waffle train: warning: the config differs from the one the checkpoint was written with\n");
  state_.step = meta_int(meta, "step", path);
  state_.epoch = meta_int(meta, "epoch", path);
  state_.batch = meta_int(meta, "batch", path);
  state_.best_miou = std::stod(meta["best_miou"]);
  state_.last_miou = std::stod(meta["last_miou"]);
  // The data stream and the sampling flags of the run being continued.
  opt_.seed = uint64_t(std::stoull(meta["seed"]));
  opt_.augment = meta["augment"] == "1";
  if (meta.count("mix")) {  // older checkpoints: the config's
    if (!opt_.mix.empty() && opt_.mix != meta["mix"] && !opt_.quiet)
      std::fprintf(stderr, "waffle train: warning: --mix %s ignored: the run being resumed mixes with '%s'\n",
                   opt_.mix.c_str(), meta["mix"].c_str());
    opt_.mix = meta["mix"];
  }
  opt_.shuffle = meta["shuffle"] == "1";
  net_->rng().set_state(meta["rng_model"]);
  last_saved_step_ = state_.step;
}

StateDict Trainer::optimizer_state() const {
  StateDict out;
  for (size_t i = 0; i < params_.size(); ++i) out.emplace_back(params_[i].first, params_[i].second->to(Device::CPU));
  for (size_t i = 0; i < params_.size(); ++i) out.emplace_back("adamw.m." + params_[i].first, m_[i].to(Device::CPU));
  for (size_t i = 0; i < params_.size(); ++i) out.emplace_back("adamw.v." + params_[i].first, v_[i].to(Device::CPU));
  return out;
}

void Trainer::open_metrics() {
  if (metrics_) return;
  fs::create_directories(opt_.out_dir);
  const fs::path path = fs::path(opt_.out_dir) / "metrics.csv";
  if (opt_.resume) {
    trim_rows(path, state_.step);
    trim_rows(fs::path(opt_.out_dir) / "val_iou.csv", state_.step);
  }
  if (!opt_.resume || !fs::exists(path)) {
    std::ofstream out(path, std::ios::trunc);
    out << kMetricsHeader << "\n";
  }
  metrics_ = std::fopen(path.c_str(), "a");
  WAFFLE_CHECK(metrics_, "train: cannot write ", path.string());
}

void Trainer::write_metrics_row(const std::string& row) {
  if (!metrics_) return;
  std::fprintf(metrics_, "%s\n", row.c_str());
  std::fflush(metrics_);
}

void Trainer::write_val_iou(const IoU& iou) {
  const fs::path path = fs::path(opt_.out_dir) / "val_iou.csv";
  const bool fresh = !fs::exists(path);
  std::ofstream out(path, std::ios::app);
  if (fresh) {
    out << "step,epoch,miou";
    for (int c = 0; c < int(cfg_.classes); ++c) out << "," << val_->class_name(c);
    out << "\n";
  }
  out << state_.step << "," << state_.epoch - 1 << "," << fmt(100 * iou.miou);  // the epoch just done
  for (double v : iou.per_class) out << "," << (std::isnan(v) ? std::string() : fmt(100 * v));
  out << "\n";
}

}  // namespace waffle::model
