// Engine ops over kernels/softmax: softmax and log_softmax over dim 1 of [B, C, ...], and
// cross_entropy(logits [B, C, N], labels [B, N]) -> 0-d mean over the points whose label is
// not `ignore` (PyTorch's F.cross_entropy(..., ignore_index=ignore, reduction='mean')).
// When every label is ignored PyTorch returns NaN (0 / 0); we return 0 with a zero gradient,
// so one fully unlabelled crop cannot poison a training run.
#include "engine/ops/label_util.h"
#include "engine/ops/op_util.h"
#include "kernels/softmax.h"

namespace waffle::ops {
namespace kc = kernels::cpu;
namespace kg = kernels::cuda;
using namespace waffle::detail;

namespace {

kernels::SoftmaxShape channel_shape(const char* op, const Tensor& x) {
  check_float(op, "x", x);
  WAFFLE_CHECK(x.ndim() >= 2, op, ": input ", x.describe(), " needs [B, C, ...] (softmax runs over dim 1)");
  kernels::SoftmaxShape sh;
  sh.B = x.size(0);
  sh.C = x.size(1);
  sh.N = sh.B * sh.C > 0 ? x.numel() / (sh.B * sh.C) : 0;
  return sh;
}

struct SoftmaxBackward : Node {
  Tensor y;
  kernels::SoftmaxShape sh;
  bool log;
  SoftmaxBackward(bool log_, kernels::SoftmaxShape s) : Node(log_ ? "log_softmax" : "softmax"), sh(s), log(log_) {}
  std::vector<Tensor> backward(const Tensor& g_in) override {
    Tensor g = g_in.contiguous(), dx = empty_like(g);
    if (log)
      WAFFLE_DISPATCH("log_softmax", g, T, kc::log_softmax_bwd<T>(y.data<T>(), g.data<T>(), dx.data<T>(), sh),
                      kg::log_softmax_bwd(y.data<float>(), g.data<float>(), dx.data<float>(), sh, stream));
    else
      WAFFLE_DISPATCH("softmax", g, T, kc::softmax_bwd<T>(y.data<T>(), g.data<T>(), dx.data<T>(), sh),
                      kg::softmax_bwd(y.data<float>(), g.data<float>(), dx.data<float>(), sh, stream));
    return {dx};
  }
  void release() override { y = Tensor(); }
};

Tensor softmax_common(const Tensor& x_in, bool log) {
  const char* op = log ? "log_softmax" : "softmax";
  const auto sh = channel_shape(op, x_in);
  Tensor x = x_in.contiguous(), y = empty_like(x);
  if (log)
    WAFFLE_DISPATCH(op, x, T, kc::log_softmax_fwd<T>(x.data<T>(), y.data<T>(), sh),
                    kg::log_softmax_fwd(x.data<float>(), y.data<float>(), sh, stream));
  else
    WAFFLE_DISPATCH(op, x, T, kc::softmax_fwd<T>(x.data<T>(), y.data<T>(), sh),
                    kg::softmax_fwd(x.data<float>(), y.data<float>(), sh, stream));
  if (auto n = make_node<SoftmaxBackward>({&x_in}, log, sh)) {
    n->y = y.detach();
    attach(y, n);
  }
  return y;
}

struct CrossEntropyBackward : Node {
  Tensor x, labels, lse;
  kernels::SoftmaxShape sh;
  int ignore = 255;
  int64_t valid = 0;
  CrossEntropyBackward() : Node("cross_entropy") {}
  std::vector<Tensor> backward(const Tensor& g_in) override {
    Tensor g = g_in.contiguous(), dx = empty_like(x);
    WAFFLE_DISPATCH("cross_entropy", x, T,
                    kc::cross_entropy_bwd<T>(x.data<T>(), labels.data<int32_t>(), lse.data<T>(), g.data<T>(), sh,
                                             ignore, valid, dx.data<T>()),
                    kg::cross_entropy_bwd(x.data<float>(), labels.data<int32_t>(), lse.data<float>(),
                                          g.data<float>(), sh, ignore, valid, dx.data<float>(), stream));
    return {dx, Tensor()};
  }
  void release() override { x = labels = lse = Tensor(); }
};

}  // namespace

Tensor softmax(const Tensor& x) { return softmax_common(x, false); }
Tensor log_softmax(const Tensor& x) { return softmax_common(x, true); }

Tensor cross_entropy(const Tensor& logits_in, const Tensor& labels_in, int ignore) {
  const char* op = "cross_entropy";
  const auto sh = loss_shape(op, logits_in, labels_in);
  const LabelSummary ls = check_labels(op, labels_in, sh, ignore);
  Tensor x = logits_in.contiguous(), labels = labels_in.contiguous();
  Tensor lse = Tensor::empty({sh.B, sh.N}, x.dtype(), x.device());
  Tensor loss = Tensor::empty({}, x.dtype(), x.device());
  WAFFLE_DISPATCH(op, x, T,
                  kc::cross_entropy_fwd<T>(x.data<T>(), labels.data<int32_t>(), sh, ignore, ls.valid, lse.data<T>(),
                                           loss.data<T>()),
                  [&] {
                    Tensor ws = Tensor::empty({static_cast<int64_t>(kg::cross_entropy_workspace_bytes(sh))},
                                              DType::U8, x.device());
                    kg::cross_entropy_fwd(x.data<float>(), labels.data<int32_t>(), sh, ignore, ls.valid,
                                          lse.data<float>(), loss.data<float>(), ws.data_ptr(), stream);
                  }());
  if (auto n = make_node<CrossEntropyBackward>({&logits_in, &labels_in})) {
    n->x = x.detach();
    n->labels = labels.detach();
    n->lse = lse;
    n->sh = sh;
    n->ignore = ignore;
    n->valid = ls.valid;
    attach(loss, n);
  }
  return loss;
}

}  // namespace waffle::ops
