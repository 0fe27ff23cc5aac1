// Segmentation metrics: per-class IoU = TP / (TP + FP + FN) over a confusion matrix of
// training ids (ignored points left out), and mIoU over the classes present in prediction or
// truth (SPEC section 1). Used by training's validation and by `waffle eval`.
#pragma once
#include <cstdint>
#include <vector>

namespace waffle {

struct IoU {
  std::vector<double> per_class;  // NaN where the class is absent from prediction and truth
  double miou = 0;                // mean over the other classes, in [0, 1]
  int64_t points = 0;             // evaluated (labeled) points
};
// confusion[t * C + p]: points of true class t predicted p. unpredicted[t] (optional): points
// of class t predicted "ignored", which count as false negatives (as in the official evaluator).
IoU iou_from_confusion(const std::vector<int64_t>& confusion, int classes,
                       const std::vector<int64_t>* unpredicted = nullptr);
// Adds pairs (truth, prediction) of training ids. Points whose truth is `ignore` (255) are left
// out; labeled points predicted `ignore` go to unpredicted[truth] (sized `classes`).
void add_to_confusion(const std::vector<int32_t>& truth, const std::vector<int32_t>& pred, int classes,
                      std::vector<int64_t>& confusion, std::vector<int64_t>& unpredicted, int ignore = 255);

}  // namespace waffle
