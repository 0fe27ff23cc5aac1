// Label checks shared by the losses (cross_entropy, lovasz_softmax): x [B, C, N] and labels
// [B, N] int32 whose entries are class ids in [0, C) or the ignore label. The statistics are
// computed on the labels' device (kernels/softmax label_stats) and read back, because a bad
// label must become a clear error and the valid-point count is needed on the host anyway.
#pragma once
#include <climits>
#include <vector>

#include "engine/ops/op_util.h"
#include "kernels/softmax.h"

namespace waffle::detail {

struct LabelSummary {
  int64_t valid = 0;    // points whose label is not `ignore`
  int64_t present = 0;  // classes with at least one valid point
  Tensor stats;         // i32 [kLabelHeader + C] on the labels' device (class counts at kLabelHeader)
};

inline kernels::SoftmaxShape loss_shape(const char* op, const Tensor& x, const Tensor& labels) {
  check_float(op, "x", x);
  WAFFLE_CHECK(x.ndim() == 3, op, ": input ", x.describe(), " must be [B, C, N]");
  check_index(op, "labels", labels, x);
  check_shape(op, "labels", labels, {x.size(0), x.size(2)});
  WAFFLE_CHECK(x.size(1) >= 1 && x.size(1) <= 4096, op, ": ", x.size(1),
               " classes; expected between 1 and 4096");
  WAFFLE_CHECK(x.numel() < INT_MAX, op, ": ", x.describe(), " has too many elements for int32 point "
               "indices; split the batch");
  return {x.size(0), x.size(1), x.size(2)};
}

inline LabelSummary check_labels(const char* op, const Tensor& labels_in, kernels::SoftmaxShape sh,
                                 int ignore) {
  Tensor labels = labels_in.contiguous();
  LabelSummary s;
  s.stats = Tensor::empty({kernels::label_stats_size(sh.C)}, DType::I32, labels.device());
  if (labels.is_cuda())
    WAFFLE_CUDA_ONLY(kernels::cuda::label_stats(labels.data<int32_t>(), sh.points(), sh.C, ignore,
                                                s.stats.data<int32_t>(), stream()));
  else
    kernels::cpu::label_stats(labels.data<int32_t>(), sh.points(), sh.C, ignore, s.stats.data<int32_t>());
  const std::vector<int32_t> h = s.stats.to_vector<int32_t>();
  if (h[kernels::kLabelBad] > 0) {
    const int64_t first = h[kernels::kLabelFirstBad];
    throw Error(str(op, ": label ", h[kernels::kLabelFirstBadValue], " at [b=", first / sh.N, ", n=",
                    first % sh.N, "] is outside [0, ", sh.C, ") and is not the ignore label ", ignore,
                    " (", h[kernels::kLabelBad], " such labels in all); labels must be class ids in [0, ",
                    sh.C, ") or ", ignore));
  }
  s.valid = h[kernels::kLabelValid];
  for (int64_t c = 0; c < sh.C; ++c) s.present += h[kernels::kLabelHeader + c] > 0 ? 1 : 0;
  return s;
}

}  // namespace waffle::detail
