// Shared by the registry-driven checks: run a case, draw upstream gradients, backprop.
#pragma once
#include "engine/autograd.h"
#include "engine/random.h"
#include "tests/op_registry.h"

namespace waffle::test {

struct CaseRun {
  std::vector<Tensor> inputs, outputs, upstream, grads;  // grads[i] undefined if not differentiated
};

// Runs `c` on `inputs` (moved to `device`), then backprops sum_i <out_i, u_i> with upstream
// gradients u_i ~ N(0, 1) drawn from `seed` (the same on every device).
inline CaseRun run_case(const OpCase& c, std::vector<Tensor> inputs, Device device, uint64_t seed,
                        bool backward = true) {
  CaseRun r;
  for (size_t i = 0; i < inputs.size(); ++i) {
    // A copy even on the same device: ops may update inputs in place (running statistics),
    // and each run must start from the same values.
    Tensor t = inputs[i].device() == device ? inputs[i].detach().clone() : inputs[i].to(device);
    if (c.inputs[i].grad) t.set_requires_grad(true);
    r.inputs.push_back(t);
  }
  r.outputs = c.fn(r.inputs);
  Generator g(seed);
  bool any = false;
  Tensor total;
  for (const Tensor& o : r.outputs) {
    Tensor u = randn(o.shape(), g, o.dtype() == DType::F64 ? DType::F64 : DType::F32, device);
    r.upstream.push_back(u);
    if (!backward || !o.requires_grad()) continue;
    Tensor term = ops::sum(ops::mul(o, u.to(o.dtype())));
    total = any ? ops::add(total, term) : term;
    any = true;
  }
  if (any) total.backward();
  for (const Tensor& t : r.inputs) r.grads.push_back(t.requires_grad() ? t.grad() : Tensor());
  return r;
}

}  // namespace waffle::test
