// Reverse-mode autograd over a dynamic tape.
// Each differentiable op that sees an input requiring grad creates a Node holding what its
// backward needs (saved as detached tensors, so no cycles) and links it to its inputs'
// AutogradMeta. backward() walks the nodes in reverse topological order, accumulates
// gradients into leaves, and releases each node's saved tensors right after it ran.
#pragma once
#include <initializer_list>
#include <memory>
#include <string>
#include <vector>

#include "engine/tensor.h"

namespace waffle {

class Node;

struct AutogradMeta {
  bool requires_grad = false;
  std::shared_ptr<Node> grad_fn;  // null for leaves
  Tensor grad;                    // leaves: the accumulated gradient
};

class Node {
 public:
  explicit Node(const char* op) : op_(op) {}
  virtual ~Node() = default;
  const char* op() const { return op_; }

  // Gradients w.r.t. each input (an undefined Tensor where needs_grad(i) is false).
  virtual std::vector<Tensor> backward(const Tensor& grad_out) = 0;
  // Drops saved tensors; called once backward ran. Override when the node saves any.
  virtual void release() {}

  bool needs_grad(size_t i) const { return i < inputs.size() && inputs[i] != nullptr; }

  std::vector<std::shared_ptr<AutogradMeta>> inputs;  // null where the input needs no grad
  std::vector<Shape> input_shapes;                    // checked against the returned grads

 private:
  const char* op_;
};

bool grad_enabled();
// Sets grad mode for a scope and restores the previous mode when it ends.
class GradModeGuard {
 public:
  explicit GradModeGuard(bool enabled);
  ~GradModeGuard();
  GradModeGuard(const GradModeGuard&) = delete;
  GradModeGuard& operator=(const GradModeGuard&) = delete;

 private:
  bool prev_;
};
// No graph is recorded in its scope (inference, optimizer updates, backward itself).
struct NoGradGuard : GradModeGuard {
  NoGradGuard() : GradModeGuard(false) {}
};
// Grad mode on for a scope: a backward that recomputes through other ops, whose own backward
// runs inside the outer one.
struct EnableGradGuard : GradModeGuard {
  EnableGradGuard() : GradModeGuard(true) {}
};

// True when grad mode is on and some input requires grad.
bool any_requires_grad(std::initializer_list<const Tensor*> inputs);

// Creates node N (constructed from args) linked to `inputs` when any_requires_grad(inputs),
// else returns null. Typical use:
//   if (auto n = make_node<ReluBackward>({&x})) { n->y = y.detach(); attach(y, n); }
template <class N, class... Args>
std::shared_ptr<N> make_node(std::initializer_list<const Tensor*> inputs, Args&&... args) {
  if (!any_requires_grad(inputs)) return nullptr;
  auto node = std::make_shared<N>(std::forward<Args>(args)...);
  for (const Tensor* t : inputs) {
    node->input_shapes.push_back(t->defined() ? t->shape() : Shape{});
    node->inputs.push_back(t->defined() && t->requires_grad() ? t->autograd_meta() : nullptr);
  }
  return node;
}
// Makes `out` the output of `node` (out must be freshly created by the op).
void attach(Tensor& out, std::shared_ptr<Node> node);

void run_backward(const Tensor& root, const Tensor& grad_root);

}  // namespace waffle
