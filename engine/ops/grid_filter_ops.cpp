// grid_filter over kernels/grid_filter: the spatial mix's grid branch on the cells it touches
// (training and the unfolded model), its backward on the same lists.
#include <algorithm>

#include "engine/ops/grid_cells.h"
#include "engine/ops/op_util.h"

namespace waffle::ops {
namespace kc = kernels::cpu;
namespace kg = kernels::cuda;
using namespace waffle::detail;

namespace {

// The forward's folded residual (none when res is undefined).
template <class T>
kernels::GridFilterResidual<T> forward_residual(const Tensor& res, const Tensor& scale, const Tensor& keep) {
  if (!res.defined()) return {};
  return {res.data<T>(), scale.data<T>(), keep.defined() ? keep.data<T>() : nullptr};
}

GridCellLists make_cell_lists(const ScatterPlan& plan, int64_t B, int64_t H, int64_t W) {
  GridCellLists l;
  const Device d = plan.idx.device();
  if (d == Device::CUDA) {
    WAFFLE_CUDA_ONLY({
      const int64_t keys = B * H * W;
      l.occ = Tensor::empty({keys}, DType::I32, d);
      l.need = Tensor::empty({keys}, DType::I32, d);
      l.at_occ = Tensor::empty({keys}, DType::I32, d);
      l.at_need = Tensor::empty({keys}, DType::I32, d);
      l.view = kg::grid_cells(plan.offsets.data<int32_t>(), B, H, W, l.occ.data<int32_t>(), l.need.data<int32_t>(),
                              l.at_occ.data<int32_t>(), l.at_need.data<int32_t>(), stream());
      // The neighbour tables and cell positions once a plan (its layers share them), not a call.
      const int64_t N = plan.idx.size(1);
      l.tables = Tensor::empty({kg::grid_tables_ints(l.view, B, N)}, DType::I32, d);
      kg::grid_tables(l.view, plan.idx.data<int32_t>(), view_of(plan), B, N, H, W, l.tables.data<int32_t>(), stream());
    });
    return l;
  }
  std::vector<int32_t> occ, need, at_occ, at_need;
  kc::grid_cells(plan.offsets.data<int32_t>(), B, H, W, occ, need, at_occ, at_need);
  l.occ = Tensor::from_vector(occ, {int64_t(occ.size())});
  l.need = Tensor::from_vector(need, {int64_t(need.size())});
  l.at_occ = Tensor::from_vector(at_occ, {int64_t(at_occ.size())});
  l.at_need = Tensor::from_vector(at_need, {int64_t(at_need.size())});
  l.view = {l.occ.data<int32_t>(), l.need.data<int32_t>(), l.at_occ.data<int32_t>(), l.at_need.data<int32_t>(),
            int64_t(occ.size()), int64_t(need.size())};
  return l;
}

struct GridFilterBackward : Node {
  ScatterPlan plan;
  Tensor weight, w1, w2, grid, hidden;  // grid, hidden: [C, n_occ] and [C, n_need] at their start
  Tensor b2, scale, keep;               // with the residual folded in (scale defined)
  std::shared_ptr<const GridCellLists> cells;
  kernels::GridFilterShape s;
  GridFilterBackward() : Node("grid_filter") {}
  std::vector<Tensor> backward(const Tensor& g_in) override {
    const Tensor g = g_in.contiguous();
    auto want = [&](int i, const Shape& shape) {
      return needs_grad(i) ? Tensor::empty(shape, g.dtype(), g.device()) : Tensor();
    };
    Tensor gx = want(0, {s.B, s.C, s.N}), gw1 = want(2, {s.C, 1, 3, 3}), gb1 = want(3, {s.C}),
           gw2 = want(4, {s.C, 1, 3, 3}), gb2 = want(5, {s.C});
    Tensor gscale = scale.defined() ? want(7, {s.C}) : Tensor();  // shaped as the input's below
    const kernels::ScatterPlanView v = view_of(plan);
    const int32_t* idx = plan.idx.data<int32_t>();
    WAFFLE_DISPATCH("grid_filter", g, T,
                    kc::grid_filter_bwd<T>(g.data<T>(), idx, v, weight.data<T>(), w1.data<T>(), w2.data<T>(),
                                           cells->view, s, grid.data<T>(), hidden.data<T>(), mut_ptr<T>(gx),
                                           mut_ptr<T>(gw1), mut_ptr<T>(gb1), mut_ptr<T>(gw2), mut_ptr<T>(gb2),
                                           residual<T>(gscale)),
                    [&] {
                      Tensor scratch = Tensor::empty({kg::grid_filter_scratch_floats(s, cells->view)}, DType::F32,
                                                     g.device());
                      kg::grid_filter_bwd(g.data<float>(), idx, v, weight.data<float>(), w1.data<float>(),
                                          w2.data<float>(), cells->view, s, grid.data<float>(), hidden.data<float>(),
                                          mut_ptr<float>(gx), mut_ptr<float>(gw1), mut_ptr<float>(gb1),
                                          mut_ptr<float>(gw2), mut_ptr<float>(gb2), scratch.data<float>(), stream,
                                          residual<float>(gscale));
                    }());
    if (!scale.defined()) return {gx, Tensor(), gw1, gb1, gw2, gb2, Tensor(), Tensor()};
    return {gx, Tensor(), gw1, gb1, gw2, gb2, needs_grad(6) ? g_in : Tensor(),
            gscale.defined() ? gscale.reshape(input_shapes[7]) : Tensor()};
  }
  template <class T> kernels::GridFilterResidual<T> residual(const Tensor& gscale) const {
    if (!scale.defined()) return {};
    return {nullptr, scale.data<T>(), keep.defined() ? keep.data<T>() : nullptr, b2.data<T>(), mut_ptr<T>(gscale)};
  }
  void release() override {
    plan = ScatterPlan();
    weight = w1 = w2 = grid = hidden = b2 = scale = keep = Tensor();
    cells.reset();
  }
};

}  // namespace

Tensor grid_filter(const Tensor& x_in, const ScatterPlan& plan, const Tensor& weight_in, const Tensor& w1_in,
                   const Tensor& b1_in, const Tensor& w2_in, const Tensor& b2_in, int64_t H, int64_t W,
                   const GridFilterResidual* residual) {
  const char* op = "grid_filter";
  const kernels::GridFilterShape s = detail::check_filter_args(op, x_in, plan, weight_in, w1_in, b1_in, w2_in, b2_in, H, W);
  Tensor res, res_scale, keep;  // the residual folded in
  if (residual) {
    check_float(op, "residual", residual->x);
    check_same(op, x_in, "x", residual->x, "residual");
    check_shape(op, "residual", residual->x, {s.B, s.C, s.N});
    check_vector(op, "scale", residual->scale, x_in, s.C);
    check_sample_factors(op, residual->keep, s.B);
    res = residual->x.contiguous();
    res_scale = residual->scale.contiguous().reshape({s.C});
    keep = sample_factors(residual->keep, x_in);
  }
  const Tensor x = x_in.contiguous(), weight = weight_in.contiguous(), w1 = w1_in.contiguous(),
               b1 = b1_in.contiguous(), w2 = w2_in.contiguous(), b2 = b2_in.contiguous();
  const std::shared_ptr<const GridCellLists> cells = detail::cell_lists(plan, s.B, H, W);
  const kernels::GridCells& view = cells->view;
  Tensor grid = detail::compact_cells(x, s, view.n_occ), hidden = detail::compact_cells(x, s, view.n_need);
  Tensor y = Tensor::empty({s.B, s.C, s.N}, x.dtype(), x.device());
  const kernels::ScatterPlanView v = view_of(plan);
  const int32_t* idx = plan.idx.data<int32_t>();
  WAFFLE_DISPATCH(op, x, T,
                  kc::grid_filter_fwd<T>(x.data<T>(), idx, v, weight.data<T>(), w1.data<T>(), b1.data<T>(),
                                         w2.data<T>(), b2.data<T>(), view, s, grid.data<T>(),
                                         hidden.data<T>(), y.data<T>(), forward_residual<T>(res, res_scale, keep)),
                  [&] {
                    Tensor scratch =
                        Tensor::empty({kg::grid_filter_scratch_floats(s, view)}, DType::F32, x.device());
                    kg::grid_filter_fwd(x.data<float>(), idx, v, weight.data<float>(), w1.data<float>(),
                                        b1.data<float>(), w2.data<float>(), b2.data<float>(), view, s,
                                        grid.data<float>(), hidden.data<float>(), y.data<float>(),
                                        scratch.data<float>(), stream, forward_residual<float>(res, res_scale, keep));
                  }());
  const Tensor none;
  if (auto n = make_node<GridFilterBackward>({&x_in, &weight_in, &w1_in, &b1_in, &w2_in, &b2_in,
                                              residual ? &residual->x : &none, residual ? &residual->scale : &none})) {
    n->plan = plan;
    n->weight = weight.detach();
    n->w1 = w1.detach();
    n->w2 = w2.detach();
    n->grid = grid;
    n->hidden = hidden;
    n->cells = cells;
    n->s = s;
    if (residual) {
      n->b2 = b2.detach();
      n->scale = res_scale.detach();
      n->keep = keep;
    }
    attach(y, n);
  }
  return y;
}

namespace detail {

std::shared_ptr<const GridCellLists> cell_lists(const ScatterPlan& plan, int64_t B, int64_t H, int64_t W) {
  GridCellCache& cache = *plan.grid_cache;
  if (!cache.lists || cache.W != W) {
    cache.lists = std::make_shared<const GridCellLists>(make_cell_lists(plan, B, H, W));
    cache.W = W;
  }
  return cache.lists;
}

kernels::GridFilterShape check_filter_args(const char* op, const Tensor& x_in, const ScatterPlan& plan,
                                           const Tensor& weight_in, const Tensor& w1_in, const Tensor& b1_in,
                                           const Tensor& w2_in, const Tensor& b2_in, int64_t H, int64_t W) {
  check_float(op, "x", x_in);
  WAFFLE_CHECK(x_in.ndim() == 3, op, ": x is ", x_in.describe(), ", expected [B, C, N]");
  const kernels::GridFilterShape s{x_in.size(0), x_in.size(1), x_in.size(2), H, W};
  const bool plan_ok = plan.defined() && plan.cells == H * W && plan.idx.shape() == Shape{s.B, s.N} &&
                       plan.idx.device() == x_in.device();
  WAFFLE_CHECK(plan_ok, op, ": the plan must index x's ", s.B, " x ", s.N, " points into ", H, " x ", W,
               " cells on ", device_name(x_in.device()), ", got ", plan.defined() ? plan.idx.describe() : "no plan",
               " with ", plan.cells, " cells");
  for (auto [t, name] : {std::pair{&weight_in, "weight"}, {&w1_in, "w1"}, {&b1_in, "b1"}, {&w2_in, "w2"},
                         {&b2_in, "b2"}}) {
    check_float(op, name, *t);
    check_same(op, x_in, "x", *t, name);
  }
  check_shape(op, "weight", weight_in, {s.B, s.N});
  check_shape(op, "w1", w1_in, {s.C, 1, 3, 3});
  check_shape(op, "w2", w2_in, {s.C, 1, 3, 3});
  check_shape(op, "b1", b1_in, {s.C});
  check_shape(op, "b2", b2_in, {s.C});
  return s;
}

Tensor compact_cells(const Tensor& like, const kernels::GridFilterShape& s, int64_t n) {
  const int64_t step = std::max<int64_t>(1024, s.B * s.H * s.W / 16), cap = (n + step - 1) / step * step;
  return Tensor::empty({s.C * cap}, like.dtype(), like.device());
}

}  // namespace detail

}  // namespace waffle::ops
