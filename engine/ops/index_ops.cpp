// Engine ops over kernels/index: gather, scatter_add (and their reusable ScatterPlan), max_k.
// Shapes: gather x [B, C, M], idx [B, ...] -> [B, C, ...]; scatter_add x [B, C, N], idx and
// weight [B, N] -> [B, C, cells]; max_k x [B, C, N, K] -> [B, C, N].
// Backwards: gather's is a scatter-add of the gradient through a plan of its index; scatter_add's
// is weight * gather of the gradient; max_k's routes the gradient to the saved first argmax.
// Index bounds: checked by a host scan on the CPU; on CUDA the kernels record the first bad
// position in a device word, read back once per call (a plan carries its validation with it).
#include <limits>

#include "engine/ops/index_check.h"
#include "engine/ops/op_util.h"
#include "kernels/index.h"

namespace waffle::ops {
namespace kc = kernels::cpu;
namespace kg = kernels::cuda;
using namespace waffle::detail;

namespace {

constexpr int64_t kInt32Max = std::numeric_limits<int32_t>::max();

// idx: contiguous i32 [B, N]. `validate` (CUDA): read back the bad-index word, a host sync;
// false only where the index was checked already (the CPU always checks, it costs nothing).
ScatterPlan build_plan(const char* op, const Tensor& idx, int64_t cells, const char* what,
                       bool validate = true) {
  const int64_t B = idx.size(0), N = idx.size(1);
  WAFFLE_CHECK(B * N <= kInt32Max && B * cells + 1 <= kInt32Max, op, ": idx ", idx.describe(), " with ",
               cells, " cells is too large for the int32 plan (B*N and B*cells must stay below 2^31)");
  ScatterPlan plan;
  plan.idx = idx;
  plan.cells = cells;
  plan.order = Tensor::empty({B * N}, DType::I32, idx.device());
  plan.offsets = Tensor::empty({B * cells + 1}, DType::I32, idx.device());
  int32_t* order = plan.order.data<int32_t>();
  int32_t* offsets = plan.offsets.data<int32_t>();
  if (idx.is_cuda()) {
    WAFFLE_CUDA_ONLY({
      if (validate) {
        BadIndexWord bad;
        kg::scatter_plan_build(idx.data<int32_t>(), B, N, cells, order, offsets, bad.ptr(), stream());
        bad.check(op, idx, cells, what);
      } else {
        kg::scatter_plan_build(idx.data<int32_t>(), B, N, cells, order, offsets, nullptr, stream());
      }
    });
  } else {
    const int64_t pos = kc::scatter_plan_build(idx.data<int32_t>(), B, N, cells, order, offsets);
    if (pos >= 0) throw_bad_index(op, idx, pos, cells, what);
  }
  return plan;
}

// y [B, C, idx dims...] = w * x[b, c, idx]; x, idx, w contiguous. `validate`: check the range
// (false when a plan or an earlier op already did).
Tensor gather_impl(const char* op, const Tensor& x, const Tensor& idx, const Tensor& w, bool validate) {
  kernels::GatherShape sh;
  sh.B = x.size(0);
  sh.C = x.size(1);
  sh.M = x.size(2);
  sh.P = idx.numel() / std::max<int64_t>(1, sh.B);
  Shape out_shape = idx.shape();
  out_shape.insert(out_shape.begin() + 1, sh.C);
  Tensor y = Tensor::empty(out_shape, x.dtype(), x.device());
  if (validate && !x.is_cuda()) check_cpu_range(op, idx, sh.M, "x's last dim");
  const int32_t* ip = idx.data<int32_t>();
  WAFFLE_DISPATCH(op, x, T,
                  kc::gather_fwd<T>(x.data<T>(), ip, w.defined() ? w.data<T>() : nullptr, y.data<T>(), sh),
                  {
                    if (validate) {
                      BadIndexWord bad;
                      kg::gather_fwd(x.data<float>(), ip, w.defined() ? w.data<float>() : nullptr,
                                     y.data<float>(), sh, bad.ptr(), stream);
                      bad.check(op, idx, sh.M, "x's last dim", /*deferrable=*/true);
                    } else {
                      kg::gather_fwd(x.data<float>(), ip, w.defined() ? w.data<float>() : nullptr,
                                     y.data<float>(), sh, nullptr, stream);
                    }
                  });
  return y;
}

// y [B, C, cells] = per-cell sums of w * x through the plan; x, w contiguous.
Tensor scatter_impl(const char* op, const Tensor& x, const ScatterPlan& plan, const Tensor& w) {
  const int64_t C = x.size(1);
  Tensor y = Tensor::empty({x.size(0), C, plan.cells}, x.dtype(), x.device());
  const kernels::ScatterPlanView v = view_of(plan);
  WAFFLE_DISPATCH(op, x, T,
                  kc::scatter_add_fwd<T>(x.data<T>(), v, w.defined() ? w.data<T>() : nullptr, y.data<T>(), C),
                  kg::scatter_add_fwd(x.data<float>(), v, w.defined() ? w.data<float>() : nullptr,
                                      y.data<float>(), C, stream));
  return y;
}

struct GatherBackward : Node {
  Tensor idx;        // contiguous, [B, P] as flattened
  ScatterPlan plan;  // given by the caller, or built here on first use
  int64_t M = 0;
  GatherBackward() : Node("gather") {}
  std::vector<Tensor> backward(const Tensor& g_in) override {
    // g [B, C, idx dims...] -> [B, C, P]; its scatter-add over idx is dx [B, C, M].
    Tensor g = g_in.contiguous().reshape({g_in.size(0), g_in.size(1), idx.size(1)});
    // The forward checked idx, so no read-back (and no host sync) here.
    if (!plan.defined()) plan = build_plan("gather backward", idx, M, "x's last dim", false);
    return {scatter_impl("gather", g, plan, Tensor())};
  }
  void release() override {
    idx = Tensor();
    plan = ScatterPlan();
  }
};

struct ScatterAddBackward : Node {
  Tensor idx, w;  // w undefined for weight 1
  ScatterAddBackward() : Node("scatter_add") {}
  std::vector<Tensor> backward(const Tensor& g) override {
    return {gather_impl("scatter_add", g.contiguous(), idx, w, false)};
  }
  void release() override { idx = w = Tensor(); }
};

void check_gather_args(const char* op, const Tensor& x, const Tensor& idx) {
  check_float(op, "x", x);
  check_index(op, "idx", idx, x);
  WAFFLE_CHECK(x.ndim() == 3, op, ": x ", x.describe(), " needs [B, C, M] (reshape a grid [B, C, H, W] to ",
               "[B, C, H*W])");
  WAFFLE_CHECK(idx.ndim() >= 2 && idx.size(0) == x.size(0), op, ": idx ", idx.describe(),
               " needs [B, P, ...] with B = ", x.size(0), " as x ", x.describe());
}

// weight: undefined, or [B, N] like x. Returns it contiguous.
Tensor checked_weight(const char* op, const Tensor& x, const Tensor& weight) {
  if (!weight.defined()) return Tensor();
  check_float(op, "weight", weight);
  check_same(op, x, "x", weight, "weight");
  check_shape(op, "weight", weight, {x.size(0), x.size(2)});
  return weight.detach().contiguous();
}

void check_scatter_args(const char* op, const Tensor& x, const Tensor& idx, int64_t cells) {
  check_float(op, "x", x);
  check_index(op, "idx", idx, x);
  WAFFLE_CHECK(x.ndim() == 3, op, ": x ", x.describe(), " needs [B, C, N]");
  check_shape(op, "idx", idx, {x.size(0), x.size(2)});
  WAFFLE_CHECK(cells >= 1, op, ": cells = ", cells, " must be positive");
}

Tensor scatter_with_plan(const char* op, const Tensor& x_in, const ScatterPlan& plan, const Tensor& weight) {
  Tensor x = x_in.contiguous();
  Tensor w = checked_weight(op, x, weight);
  Tensor y = scatter_impl(op, x, plan, w);
  if (auto n = make_node<ScatterAddBackward>({&x_in})) {
    n->idx = plan.idx;
    n->w = w;
    attach(y, n);
  }
  return y;
}

struct MaxKBackward : Node {
  Tensor arg;  // i32 [B, C, N]: the first argmax of each row
  Shape x_shape;
  MaxKBackward() : Node("max_k") {}
  std::vector<Tensor> backward(const Tensor& g_in) override {
    Tensor g = g_in.contiguous();
    Tensor dx = Tensor::empty(x_shape, g.dtype(), g.device());
    kernels::MaxKShape sh{g.numel(), x_shape[3]};
    WAFFLE_DISPATCH("max_k", g, T, kc::max_k_bwd<T>(g.data<T>(), arg.data<int32_t>(), dx.data<T>(), sh),
                    kg::max_k_bwd(g.data<float>(), arg.data<int32_t>(), dx.data<float>(), sh, stream));
    return {dx};
  }
  void release() override { arg = Tensor(); }
};

}  // namespace

Tensor self_index(int64_t B, int64_t N, int64_t K, Device device) {
  std::vector<int32_t> v(B * N * K);
  for (int64_t i = 0; i < B * N * K; ++i) v[i] = static_cast<int32_t>((i / K) % N);
  return Tensor::from_vector(v, {B, N * K}, device);
}

Tensor gather(const Tensor& x_in, const Tensor& idx_in) {
  const char* op = "gather";
  check_gather_args(op, x_in, idx_in);
  Tensor x = x_in.contiguous(), idx = idx_in.contiguous();
  Tensor y = gather_impl(op, x, idx, Tensor(), true);
  if (auto n = make_node<GatherBackward>({&x_in})) {
    n->idx = idx.reshape({idx.size(0), idx.numel() / std::max<int64_t>(1, idx.size(0))});
    n->M = x.size(2);
    attach(y, n);
  }
  return y;
}

ScatterPlan scatter_plan(const Tensor& idx_in, int64_t cells) {
  const char* op = "scatter_plan";
  check_defined(op, "idx", idx_in);
  WAFFLE_CHECK(idx_in.dtype() == DType::I32 && idx_in.ndim() == 2, op, ": idx ", idx_in.describe(),
               " needs i32 [B, N]");
  WAFFLE_CHECK(cells >= 1, op, ": cells = ", cells, " must be positive");
  return build_plan(op, idx_in.contiguous(), cells, "cells");
}

Tensor gather(const Tensor& x_in, const ScatterPlan& plan) {
  const char* op = "gather";
  WAFFLE_CHECK(plan.defined(), op, ": the plan is empty (build it with ops::scatter_plan)");
  check_gather_args(op, x_in, plan.idx);
  WAFFLE_CHECK(x_in.size(2) == plan.cells, op, ": x ", x_in.describe(), " has ", x_in.size(2),
               " cells but the plan was built for ", plan.cells);
  Tensor x = x_in.contiguous();
  Tensor y = gather_impl(op, x, plan.idx, Tensor(), false);
  if (auto n = make_node<GatherBackward>({&x_in})) {
    n->idx = plan.idx;
    n->plan = plan;
    n->M = plan.cells;
    attach(y, n);
  }
  return y;
}

Tensor scatter_add(const Tensor& x, const Tensor& idx, const Tensor& weight, int64_t cells) {
  const char* op = "scatter_add";
  check_scatter_args(op, x, idx, cells);
  return scatter_with_plan(op, x, build_plan(op, idx.contiguous(), cells, "cells"), weight);
}

Tensor scatter_add(const Tensor& x, const ScatterPlan& plan, const Tensor& weight) {
  const char* op = "scatter_add";
  WAFFLE_CHECK(plan.defined(), op, ": the plan is empty (build it with ops::scatter_plan)");
  check_scatter_args(op, x, plan.idx, plan.cells);
  return scatter_with_plan(op, x, plan, weight);
}

Tensor max_k(const Tensor& x_in) {
  const char* op = "max_k";
  check_float(op, "x", x_in);
  WAFFLE_CHECK(x_in.ndim() == 4 && x_in.size(3) >= 1, op, ": x ", x_in.describe(),
               " needs [B, C, N, K] with K >= 1");
  Tensor x = x_in.contiguous();
  Tensor y = Tensor::empty({x.size(0), x.size(1), x.size(2)}, x.dtype(), x.device());
  const bool grad = any_requires_grad({&x_in});
  Tensor arg = grad ? Tensor::empty(y.shape(), DType::I32, x.device()) : Tensor();
  int32_t* ap = grad ? arg.data<int32_t>() : nullptr;
  kernels::MaxKShape sh{y.numel(), x.size(3)};
  WAFFLE_DISPATCH(op, x, T, kc::max_k_fwd<T>(x.data<T>(), y.data<T>(), ap, sh),
                  kg::max_k_fwd(x.data<float>(), y.data<float>(), ap, sh, stream));
  if (auto n = make_node<MaxKBackward>({&x_in})) {
    n->arg = arg;
    n->x_shape = x.shape();
    attach(y, n);
  }
  return y;
}

Tensor argmax_channels(const Tensor& x_in) {
  const char* op = "argmax_channels";
  check_float(op, "x", x_in);
  WAFFLE_CHECK(x_in.ndim() == 3 && x_in.size(1) >= 1, op, ": x ", x_in.describe(), " needs [B, C, N] with C >= 1");
  Tensor x = x_in.contiguous();
  const int64_t B = x.size(0), C = x.size(1), N = x.size(2);
  Tensor y = Tensor::empty({B, N}, DType::I32, x.device());
  WAFFLE_DISPATCH(op, x, T, kc::argmax_channels<T>(x.data<T>(), y.data<int32_t>(), B, C, N),
                  kg::argmax_channels(x.data<float>(), y.data<int32_t>(), B, C, N, stream));
  return y;
}

}  // namespace waffle::ops
