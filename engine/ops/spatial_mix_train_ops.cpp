// spatial_mix_train over kernels/spatial_mix_train: a training layer's spatial mix (BatchNorm
// with the batch's statistics, grid_filter, LayerScale, DropPath and the residual add) as one
// op; backward keeps x and the grid at its cells (the hidden layer is made again).
#include "engine/ops/grid_cells.h"
#include "engine/ops/op_util.h"
#include "kernels/spatial_mix_train.h"

namespace waffle::ops {
namespace kc = kernels::cpu;
namespace kg = kernels::cuda;
using namespace waffle::detail;

namespace {

struct Params {  // the op's tensors, contiguous
  Tensor bn_weight, bn_bias, w1, b1, w2, b2, scale, keep;
  double momentum = 0.1, eps = 1e-5;
  template <class T> kernels::SpatialMixTrainParams<T> view(const Tensor& rm, const Tensor& rv) const {
    kernels::SpatialMixTrainParams<T> p;
    p.bn_weight = bn_weight.data<T>(), p.bn_bias = bn_bias.data<T>(), p.w1 = w1.data<T>(), p.b1 = b1.data<T>();
    p.w2 = w2.data<T>(), p.b2 = b2.data<T>(), p.scale = scale.data<T>();
    p.running_mean = mut_ptr<T>(rm), p.running_var = mut_ptr<T>(rv);
    p.keep = keep.defined() ? keep.data<T>() : nullptr;
    p.momentum = momentum, p.eps = eps;
    return p;
  }
};

// Inputs: x, bn weight, bn bias, w1, b1, w2, b2, scale (the cell weights take no gradient).
struct SpatialMixTrainBackward : Node {
  ScatterPlan plan;
  Tensor x, weight, grid, mean, invstd;
  Params p;
  std::shared_ptr<const GridCellLists> cells;
  kernels::GridFilterShape s;
  SpatialMixTrainBackward() : Node("spatial_mix_train") {}
  std::vector<Tensor> backward(const Tensor& g_in) override {
    const Tensor g = g_in.contiguous();
    std::vector<Tensor> d;
    for (size_t i = 0; i < input_shapes.size(); ++i)
      d.push_back(needs_grad(int(i)) ? Tensor::empty(input_shapes[i], g.dtype(), g.device()) : Tensor());
    const kernels::ScatterPlanView v = view_of(plan);
    const int32_t* idx = plan.idx.data<int32_t>();
    WAFFLE_DISPATCH("spatial_mix_train", g, T,
                    kc::spatial_mix_train_bwd<T>(
                        g.data<T>(), x.data<T>(), idx, v, weight.data<T>(), p.view<T>(Tensor(), Tensor()), cells->view,
                        s, grid.data<T>(), mean.data<T>(), invstd.data<T>(), grads<T>(d),
                        empty_like(x).data<T>()),
                    [&] {
                      Tensor scratch = Tensor::empty({kg::grid_filter_scratch_floats(s, cells->view)}, DType::F32,
                                                     g.device());
                      kg::spatial_mix_train_bwd(g.data<float>(), x.data<float>(), idx, v, weight.data<float>(),
                                                p.view<float>(Tensor(), Tensor()), cells->view, s, grid.data<float>(),
                                                mean.data<float>(), invstd.data<float>(), grads<float>(d),
                                                scratch.data<float>(), stream);
                    }());
    return d;
  }
  template <class T> static kernels::SpatialMixTrainGrads<T> grads(const std::vector<Tensor>& d) {
    return {mut_ptr<T>(d[0]), mut_ptr<T>(d[1]), mut_ptr<T>(d[2]), mut_ptr<T>(d[3]),
            mut_ptr<T>(d[4]), mut_ptr<T>(d[5]), mut_ptr<T>(d[6]), mut_ptr<T>(d[7])};
  }
  void release() override {
    plan = ScatterPlan();
    x = weight = grid = mean = invstd = Tensor();
    p = Params();
    cells.reset();
  }
};

}  // namespace

Tensor spatial_mix_train(const Tensor& x_in, const BatchNormArgs& bn, const ScatterPlan& plan,
                         const Tensor& weight_in, const Tensor& w1, const Tensor& b1, const Tensor& w2,
                         const Tensor& b2, int64_t H, int64_t W, const Tensor& scale,
                         const std::vector<double>& keep) {
  const char* op = "spatial_mix_train";
  const kernels::GridFilterShape s = detail::check_filter_args(op, x_in, plan, weight_in, w1, b1, w2, b2, H, W);
  check_training_batch_norm(op, bn, x_in);
  check_vector(op, "scale", scale, x_in, s.C);
  check_sample_factors(op, keep, s.B);

  const Tensor x = x_in.contiguous(), weight = weight_in.contiguous();
  Params p{bn.weight.contiguous(), bn.bias.contiguous(), w1.contiguous(), b1.contiguous(), w2.contiguous(),
           b2.contiguous(), scale.contiguous().reshape({s.C}), sample_factors(keep, x), bn.momentum, bn.eps};
  const std::shared_ptr<const GridCellLists> cells = detail::cell_lists(plan, s.B, H, W);
  const kernels::GridCells& view = cells->view;
  Tensor grid = detail::compact_cells(x, s, view.n_occ);
  Tensor hidden = Tensor::empty({s.C * view.n_need}, x.dtype(), x.device());  // the forward's only
  Tensor y = empty_like(x), mean = Tensor::empty({s.C}, x.dtype(), x.device()), invstd = empty_like(mean);
  const kernels::ScatterPlanView v = view_of(plan);
  const int32_t* idx = plan.idx.data<int32_t>();
  WAFFLE_DISPATCH(op, x, T,
                  kc::spatial_mix_train_fwd<T>(x.data<T>(), idx, v, weight.data<T>(),
                                               p.view<T>(bn.running_mean, bn.running_var), view, s, grid.data<T>(),
                                               hidden.data<T>(), y.data<T>(), mean.data<T>(), invstd.data<T>(),
                                               empty_like(x).data<T>()),
                  [&] {
                    Tensor scratch = Tensor::empty({kg::grid_filter_scratch_floats(s, view)}, DType::F32, x.device());
                    kg::spatial_mix_train_fwd(x.data<float>(), idx, v, weight.data<float>(),
                                              p.view<float>(bn.running_mean, bn.running_var), view, s,
                                              grid.data<float>(), hidden.data<float>(), y.data<float>(),
                                              mean.data<float>(), invstd.data<float>(), scratch.data<float>(), stream);
                  }());
  if (auto n = make_node<SpatialMixTrainBackward>({&x_in, &bn.weight, &bn.bias, &w1, &b1, &w2, &b2, &scale})) {
    n->plan = plan;
    n->x = x.detach();
    n->weight = weight.detach();
    n->grid = grid;
    n->mean = mean;
    n->invstd = invstd;
    n->p = p;
    for (Tensor* t : {&n->p.bn_weight, &n->p.bn_bias, &n->p.w1, &n->p.b1, &n->p.w2, &n->p.b2, &n->p.scale})
      *t = t->detach();
    n->cells = cells;
    n->s = s;
    attach(y, n);
  }
  return y;
}

}  // namespace waffle::ops
