// lovasz_softmax over kernels/lovasz: probs [B, C, N] (softmax output), labels [B, N] int32
// in [0, C) or == ignore -> 0-d loss over the valid points of the whole batch, averaged over
// the classes present in the labels (classes='present'). With no valid point the loss is 0
// with a zero gradient. The forward keeps the per-point weights, so backward is pointwise.
#include "engine/ops/label_util.h"
#include "engine/ops/op_util.h"
#include "kernels/lovasz.h"

namespace waffle::ops {
namespace kc = kernels::cpu;
namespace kg = kernels::cuda;
using namespace waffle::detail;

namespace {

struct LovaszBackward : Node {
  Tensor probs, labels, weight;
  kernels::LovaszParams lp;
  LovaszBackward() : Node("lovasz_softmax") {}
  std::vector<Tensor> backward(const Tensor& g_in) override {
    Tensor g = g_in.contiguous(), dp = empty_like(probs);
    WAFFLE_DISPATCH("lovasz_softmax", probs, T,
                    kc::lovasz_bwd<T>(probs.data<T>(), labels.data<int32_t>(), weight.data<T>(), g.data<T>(), lp,
                                      dp.data<T>()),
                    kg::lovasz_bwd(probs.data<float>(), labels.data<int32_t>(), weight.data<float>(),
                                   g.data<float>(), lp, dp.data<float>(), stream));
    return {dp, Tensor()};
  }
  void release() override { probs = labels = weight = Tensor(); }
};

}  // namespace

Tensor lovasz_softmax(const Tensor& probs_in, const Tensor& labels_in, int ignore) {
  const char* op = "lovasz_softmax";
  kernels::LovaszParams lp;
  lp.sh = loss_shape(op, probs_in, labels_in);
  const LabelSummary ls = check_labels(op, labels_in, lp.sh, ignore);
  lp.ignore = ignore;
  lp.valid = ls.valid;
  lp.present = ls.present;
  Tensor p = probs_in.contiguous(), labels = labels_in.contiguous();
  Tensor weight = Tensor::empty({lp.sh.C, lp.sh.points()}, p.dtype(), p.device());
  Tensor loss = Tensor::empty({}, p.dtype(), p.device());
  const int32_t* counts = ls.stats.data<int32_t>() + kernels::kLabelHeader;
  WAFFLE_DISPATCH(op, p, T,
                  kc::lovasz_fwd<T>(p.data<T>(), labels.data<int32_t>(), counts, lp, weight.data<T>(), loss.data<T>()),
                  [&] {
                    Tensor ws = Tensor::empty({static_cast<int64_t>(kg::lovasz_workspace_bytes(lp.sh))}, DType::U8,
                                              p.device());
                    kg::lovasz_fwd(p.data<float>(), labels.data<int32_t>(), counts, lp, weight.data<float>(),
                                   loss.data<float>(), ws.data_ptr(), stream);
                  }());
  if (auto n = make_node<LovaszBackward>({&probs_in, &labels_in})) {
    n->probs = p.detach();
    n->labels = labels.detach();
    n->weight = weight;
    n->lp = lp;
    attach(loss, n);
  }
  return loss;
}

}  // namespace waffle::ops
