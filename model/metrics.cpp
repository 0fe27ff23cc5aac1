// IoU from a confusion matrix (see model/metrics.h).
#include "model/metrics.h"

#include <cmath>

#include "engine/error.h"

namespace waffle {

IoU iou_from_confusion(const std::vector<int64_t>& conf, int classes, const std::vector<int64_t>* unpredicted) {
  WAFFLE_CHECK(int64_t(conf.size()) == int64_t(classes) * classes, "iou: confusion of ", conf.size(),
               " entries for ", classes, " classes");
  IoU r;
  r.per_class.assign(size_t(classes), std::nan(""));
  double sum = 0;
  int present = 0;
  for (int c = 0; c < classes; ++c) {
    int64_t tp = conf[size_t(c) * classes + c], row = 0, col = 0;
    for (int k = 0; k < classes; ++k) {
      row += conf[size_t(c) * classes + k];
      col += conf[size_t(k) * classes + c];
    }
    const int64_t missed = unpredicted ? (*unpredicted)[size_t(c)] : 0;
    r.points += row + missed;
    const int64_t uni = row + col - tp + missed;
    if (uni == 0) continue;  // absent from both: left out of the mean (SPEC section 1)
    r.per_class[size_t(c)] = double(tp) / double(uni);
    sum += r.per_class[size_t(c)];
    ++present;
  }
  r.miou = present ? sum / present : 0.0;
  return r;
}

void add_to_confusion(const std::vector<int32_t>& truth, const std::vector<int32_t>& pred, int classes,
                      std::vector<int64_t>& conf, std::vector<int64_t>& unpredicted, int ignore) {
  WAFFLE_CHECK(truth.size() == pred.size(), "confusion: ", truth.size(), " labels but ", pred.size(),
               " predictions");
  WAFFLE_CHECK(int64_t(conf.size()) == int64_t(classes) * classes, "confusion: matrix of ", conf.size(),
               " entries for ", classes, " classes");
  unpredicted.resize(size_t(classes), 0);
  for (size_t i = 0; i < truth.size(); ++i) {
    if (truth[i] == ignore) continue;
    if (pred[i] == ignore) {
      WAFFLE_CHECK(truth[i] >= 0 && truth[i] < classes, "confusion: point ", i, " has label ", truth[i]);
      ++unpredicted[size_t(truth[i])];
      continue;
    }
    WAFFLE_CHECK(truth[i] >= 0 && truth[i] < classes && pred[i] >= 0 && pred[i] < classes, "confusion: point ", i,
                 " has label ", truth[i], " / prediction ", pred[i], " outside 0..", classes - 1);
    ++conf[size_t(truth[i]) * classes + pred[i]];
  }
}

}  // namespace waffle
