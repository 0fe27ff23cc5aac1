// The backward pass: topological order over the nodes reachable from the root, gradients
// summed per node, accumulated into leaves, saved tensors released after each node ran.
#include "engine/autograd.h"

#include <unordered_map>
#include <unordered_set>

#include "engine/op_profile.h"
#include "engine/ops.h"

namespace waffle {
namespace {
thread_local bool t_grad_enabled = true;

Tensor accumulate(const Tensor& acc, const Tensor& g) {
  if (!acc.defined()) return g;
  return ops::add(acc, g);
}
}  // namespace

bool grad_enabled() { return t_grad_enabled; }
GradModeGuard::GradModeGuard(bool enabled) : prev_(t_grad_enabled) { t_grad_enabled = enabled; }
GradModeGuard::~GradModeGuard() { t_grad_enabled = prev_; }

bool any_requires_grad(std::initializer_list<const Tensor*> inputs) {
  if (!t_grad_enabled) return false;
  for (const Tensor* t : inputs)
    if (t->defined() && t->requires_grad()) return true;
  return false;
}

void attach(Tensor& out, std::shared_ptr<Node> node) {
  auto& meta = out.autograd_meta();
  meta->requires_grad = true;
  meta->grad_fn = std::move(node);
}

void run_backward(const Tensor& root, const Tensor& grad_root) {
  WAFFLE_CHECK(root.requires_grad(), "backward: the tensor does not require grad (no input of the "
                                     "ops that made it requires grad, or grad mode was off)");
  Tensor g0 = grad_root;
  if (!g0.defined()) {
    WAFFLE_CHECK(root.numel() == 1, "backward: a gradient must be given for non-scalar ",
                 root.describe());
    g0 = Tensor::full(root.shape(), 1.0, root.dtype(), root.device());
  }
  WAFFLE_CHECK(g0.shape() == root.shape(), "backward: gradient ", g0.describe(), " for ",
               root.describe());
  NoGradGuard no_grad;
  auto root_meta = root.autograd_meta();
  if (!root_meta->grad_fn) {  // a leaf
    root_meta->grad = accumulate(root_meta->grad, g0).contiguous();
    return;
  }
  // Count, for each node, how many edges from other reachable nodes lead to it.
  std::unordered_map<Node*, int> deps;
  std::vector<Node*> stack{root_meta->grad_fn.get()};
  std::unordered_set<Node*> seen{stack[0]};
  while (!stack.empty()) {
    Node* n = stack.back();
    stack.pop_back();
    for (auto& in : n->inputs) {
      if (!in || !in->grad_fn) continue;
      Node* m = in->grad_fn.get();
      ++deps[m];
      if (seen.insert(m).second) stack.push_back(m);
    }
  }
  std::unordered_map<Node*, Tensor> pending{{root_meta->grad_fn.get(), g0}};
  std::vector<std::shared_ptr<Node>> ready{root_meta->grad_fn};
  while (!ready.empty()) {
    std::shared_ptr<Node> node = ready.back();
    ready.pop_back();
    Tensor g = std::move(pending[node.get()]);
    pending.erase(node.get());
    std::vector<Tensor> grads;
    {
      op_profile::Scope prof("backward of ", node->op(), g.device());
      grads = node->backward(g);
    }
    node->release();
    WAFFLE_CHECK(grads.size() == node->inputs.size(), "backward of ", node->op(), " returned ",
                 grads.size(), " gradients for ", node->inputs.size(), " inputs");
    for (size_t i = 0; i < grads.size(); ++i) {
      auto& in = node->inputs[i];
      if (!in) continue;
      if (grads[i].defined())
        WAFFLE_CHECK(grads[i].shape() == node->input_shapes[i], "backward of ", node->op(),
                     ": gradient ", grads[i].describe(), " for an input of shape ",
                     shape_str(node->input_shapes[i]));
      if (in->grad_fn) {
        Node* m = in->grad_fn.get();
        if (grads[i].defined()) pending[m] = accumulate(pending[m], grads[i]);
        // Every edge counts down, with or without a gradient, so m runs once all are in.
        if (--deps[m] == 0 && pending.count(m) && pending[m].defined()) ready.push_back(in->grad_fn);
      } else if (in->requires_grad && grads[i].defined()) {
        in->grad = accumulate(in->grad, grads[i]).contiguous();
      }
    }
  }
}

}  // namespace waffle
