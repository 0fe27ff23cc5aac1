// `waffle eval`: per-class IoU and mIoU of predictions against ground truth, computed like the
// official semantic-kitti-api evaluator: a confusion matrix over learning ids where the ignored
// id 0 ("unlabeled") is removed from both predictions and labels; IoU = TP / (TP + FP + FN).
// Two means are printed: over the classes present in labels or predictions (SPEC section 1)
// and over all classes (the official evaluator's, where an absent class counts as 0).
#include <cmath>
#include <cstdio>
#include <filesystem>
#include <map>

#include "io/label_io.h"
#include "io/point_cloud.h"
#include "tools/cli_util.h"
#include "tools/commands.h"
#include "model/metrics.h"
#include "tools/label_files.h"

namespace waffle {
namespace fs = std::filesystem;
namespace {

const char* kUsage =
    "usage: waffle eval --predictions P --labels L [--dataset semantickitti|nuscenes] [--label-map YAML]\n"
    "  P, L: two .label files, or two folders whose files pair up by name (a SemanticKITTI\n"
    "  sequence's predictions/ and labels/). SemanticKITTI files hold uint32 raw ids; nuScenes\n"
    "  labels are lidarseg .bin (uint8, 32 classes) and predictions uint8 challenge ids 1..16.\n";

// Training ids (0..C-1, 255 = ignored) of one labels or predictions file.
std::vector<int32_t> read_train_ids(const fs::path& p, bool nuscenes, bool is_prediction, const io::LabelMap& map) {
  std::vector<int32_t> out;
  if (!nuscenes) {
    auto raw = io::read_kitti_labels(p.string());
    for (size_t i = 0; i < raw.size(); ++i) {
      const uint32_t id = raw[i] & 0xFFFFu;
      WAFFLE_CHECK(id < map.learning_map.size() && map.learning_map[id] >= 0, p.string(), ": point ", i,
                   " has label id ", id, ", which the label map does not know");
    }
    auto train = io::kitti_labels_to_train(raw, map);
    return std::vector<int32_t>(train.begin(), train.end());
  }
  std::string bytes = io::read_file_bytes(p.string(), "labels");
  std::vector<uint8_t> raw(bytes.begin(), bytes.end());
  if (is_prediction) {
    for (size_t i = 0; i < raw.size(); ++i) {
      WAFFLE_CHECK(raw[i] <= 16, p.string(), ": prediction ", int(raw[i]), " at point ", i, " is not a challenge id 0..16");
      out.push_back(raw[i] == 0 ? 255 : raw[i] - 1);
    }
    return out;
  }
  auto train = io::nuscenes_labels_to_train(raw);
  return std::vector<int32_t>(train.begin(), train.end());
}

}  // namespace

int cmd_eval(const Args& args) {
  auto a = parse_args(args, {{"predictions", true}, {"labels", true}, {"dataset", true}, {"label-map", true},
                             {"help", false}},
                      "eval");
  if (a.has("help")) {
    std::fputs(kUsage, stdout);
    return 0;
  }
  if (!a.has("predictions") || !a.has("labels")) {
    std::fputs(kUsage, stderr);
    return 2;
  }
  const std::string dataset = a.get("dataset", "semantickitti");
  WAFFLE_CHECK(dataset == "semantickitti" || dataset == "nuscenes", "eval: --dataset must be semantickitti or nuscenes");
  const bool nus = dataset == "nuscenes";
  io::LabelMap map;
  if (!nus) map = io::load_label_map(find_label_map(a.get("label-map")));
  const int C = nus ? 16 : map.num_classes();

  std::vector<std::pair<fs::path, fs::path>> pairs;
  const fs::path P = a.get("predictions"), L = a.get("labels");
  if (fs::is_directory(P)) {
    WAFFLE_CHECK(fs::is_directory(L), "eval: predictions is a folder, so labels must be one too");
    std::map<std::string, fs::path> preds;
    for (auto& e : fs::directory_iterator(P))
      if (e.is_regular_file()) preds[e.path().stem().string()] = e.path();
    for (auto& e : fs::directory_iterator(L)) {
      if (!e.is_regular_file()) continue;
      std::string stem = e.path().filename().string();
      stem = stem.substr(0, stem.find('.'));
      auto it = preds.find(stem);
      WAFFLE_CHECK(it != preds.end(), "eval: no prediction for labels ", e.path().string(), " in ", P.string());
      pairs.emplace_back(it->second, e.path());
    }
    WAFFLE_CHECK(!pairs.empty(), "eval: no label files in ", L.string());
  } else {
    pairs.emplace_back(P, L);
  }

  std::vector<int64_t> conf(size_t(C) * C, 0), unpredicted;
  for (auto& [p, l] : pairs) {
    auto pred = read_train_ids(p, nus, true, map), gt = read_train_ids(l, nus, false, map);
    WAFFLE_CHECK(pred.size() == gt.size(), "eval: ", p.string(), " has ", pred.size(), " points but ",
                 l.string(), " has ", gt.size());
    add_to_confusion(gt, pred, C, conf, unpredicted);
  }
  const IoU iou = iou_from_confusion(conf, C, &unpredicted);
  std::printf("%zu scan(s), %lld labeled points\n%-20s %8s\n", pairs.size(), (long long)iou.points, "class", "IoU");
  double sum_all = 0;
  int present = 0;
  for (int c = 0; c < C; ++c) {
    const std::string name = nus ? io::nuscenes_class_names()[c] : map.class_name(c);
    if (std::isnan(iou.per_class[c])) {
      std::printf("%-20s %8s\n", name.c_str(), "absent");
      continue;
    }
    std::printf("%-20s %8.2f\n", name.c_str(), 100 * iou.per_class[c]);
    sum_all += iou.per_class[c];
    ++present;
  }
  std::printf("mIoU (%d present classes)   %.2f\n", present, 100 * iou.miou);
  std::printf("mIoU (all %d, official)     %.2f\n", C, 100 * sum_all / C);
  return 0;
}

}  // namespace waffle
