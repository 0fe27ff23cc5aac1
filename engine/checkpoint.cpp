// Activation recomputation (see engine/checkpoint.h).
#include "engine/checkpoint.h"

#include "engine/autograd.h"

namespace waffle {
namespace {
thread_local bool t_recomputing = false;

struct RecomputeGuard {
  bool prev = t_recomputing;
  RecomputeGuard() { t_recomputing = true; }
  ~RecomputeGuard() { t_recomputing = prev; }
};

struct CheckpointBackward : Node {
  BlockFn f;
  std::vector<Tensor> saved;  // the block's inputs, detached
  explicit CheckpointBackward(const char* name) : Node(name) {}
  std::vector<Tensor> backward(const Tensor& g) override {
    std::vector<Tensor> leaves;
    for (size_t i = 0; i < saved.size(); ++i) {
      Tensor l = saved[i].defined() ? saved[i].detach() : saved[i];
      if (needs_grad(i)) l.set_requires_grad(true);  // a fresh leaf: its grad is the input's
      leaves.push_back(l);
    }
    Tensor y;
    {
      EnableGradGuard on;
      RecomputeGuard again;
      y = f(leaves);
    }
    // A block whose output depends on nothing that requires grad has nothing to give back.
    if (y.requires_grad()) run_backward(y, g);
    std::vector<Tensor> grads;
    for (size_t i = 0; i < leaves.size(); ++i) grads.push_back(needs_grad(i) ? leaves[i].grad() : Tensor());
    return grads;
  }
  void release() override {
    f = nullptr;
    saved.clear();
  }
};
}  // namespace

bool recomputing() { return t_recomputing; }

Tensor checkpoint(const char* name, BlockFn f, const std::vector<Tensor>& inputs) {
  if (!grad_enabled()) return f(inputs);
  Tensor y;
  {
    NoGradGuard off;
    y = f(inputs);
  }
  // Always a node: the block's parameters may require grad even where its inputs do not.
  auto n = std::make_shared<CheckpointBackward>(name);
  for (const Tensor& t : inputs) {
    n->input_shapes.push_back(t.defined() ? t.shape() : Shape{});
    n->inputs.push_back(t.defined() && t.requires_grad() ? t.autograd_meta() : nullptr);
    n->saved.push_back(t.defined() ? t.detach() : t);
  }
  n->f = std::move(f);
  attach(y, n);
  return y;
}

}  // namespace waffle
