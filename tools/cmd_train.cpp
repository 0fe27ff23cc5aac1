// `waffle train --config C --data ROOT ...`: trains a model with the authors' recipe (SPEC
// section 5) on SemanticKITTI or nuScenes-lidarseg; see model/trainer.h for what it writes.
#include <cstdio>
#include <filesystem>

#include "engine/op_profile.h"
#include "kernels/device.h"
#include "model/config.h"
#include "model/dataset.h"
#include "model/trainer.h"
#include "tools/cli_util.h"
#include "tools/commands.h"
#include "tools/label_files.h"

namespace waffle {
namespace {

const char* kUsage =
    "usage: waffle train --config CONFIG.yaml --data ROOT [options]\n"
    "\n"
    "  --dataset semantickitti|nuscenes   layout of ROOT (default semantickitti)\n"
    "  --train-seqs 00-07,09,10  --val-seqs 08   SemanticKITTI sequences (default: the split of\n"
    "                            the label map; --val-seqs none: no validation)\n"
    "  --train-list F --val-list F   nuScenes: files of 'scan label' pairs, paths relative to ROOT\n"
    "                            (default ROOT/train.txt, ROOT/val.txt)\n"
    "  --label-map semantic-kitti.yaml   SemanticKITTI label config (default configs/semantic-kitti.yaml)\n"
    "  --out RUN_DIR             checkpoints, weights, metrics.csv (default runs/<config name>)\n"
    "  --device cpu|cuda         (default cuda when built with CUDA and a GPU is present, else cpu)\n"
    "  --epochs E                train E epochs (the schedule ends there; default the config's max_epoch)\n"
    "  --max-steps S             stop after S optimizer steps in all (a checkpoint is written)\n"
    "  --resume                  continue the run in RUN_DIR exactly where it stopped\n"
    "  --seed S                  initial weights, DropPath and data order (default 0)\n"
    "  --val-every N             validate every N epochs (default 1; 0: never)\n"
    "  --init WEIGHTS            start from these weights (.safetensors or .pth) instead of fresh ones\n"
    "  --batch-size B --workers W   override the config's dataloader values\n"
    "  --no-augment              no augmentation, first point per voxel, crop around the sensor\n"
    "  --mix none|cutmix|polarmix|both   scene mixing, overriding the config's augmentations.instance_cutmix\n"
    "                            (True = both: instance CutMix and PolarMix; SemanticKITTI only)\n"
    "  --deterministic-order     scans in dataset order every epoch (with --no-augment: a fixed\n"
    "                            data stream, for comparing against the PyTorch reference)\n"
    "  --tf32                    TF32 tensor cores for matrix products on the GPU\n"
    "  --recompute               keep only each block's input and run the block again in backward:\n"
    "                            the same updates in a fraction of the memory, about a third slower\n"
    "  --grid auto|sparse|dense  the spatial mixes' grid branch on the touched cells only (sparse)\n"
    "                            or over whole grids (dense); auto: sparse for the large planes,\n"
    "                            and for all of them in the fused blocks\n"
    "  --fusion auto|on|off      each mix as one op that keeps only its input and its hidden layer\n"
    "                            or grid cells (on: a third less memory) or as separate ops (off):\n"
    "                            the same values;\n"
    "                            auto: on with CUDA (faster there), off on the CPU (on is ~8 %\n"
    "                            slower there)\n"
    "  --profile-ops             print the time of each op and backward node over the steps after\n"
    "                            the first 3 (the device is synchronized around each: a little slower)\n"
    "  --no-progress             no progress line\n";

Device parse_device(const std::string& s) {
  if (s == "cpu") return Device::CPU;
  if (s == "cuda" || s == "gpu") return Device::CUDA;
  throw Error(str("train: --device '", s, "' unknown (cpu or cuda)"));
}

int64_t parse_int(const ParsedArgs& a, const char* k, int64_t def) {
  if (!a.has(k)) return def;
  try {
    size_t used = 0;
    const int64_t v = std::stoll(a.get(k), &used);
    if (used == a.get(k).size()) return v;
  } catch (const std::exception&) {
  }
  throw Error(str("train: --", k, " '", a.get(k), "' is not an integer"));
}

}  // namespace

int cmd_train(const Args& args) {
  auto a = parse_args(args,
                      {{"config", true}, {"data", true}, {"dataset", true}, {"train-seqs", true}, {"val-seqs", true},
                       {"train-list", true}, {"val-list", true}, {"label-map", true}, {"out", true},
                       {"device", true}, {"epochs", true}, {"max-steps", true}, {"resume", false}, {"seed", true},
                       {"val-every", true}, {"init", true}, {"batch-size", true}, {"workers", true},
                       {"no-augment", false}, {"mix", true}, {"deterministic-order", false}, {"tf32", false},
                       {"recompute", false}, {"grid", true}, {"fusion", true}, {"profile-ops", false}, {"no-progress", false}, {"help", false}},
                      "train");
  if (a.has("help")) {
    std::fputs(kUsage, stdout);
    return 0;
  }
  if (!a.has("config") || !a.has("data") || !a.positional.empty()) {
    std::fputs(kUsage, stderr);
    return 2;
  }
  namespace fs = std::filesystem;
  ModelConfig cfg = load_model_config(a.get("config"));
  const std::string root = a.get("data");
  const model::DatasetKind kind = model::parse_dataset_kind(a.get("dataset", "semantickitti"));

  model::TrainOptions opt;
  opt.out_dir = a.get("out", (fs::path("runs") / fs::path(a.get("config")).stem()).string());
  opt.device = parse_device(a.get("device", kernels::cuda::device_count() > 0 ? "cuda" : "cpu"));
  WAFFLE_CHECK(opt.device == Device::CPU || kernels::cuda::device_count() > 0,
               "train: --device cuda but no CUDA GPU is visible (use --device cpu)");
  opt.epochs = parse_int(a, "epochs", 0);
  opt.max_steps = parse_int(a, "max-steps", 0);
  opt.resume = a.has("resume");
  opt.seed = uint64_t(parse_int(a, "seed", 0));
  opt.val_every = parse_int(a, "val-every", 1);
  opt.init_weights = a.get("init");
  opt.batch_size = parse_int(a, "batch-size", 0);
  opt.workers = int(parse_int(a, "workers", -1));
  opt.augment = !a.has("no-augment");
  opt.mix = a.get("mix");
  opt.shuffle = !a.has("deterministic-order");
  opt.tf32 = a.has("tf32");
  opt.recompute = a.has("recompute");
  opt.grid = a.get("grid", "auto");
  opt.fusion = a.get("fusion", "auto");
  opt.progress = !a.has("no-progress");
  WAFFLE_CHECK(opt.epochs >= 0 && opt.max_steps >= 0 && opt.val_every >= 0, "train: --epochs, --max-steps and "
               "--val-every must not be negative");

  model::Dataset train, val;
  bool with_val = opt.val_every > 0;
  if (kind == model::DatasetKind::SemanticKitti) {
    const std::string map_path = find_label_map(a.get("label-map"));
    io::LabelMap map = io::load_label_map(map_path);
    auto seqs = [&](const char* flag, const char* split) {
      return a.has(flag) ? model::parse_sequence_list(a.get(flag)) : model::semantickitti_split(map_path, split);
    };
    model::OpenReport rep;
    train = model::open_semantickitti(root, seqs("train-seqs", "train"), map, &rep);
    std::printf("training set: %lld labeled scans (%lld without labels skipped)\n", (long long)rep.scans,
                (long long)rep.skipped_unlabeled);
    if (a.get("val-seqs") == "none") with_val = false;
    if (with_val) {
      val = model::open_semantickitti(root, seqs("val-seqs", "valid"), map, &rep);
      std::printf("validation set: %lld labeled scans\n", (long long)rep.scans);
    }
  } else {
    train = model::open_nuscenes_list(root, a.get("train-list", (fs::path(root) / "train.txt").string()));
    std::printf("training set: %lld scans\n", (long long)train.size());
    const std::string vl = a.get("val-list", (fs::path(root) / "val.txt").string());
    if (with_val && !a.has("val-list") && !fs::exists(vl)) {
      std::printf("no %s: training without validation\n", vl.c_str());
      with_val = false;
    }
    if (with_val) {
      val = model::open_nuscenes_list(root, vl);
      std::printf("validation set: %lld scans\n", (long long)val.size());
    }
  }
  std::fflush(stdout);
  const bool profile_ops = a.has("profile-ops");
  if (profile_ops) {  // the first 3 steps warm up (allocations, cuBLAS, the loader): left out
    op_profile::enable(true);
    opt.before_step = [first = int64_t(-1)](int64_t step, Segmenter&) mutable {
      if (first < 0) first = step;
      if (step == first + 3) op_profile::reset();
    };
  }
  model::Trainer trainer(cfg, opt, train, with_val ? &val : nullptr);
  model::TrainState s = trainer.run();
  if (profile_ops) std::printf("%s", op_profile::report().c_str());
  char best[96] = "";
  if (s.best_miou >= 0)
    std::snprintf(best, sizeof best, "best val mIoU %.2f%% (best_model.safetensors); ", 100 * s.best_miou);
  std::printf("done: %lld steps, %lld epochs; %s%s/model.safetensors holds the weights\n", (long long)s.step,
              (long long)s.epoch, best, opt.out_dir.c_str());
  return 0;
}

}  // namespace waffle
