// `waffle eval`'s arithmetic (model/metrics) against an independent implementation of the
// official semantic-kitti-api evaluator (tools/reference/eval_ref.py) on real labels with
// deterministic wrong predictions; and the metric's handling of absent and unpredicted classes.
#include <gtest/gtest.h>

#include <cmath>
#include <fstream>
#include <map>
#include <sstream>

#include "io/label_io.h"
#include "model/metrics.h"

namespace waffle {
namespace {

TEST(Eval, MatchesTheOfficialEvaluatorOnRealLabels) {
  const std::string data = WAFFLE_SHARED_DATA;
  io::LabelMap map = io::load_label_map(data + "/semantic-kitti.yaml");
  const int C = map.num_classes();
  std::vector<int64_t> conf(size_t(C) * C, 0), unpredicted;
  for (const char* rel : {"/semantickitti/sequences/00/labels/000000.label", "/semantickitti/sequences/00/labels/000001.label",
                          "/semantickitti/sequences/00/labels/000002.label", "/semantickitti/sequences/07/labels/000964.label"}) {
    auto train = io::kitti_labels_to_train(io::read_kitti_labels(data + rel), map);
    std::vector<int32_t> gt(train.begin(), train.end()), pred(gt.size());
    for (size_t i = 0; i < gt.size(); ++i)  // the rule of eval_ref.py, in training ids
      pred[i] = gt[i] != 255 && i % 3 == 0 ? int32_t((gt[i] + 1 + i % 5) % 19) : gt[i];
    add_to_confusion(gt, pred, C, conf, unpredicted);
  }
  IoU iou = iou_from_confusion(conf, C, &unpredicted);
  std::ifstream f(std::string(WAFFLE_SOURCE_DIR) + "/tests/fixtures/eval/kitti_eval_ref.txt");
  ASSERT_TRUE(f.good());
  std::map<std::string, double> ref;
  std::string line, key;
  int seen = 0;
  while (std::getline(f, line)) {
    if (line.empty() || line[0] == '#') continue;
    std::istringstream is(line);
    is >> key;
    if (key == "iou") {
      int c;
      double v;
      is >> c >> v;
      const double ours = std::isnan(iou.per_class[c]) ? 0.0 : iou.per_class[c];
      EXPECT_NEAR(ours, v, 1e-12) << "class " << map.class_name(c);
      ++seen;
    } else {
      is >> ref[key];
    }
  }
  EXPECT_EQ(seen, C);
  double all = 0;
  for (double v : iou.per_class) all += std::isnan(v) ? 0.0 : v;
  EXPECT_NEAR(all / C, ref.at("miou_official"), 1e-12);
  EXPECT_NEAR(iou.miou, ref.at("miou_present"), 1e-12);
}

TEST(Eval, AbsentClassesLeaveTheMeanAndUnpredictedPointsAreMisses) {
  // 3 classes; class 2 never appears; one point of class 0 predicted "ignored".
  std::vector<int32_t> gt{0, 0, 1, 1, 255}, pred{0, 255, 1, 0, 2};
  std::vector<int64_t> conf(9, 0), unpredicted;
  add_to_confusion(gt, pred, 3, conf, unpredicted);
  IoU r = iou_from_confusion(conf, 3, &unpredicted);
  EXPECT_DOUBLE_EQ(r.per_class[0], 1.0 / 3.0);  // tp 1; fn: the unpredicted point; fp: point 3
  EXPECT_DOUBLE_EQ(r.per_class[1], 1.0 / 2.0);  // tp 1, fn 1
  EXPECT_TRUE(std::isnan(r.per_class[2]));       // absent from truth and (counted) predictions
  EXPECT_DOUBLE_EQ(r.miou, (1.0 / 3.0 + 0.5) / 2);
  EXPECT_EQ(r.points, 4);
}

}  // namespace
}  // namespace waffle
