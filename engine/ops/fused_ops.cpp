// Fused inference blocks over kernels/fused: edge_conv_max (the embedding's neighbourhood
// branch), channel_mlp (the channel mix) and spatial_mix (the spatial mix). On CUDA, channel_mlp
// in strict fp32 is a composition of the engine's CUDA kernels (cuBLAS products dominate it);
// in TF32 it is one kernel (kernels/cuda/channel_mlp.cu); spatial_mix is three passes
// (kernels/cuda/spatial_mix.cu). Their forwards never hold the wide intermediates;
// their backwards recompute the block through the unfused ops (gather, conv1x1, relu, max_k, add)
// and run those ops' backwards, so training through them costs what the unfused graph costs.
// With TokenLayout::ChannelsLast the tokens are [B, N, C] (kernels/fused_last.h); the backwards
// transpose them to the unfused ops' layout and back.
// (The network trains through the unfused ops anyway: BatchNorm statistics in training need the
// neighbourhood tensor; the fused forms serve the folded inference model.)
#include <cstdint>

#include "engine/ops/index_check.h"
#include "engine/ops/op_util.h"
#include "kernels/fused.h"
#include "kernels/fused_last.h"
#include "kernels/index.h"

namespace waffle::ops {
using namespace waffle::detail;

namespace {

// A [rows, cols] weight, also accepted in conv form [rows, cols, 1, ...].
void check_matrix(const char* op, const char* name, const Tensor& w, int64_t rows, int64_t cols) {
  bool ok = w.ndim() >= 2 && w.size(0) == rows && w.size(1) == cols;
  for (int d = 2; ok && d < w.ndim(); ++d) ok = w.size(d) == 1;
  WAFFLE_CHECK(ok, op, ": '", name, "' is ", w.describe(), ", expected [", rows, ", ", cols, "] (or [", rows,
               ", ", cols, ", 1])");
}

void check_vector(const char* op, const char* name, const Tensor& v, int64_t n) {
  WAFFLE_CHECK(v.numel() == n, op, ": '", name, "' is ", v.describe(), ", expected ", n, " elements");
}

// Leaf copies for a recomputing backward: detached, requiring grad only where asked.
Tensor leaf(const Tensor& t, bool grad) {
  Tensor l = t.detach();
  if (grad) l.set_requires_grad(true);
  return l;
}

// Tokens are f32 (f64 on the CPU), or f16 for the CUDA channels-last trunk (--precision fp16).
// Returns whether they are f16.
bool check_tokens(const char* op, const Tensor& x, TokenLayout l) {
  check_defined(op, "x", x);
  if (x.dtype() != DType::F16) {
    check_float(op, "x", x);
    return false;
  }
  WAFFLE_CHECK(x.is_cuda() && is_last(l), op, ": x is ", x.describe(),
               "; f16 tokens are for the CUDA channels-last trunk (cast to f32 elsewhere)");
  return true;
}
// A parameter on x's device, of dtype `want`.
void check_param(const char* op, const Tensor& x, const Tensor& t, const char* name, DType want) {
  WAFFLE_CHECK(t.device() == x.device() && t.dtype() == want, op, ": '", name, "' is ", t.describe(), ", expected ",
               dtype_name(want), " on ", device_name(x.device()), " with x ", x.describe());
}
// Whether t's data allows the CUDA kernels' 16-byte vector accesses.
bool aligned16(const Tensor& t) { return reinterpret_cast<uintptr_t>(t.data_ptr()) % 16 == 0; }

Tensor edge_conv_max_unfused(const Tensor& x, const Tensor& nbr, const Tensor& w1, const Tensor& b1,
                             const Tensor& w2, int64_t K) {
  const int64_t B = x.size(0), C = x.size(1), N = x.size(2);
  Tensor rel = sub(gather(x, nbr), gather(x, self_index(B, N, K, x.device()))).reshape({B, C, N, K});
  Tensor h = relu(conv1x1(rel, w1.reshape({w1.size(0), C}), b1));
  return max_k(conv1x1(h, w2.reshape({w2.size(0), w2.size(1)})));
}

struct EdgeConvMaxBackward : Node {
  Tensor x, nbr, w1, b1, w2;
  int64_t K = 0;
  EdgeConvMaxBackward() : Node("edge_conv_max") {}
  std::vector<Tensor> backward(const Tensor& g) override {
    EnableGradGuard on;
    Tensor lx = leaf(x, needs_grad(0)), lw1 = leaf(w1, needs_grad(2)), lb1 = leaf(b1, needs_grad(3)),
           lw2 = leaf(w2, needs_grad(4));
    run_backward(edge_conv_max_unfused(lx, nbr, lw1, lb1, lw2, K), g);
    return {lx.grad(), Tensor(), lw1.grad(), lb1.grad(), lw2.grad()};
  }
  void release() override { x = nbr = w1 = b1 = w2 = Tensor(); }
};

Tensor channel_mlp_unfused(const Tensor& x, const Tensor& w1, const Tensor& b1, const Tensor& w2,
                           const Tensor& b2) {
  Tensor h = relu(conv1x1(x, w1.reshape({w1.size(0), w1.size(1)}), b1));
  return add(conv1x1(h, w2.reshape({w2.size(0), w2.size(1)}), b2), x);
}

struct ChannelMlpBackward : Node {
  Tensor x, w1, b1, w2, b2;
  TokenLayout layout = TokenLayout::ChannelsFirst;
  ChannelMlpBackward() : Node("channel_mlp") {}
  std::vector<Tensor> backward(const Tensor& g) override {
    EnableGradGuard on;
    Tensor lx = leaf(x, needs_grad(0)), lw1 = leaf(w1, needs_grad(1)), lb1 = leaf(b1, needs_grad(2)),
           lw2 = leaf(w2, needs_grad(3)), lb2 = leaf(b2, needs_grad(4));
    run_backward(swap_layout(channel_mlp_unfused(swap_layout(lx, layout), lw1, lb1, lw2, lb2), layout), g);
    return {lx.grad(), lw1.grad(), lb1.grad(), lw2.grad(), lb2.grad()};
  }
  void release() override { x = w1 = b1 = w2 = b2 = Tensor(); }
};

Tensor spatial_mix_unfused(const Tensor& x, const ScatterPlan& plan, const Tensor& weight, const Tensor& scale,
                           const Tensor& shift, const Tensor& w1, const Tensor& b1, const Tensor& w2, const Tensor& b2,
                           int64_t H, int64_t W) {
  const int64_t B = x.size(0), C = x.size(1);
  // The per-channel affine x * scale + shift as an eval-mode batch norm with mean 0 and
  // variance + eps = (1 - 2^-10) + 2^-10 = 1 exactly (so its inverse deviation is exactly 1):
  // one pointwise kernel on CUDA, where a grouped 1x1 convolution issues one product per channel.
  const double eps = 1.0 / 1024;
  Tensor zeros = Tensor::zeros({C}, x.dtype(), x.device()), var = Tensor::full({C}, 1.0 - eps, x.dtype(), x.device());
  Tensor r = batch_norm(x, scale, shift, zeros, var, false, 0.1, eps);
  Tensor g = scatter_add(r, plan, weight).reshape({B, C, H, W});
  g = conv_dw3x3(relu(conv_dw3x3(g, w1, b1)), w2, b2).reshape({B, C, H * W});
  return add(x, gather(g, plan));
}

struct SpatialMixBackward : Node {
  Tensor x, weight, scale, shift, w1, b1, w2, b2;
  ScatterPlan plan;
  int64_t H = 0, W = 0;
  TokenLayout layout = TokenLayout::ChannelsFirst;
  SpatialMixBackward() : Node("spatial_mix") {}
  std::vector<Tensor> backward(const Tensor& g) override {
    EnableGradGuard on;
    Tensor lx = leaf(x, needs_grad(0)), ls = leaf(scale, needs_grad(2)), lt = leaf(shift, needs_grad(3)),
           lw1 = leaf(w1, needs_grad(4)), lb1 = leaf(b1, needs_grad(5)), lw2 = leaf(w2, needs_grad(6)),
           lb2 = leaf(b2, needs_grad(7));
    run_backward(
        swap_layout(spatial_mix_unfused(swap_layout(lx, layout), plan, weight, ls, lt, lw1, lb1, lw2, lb2, H, W), layout),
        g);
    return {lx.grad(), Tensor(), ls.grad(), lt.grad(), lw1.grad(), lb1.grad(), lw2.grad(), lb2.grad()};
  }
  void release() override {
    x = weight = scale = shift = w1 = b1 = w2 = b2 = Tensor();
    plan = ScatterPlan();
  }
};

}  // namespace

namespace {

// spatial_mix's operands checked and made contiguous (spatial_mix_grid's too).
struct SpatialMixOperands {
  kernels::SpatialMixShape s;
  bool half = false;
  Tensor x, weight, scale, shift, w1, b1, w2, b2;
};

SpatialMixOperands spatial_mix_operands(const char* op, const Tensor& x_in, const ScatterPlan& plan,
                                        const Tensor& weight_in, const Tensor& scale_in, const Tensor& shift_in,
                                        const Tensor& w1_in, const Tensor& b1_in, const Tensor& w2_in,
                                        const Tensor& b2_in, int64_t H, int64_t W, TokenLayout layout) {
  const bool last = is_last(layout), half = check_tokens(op, x_in, layout);
  WAFFLE_CHECK(x_in.ndim() == 3, op, ": x is ", x_in.describe(), last ? ", expected [B, N, C]" : ", expected [B, C, N]");
  kernels::SpatialMixShape s{x_in.size(0), x_in.size(last ? 2 : 1), x_in.size(last ? 1 : 2), H, W};
  const bool plan_ok = plan.defined() && plan.cells == H * W && plan.idx.shape() == Shape{s.B, s.N} &&
                       plan.idx.device() == x_in.device();
  WAFFLE_CHECK(plan_ok,
               op, ": the plan must index x's ", s.B, " x ", s.N, " points into ", H, " x ", W, " cells on ",
               device_name(x_in.device()), ", got ", plan.defined() ? plan.idx.describe() : "no plan", " with ",
               plan.cells, " cells");
  check_defined(op, "weight", weight_in);
  check_shape(op, "weight", weight_in, {s.B, s.N});
  for (auto [t, name] : {std::pair{&scale_in, "scale"}, {&shift_in, "shift"}, {&b1_in, "b1"}, {&b2_in, "b2"}}) {
    check_defined(op, name, *t);
    check_vector(op, name, *t, s.C);
  }
  for (auto [t, name] : {std::pair{&w1_in, "w1"}, {&w2_in, "w2"}}) {
    check_defined(op, name, *t);
    check_shape(op, name, *t, {s.C, 1, 3, 3});
  }
  for (auto [t, name] : {std::pair{&weight_in, "weight"}, {&scale_in, "scale"}, {&shift_in, "shift"}, {&w1_in, "w1"},
                         {&b1_in, "b1"}, {&w2_in, "w2"}, {&b2_in, "b2"}})
    check_param(op, x_in, *t, name, half ? DType::F32 : x_in.dtype());  // f16 tokens: f32 parameters
  return {s,
          half,
          x_in.contiguous(),
          weight_in.contiguous(),
          scale_in.contiguous(),
          shift_in.contiguous(),
          w1_in.contiguous(),
          b1_in.contiguous(),
          w2_in.contiguous(),
          b2_in.contiguous()};
}

// The CUDA channels-last passes of the spatial mix (`stages`: all three, or the scatter and the
// pair into `filtered`); y only for the gather.
[[maybe_unused]] void spatial_mix_last_cuda(const SpatialMixOperands& o, const ScatterPlan& plan, void* y,
                                            void* filtered, unsigned stages) {  // (unused without CUDA)
  WAFFLE_CUDA_ONLY({
    const kernels::SpatialMixShape& s = o.s;
    const Tensor& x = o.x;
    Tensor grid = Tensor::empty({s.B, s.C * s.H * s.W}, x.dtype(), x.device());
    Tensor part = Tensor::empty({kernels::cuda::spatial_mix_last_part_floats(s)}, DType::F32, x.device());
    Tensor& counters = plan.grid_cache->scatter_counters;  // (the plan's layers run on one stream)
    const int64_t chunks = kernels::cuda::spatial_mix_last_counters(s);
    if (!counters.defined() || counters.numel() != chunks || counters.device() != x.device())
      counters = Tensor::zeros({chunks}, DType::I32, x.device());
    auto* counts = reinterpret_cast<unsigned*>(counters.data<int32_t>());
    const kernels::ScatterPlanView v = view_of(plan);
    // The plan checked idx when it was built: no bad-index word, no sync.
    if (o.half) {
      kernels::cuda::spatial_mix_last_fwd_f16(x.data_ptr(), plan.idx.data<int32_t>(), v, o.weight.data<float>(),
                                              o.scale.data<float>(), o.shift.data<float>(), o.w1.data<float>(),
                                              o.b1.data<float>(), o.w2.data<float>(), o.b2.data<float>(), y,
                                              grid.data_ptr(), filtered, part.data<float>(), s, detail::stream(), stages,
                                              counts);
    } else {
      kernels::cuda::spatial_mix_last_fwd(x.data<float>(), plan.idx.data<int32_t>(), v, o.weight.data<float>(),
                                          o.scale.data<float>(), o.shift.data<float>(), o.w1.data<float>(),
                                          o.b1.data<float>(), o.w2.data<float>(), o.b2.data<float>(),
                                          static_cast<float*>(y), grid.data<float>(), static_cast<float*>(filtered),
                                          part.data<float>(), s, detail::stream(), stages, counts);
    }
  });
}

}  // namespace

Tensor spatial_mix(const Tensor& x_in, const ScatterPlan& plan, const Tensor& weight_in, const Tensor& scale_in,
                   const Tensor& shift_in, const Tensor& w1_in, const Tensor& b1_in, const Tensor& w2_in,
                   const Tensor& b2_in, int64_t H, int64_t W, TokenLayout layout) {
  const char* op = "spatial_mix";
  const bool last = is_last(layout);
  const SpatialMixOperands o =
      spatial_mix_operands(op, x_in, plan, weight_in, scale_in, shift_in, w1_in, b1_in, w2_in, b2_in, H, W, layout);
  const kernels::SpatialMixShape& s = o.s;
  const bool half = o.half;
  const Tensor &x = o.x, &weight = o.weight, &scale = o.scale, &shift = o.shift, &w1 = o.w1, &b1 = o.b1, &w2 = o.w2,
               &b2 = o.b2;
  Tensor y = empty_like(x);
  const kernels::ScatterPlanView v = view_of(plan);
  WAFFLE_DISPATCH(op, x, T,
                  {
                    auto* fwd = last ? kernels::cpu::spatial_mix_last_fwd<T> : kernels::cpu::spatial_mix_fwd<T>;
                    fwd(x.data<T>(), plan.idx.data<int32_t>(), v, weight.data<T>(), scale.data<T>(), shift.data<T>(),
                        w1.data<T>(), b1.data<T>(), w2.data<T>(), b2.data<T>(), y.data<T>(), s);
                  },
                  {
                    Tensor filtered = Tensor::empty({s.B, s.C * H * W}, x.dtype(), x.device());
                    if (last) {
                      spatial_mix_last_cuda(o, plan, y.data_ptr(), filtered.data_ptr(),
                                            kernels::cuda::kAllSpatialStages);
                    } else {
                      Tensor grid = Tensor::empty({s.B, s.C * H * W}, x.dtype(), x.device());
                      kernels::cuda::spatial_mix_fwd(
                          x.data<float>(), plan.idx.data<int32_t>(), v, weight.data<float>(), scale.data<float>(),
                          shift.data<float>(), w1.data<float>(), b1.data<float>(), w2.data<float>(),
                          b2.data<float>(), y.data<float>(), grid.data<float>(), filtered.data<float>(), s, stream);
                    }
                  });
  if (half) return y;  // not differentiable: an inference storage mode
  if (auto n = make_node<SpatialMixBackward>({&x_in, &weight_in, &scale_in, &shift_in, &w1_in, &b1_in, &w2_in, &b2_in})) {
    n->x = x.detach();
    n->weight = weight.detach();
    n->scale = scale.detach();
    n->shift = shift.detach();
    n->w1 = w1.detach();
    n->b1 = b1.detach();
    n->w2 = w2.detach();
    n->b2 = b2.detach();
    n->plan = plan;
    n->H = H;
    n->W = W;
    n->layout = layout;
    attach(y, n);
  }
  return y;
}

Tensor spatial_mix_grid(const Tensor& x_in, const ScatterPlan& plan, const Tensor& weight_in, const Tensor& scale_in,
                        const Tensor& shift_in, const Tensor& w1_in, const Tensor& b1_in, const Tensor& w2_in,
                        const Tensor& b2_in, int64_t H, int64_t W) {
  const char* op = "spatial_mix_grid";
  const SpatialMixOperands o = spatial_mix_operands(op, x_in, plan, weight_in, scale_in, shift_in, w1_in, b1_in, w2_in,
                                                    b2_in, H, W, TokenLayout::ChannelsLast);
  for (const Tensor* t : {&x_in, &scale_in, &shift_in, &w1_in, &b1_in, &w2_in, &b2_in})
    WAFFLE_CHECK(!(grad_enabled() && t->requires_grad()), op,
                 ": inference only (no gradient); train through spatial_mix or spatial_mix_train");
  const kernels::SpatialMixShape& s = o.s;
  Tensor filtered = Tensor::empty({s.B, H * W, s.C}, o.x.dtype(), o.x.device());
  const kernels::ScatterPlanView v = view_of(plan);
  WAFFLE_DISPATCH(op, o.x, T,
                  kernels::cpu::spatial_mix_last_grid<T>(o.x.data<T>(), v, o.weight.data<T>(), o.scale.data<T>(),
                                                         o.shift.data<T>(), o.w1.data<T>(), o.b1.data<T>(),
                                                         o.w2.data<T>(), o.b2.data<T>(), filtered.data<T>(), s),
                  spatial_mix_last_cuda(o, plan, nullptr, filtered.data_ptr(),
                                        kernels::cuda::kScatterStage | kernels::cuda::kPairStage));
  return filtered;
}

Tensor edge_conv_max(const Tensor& x_in, const Tensor& nbr_in, const Tensor& w1_in, const Tensor& b1_in,
                     const Tensor& w2_in) {
  const char* op = "edge_conv_max";
  check_float(op, "x", x_in);
  WAFFLE_CHECK(x_in.ndim() == 3, op, ": x is ", x_in.describe(), ", expected [B, C, N]");
  check_index(op, "nbr", nbr_in, x_in);
  kernels::EdgeConvShape s;
  s.B = x_in.size(0);
  s.C = x_in.size(1);
  s.N = x_in.size(2);
  WAFFLE_CHECK(nbr_in.ndim() == 2 && nbr_in.size(0) == s.B && s.N > 0 && nbr_in.size(1) % s.N == 0 &&
                   nbr_in.size(1) > 0,
               op, ": nbr is ", nbr_in.describe(), ", expected [", s.B, ", N*K] with N = ", s.N);
  s.K = nbr_in.size(1) / s.N;
  check_defined(op, "w1", w1_in);
  check_defined(op, "w2", w2_in);
  s.F = w1_in.size(0);
  s.G = w2_in.size(0);
  check_matrix(op, "w1", w1_in, s.F, s.C);
  check_matrix(op, "w2", w2_in, s.G, s.F);
  check_vector(op, "b1", b1_in, s.F);
  for (auto [t, name] : {std::pair{&w1_in, "w1"}, {&b1_in, "b1"}}) check_same(op, x_in, "x", *t, name);
  // An f16 w2 asks for fp16 products (the --precision fp16 embedding; f32 x on CUDA, not
  // differentiable) where the fp16 kernel takes the shapes; elsewhere it is widened to f32.
  bool half = w2_in.dtype() == DType::F16;
  if (half) {
    WAFFLE_CHECK(x_in.is_cuda() && w2_in.is_cuda() && x_in.dtype() == DType::F32, op, ": w2 is ", w2_in.describe(),
                 " and x ", x_in.describe(), "; an f16 w2 (fp16 products) is for f32 x on CUDA");
    WAFFLE_CUDA_ONLY(half = kernels::cuda::edge_conv_f16_supported(s));
  } else {
    check_same(op, x_in, "x", w2_in, "w2");
  }
  Tensor x = x_in.contiguous(), nbr = nbr_in.contiguous(), w1 = w1_in.contiguous(), b1 = b1_in.contiguous(),
         w2 = w2_in.contiguous();
  half = half && aligned16(w2);  // the kernel reads w2 in 16-byte pieces
  if (w2.dtype() == DType::F16 && !half) w2 = w2.to(DType::F32);
  Tensor y = Tensor::empty({s.B, s.G, s.N}, x.dtype(), x.device());
  if (!x.is_cuda()) check_cpu_range(op, nbr, s.N, "the points of x");
  WAFFLE_DISPATCH(op, x, T,
                  kernels::cpu::edge_conv_max_fwd<T>(x.data<T>(), nbr.data<int32_t>(), w1.data<T>(), b1.data<T>(),
                                                     w2.data<T>(), y.data<T>(), s),
                  {
                    BadIndexWord bad;
                    if (half) {
                      kernels::cuda::edge_conv_max_f16_fwd(x.data<float>(), nbr.data<int32_t>(), w1.data<float>(),
                                                           b1.data<float>(), w2.data_ptr(), y.data<float>(), s,
                                                           bad.ptr(), stream);
                      bad.check(op, nbr, s.N, "the points of x", /*deferrable=*/true);
                      return y;  // not differentiable: an inference precision mode
                    }
                    if (use_tf32() && kernels::cuda::edge_conv_tf32_wgmma(s)) {  // TF32 on Hopper, where on
                      kernels::cuda::edge_conv_max_tf32_wgmma_fwd(x.data<float>(), nbr.data<int32_t>(),
                                                                  w1.data<float>(), b1.data<float>(),
                                                                  w2.data<float>(), y.data<float>(), s, bad.ptr(),
                                                                  stream);
                    } else {
                      // cuBLAS's products in chunks of points, TF32 or strict: 2.2 / 4.6 ms against the
                      // SIMT tile's 7.2 ms at the model's shape (bench/RESULTS.md, session 6); a TF32
                      // form of the fp16 kernel took 6.4 ms (session 7).
                      const int64_t chunk = kernels::cuda::kEdgeConvChunkCols;
                      Tensor scratch = Tensor::empty({kernels::cuda::edge_conv_gemm_scratch_floats(s, chunk)},
                                                     DType::F32, x.device());
                      kernels::cuda::edge_conv_max_gemm_fwd(x.data<float>(), nbr.data<int32_t>(), w1.data<float>(),
                                                            b1.data<float>(), w2.data<float>(), y.data<float>(),
                                                            scratch.data<float>(), chunk, use_tf32(), s, bad.ptr(),
                                                            stream);
                    }
                    bad.check(op, nbr, s.N, "the points of x", /*deferrable=*/true);
                  });
  if (auto n = make_node<EdgeConvMaxBackward>({&x_in, &nbr_in, &w1_in, &b1_in, &w2_in})) {
    n->x = x.detach();
    n->nbr = nbr;
    n->w1 = w1.detach();
    n->b1 = b1.detach();
    n->w2 = w2.detach();
    n->K = s.K;
    attach(y, n);
  }
  return y;
}

namespace {

// channel_mlp's products checked against x (F its channels) and described: w1 [H, F], b1 [H],
// w2 [F, H], b2 [F], of x's dtype on its device.
kernels::MlpShape mlp_shape(const char* op, const Tensor& x, const Tensor& w1, const Tensor& b1, const Tensor& w2,
                            const Tensor& b2, bool last) {
  check_defined(op, "w1", w1);
  kernels::MlpShape s;
  s.B = x.size(0);
  s.F = x.size(last ? 2 : 1);
  s.N = x.size(last ? 1 : 2);
  s.H = w1.size(0);
  s.tf32 = use_tf32();
  check_matrix(op, "w1", w1, s.H, s.F);
  check_matrix(op, "w2", w2, s.F, s.H);
  check_vector(op, "b1", b1, s.H);
  check_vector(op, "b2", b2, s.F);
  for (auto [t, name] : {std::pair{&w1, "w1"}, {&b1, "b1"}, {&w2, "w2"}, {&b2, "b2"}})
    check_param(op, x, *t, name, x.dtype());  // f16 tokens: f16 weights and biases (cuBLASLt's rule)
  return s;
}

// x + grid[b, idx[b, n]] (channels-last; the spatial mix's gather and residual).
Tensor gather_residual(const char* op, const Tensor& x, const GatheredResidual& g) {
  const Tensor grid = g.grid.contiguous();
  const int64_t B = x.size(0), N = x.size(1), C = x.size(2), cells = grid.size(1);
  kernels::SpatialMixShape s{B, C, N, cells, 1};
  Tensor y = empty_like(x);
  WAFFLE_DISPATCH(op, x, T,
                  kernels::cpu::gather_add_last<T>(x.data<T>(), g.plan.idx.data<int32_t>(), grid.data<T>(),
                                                   y.data<T>(), s),
                  {
                    const unsigned gather = kernels::cuda::kGatherStage;
                    if (x.dtype() == DType::F16)
                      kernels::cuda::spatial_mix_last_fwd_f16(x.data_ptr(), g.plan.idx.data<int32_t>(), {}, nullptr,
                                                              nullptr, nullptr, nullptr, nullptr, nullptr, nullptr,
                                                              y.data_ptr(), nullptr, grid.data_ptr(), nullptr, s,
                                                              stream, gather);
                    else
                      kernels::cuda::spatial_mix_last_fwd(x.data<float>(), g.plan.idx.data<int32_t>(), {}, nullptr,
                                                          nullptr, nullptr, nullptr, nullptr, nullptr, nullptr,
                                                          y.data<float>(), nullptr, grid.data<float>(), nullptr, s,
                                                          stream, gather);
                  });
  return y;
}

}  // namespace

Tensor tf32_mlp_weights(const Tensor& w1, const Tensor& w2) {
  const char* op = "tf32_mlp_weights";
  check_defined(op, "w1", w1);
  check_defined(op, "w2", w2);
  WAFFLE_CHECK(w1.shape() == w2.shape() && w1.dtype() == w2.dtype() && w1.device() == w2.device(), op,
               ": w1 is ", w1.describe(), " and w2 ", w2.describe(), ", expected both [256, 256] on one device");
  // [256, 256] or a Conv1x1's [256, 256, 1] (the model's layers: the same rows).
  const bool shape_ok = (w1.ndim() == 2 || (w1.ndim() == 3 && w1.size(2) == 1)) && w1.size(0) == 256 && w1.size(1) == 256;
  if (!w1.is_cuda() || w1.dtype() != DType::F32 || !shape_ok) return Tensor();
  Tensor out;
  WAFFLE_CUDA_ONLY({
    kernels::MlpShape s{1, 256, 256, 1, true};
    if (!kernels::cuda::channel_mlp_last_tf32_wgmma(s)) return Tensor();
    const Tensor a = w1.contiguous(), b = w2.contiguous();
    out = Tensor::empty({kernels::cuda::kTf32ChannelMixScratch}, DType::F32, w1.device());
    kernels::cuda::channel_mlp_tf32_wgmma_weights(a.data<float>(), b.data<float>(), out.data<float>(),
                                                  detail::stream());
  });
  return out;
}

Tensor channel_mlp(const Tensor& x_in, const Tensor& w1_in, const Tensor& b1_in, const Tensor& w2_in,
                   const Tensor& b2_in, TokenLayout layout, const GatheredResidual* gathered,
                   const Tensor& tf32_weights) {
  const char* op = "channel_mlp";
  const bool prepared = tf32_weights.defined();
  WAFFLE_CHECK(!prepared || (tf32_weights.shape() == Shape{kernels::cuda::kTf32ChannelMixScratch} &&
                             tf32_weights.dtype() == DType::F32 && tf32_weights.device() == x_in.device() &&
                             tf32_weights.is_contiguous()),
               op, ": tf32_weights is ", tf32_weights.describe(), ", expected tf32_mlp_weights(w1, w2)'s [",
               kernels::cuda::kTf32ChannelMixScratch, "] f32 on ", device_name(x_in.device()));
  // The TF32 kernel's weights: the caller's, else made for this call.
  [[maybe_unused]] auto tf32_scratch = [&] {  // (unused without CUDA)
    return prepared ? tf32_weights : Tensor::empty({kernels::cuda::kTf32ChannelMixScratch}, DType::F32, x_in.device());
  };
  if (gathered) {
    check_tokens(op, x_in, layout);
    WAFFLE_CHECK(is_last(layout) && x_in.ndim() == 3, op, ": a gathered residual takes channels-last x [B, N, F], got ",
                 x_in.describe());
    const int64_t B = x_in.size(0), N = x_in.size(1), F = x_in.size(2);
    const Tensor& grid = gathered->grid;
    const ScatterPlan& plan = gathered->plan;
    check_defined(op, "grid", grid);
    WAFFLE_CHECK(grid.ndim() == 3 && grid.size(0) == B && grid.size(2) == F && grid.dtype() == x_in.dtype() &&
                     grid.device() == x_in.device(),
                 op, ": the gathered grid is ", grid.describe(), ", expected [", B, ", cells, ", F, "] ",
                 dtype_name(x_in.dtype()), " on ", device_name(x_in.device()), " (spatial_mix_grid's)");
    const bool plan_ok = plan.defined() && plan.cells == grid.size(1) && plan.idx.shape() == Shape{B, N} &&
                         plan.idx.device() == x_in.device();
    WAFFLE_CHECK(plan_ok,
                 op, ": the gathered residual's plan must index x's ", B, " x ", N, " points into the grid's ",
                 grid.size(1), " cells, got ", plan.defined() ? plan.idx.describe() : "no plan");
    for (const Tensor* t : {&x_in, &grid, &w1_in, &b1_in, &w2_in, &b2_in})
      WAFFLE_CHECK(!(grad_enabled() && t->requires_grad()), op,
                   ": a gathered residual is inference only (no gradient); train through spatial_mix then channel_mlp");
    [[maybe_unused]] const kernels::MlpShape s = mlp_shape(op, x_in, w1_in, b1_in, w2_in, b2_in, true);
    if (x_in.is_cuda()) {  // the fp16 or TF32 wgmma kernel, where it serves
      WAFFLE_CUDA_ONLY({
        const Tensor x = x_in.contiguous(), g = grid.contiguous(), w1 = w1_in.contiguous(), b1 = b1_in.contiguous(),
                     w2 = w2_in.contiguous(), b2 = b2_in.contiguous();
        Tensor y = empty_like(x);
        const kernels::cuda::GatheredRows rows{g.data_ptr(), plan.idx.data<int32_t>(), grid.size(1)};
        ::waffle::op_profile::Scope profile("", op, x.device());
        if (x.dtype() == DType::F16 &&
            kernels::cuda::channel_mlp_last_f16_wgmma_fwd(x.data_ptr(), w1.data_ptr(), b1.data_ptr(), w2.data_ptr(),
                                                          b2.data_ptr(), y.data_ptr(), s, detail::stream(), &rows))
          return y;  // the gather inside the kernel's tile loads
        if (x.dtype() == DType::F32 && kernels::cuda::channel_mlp_last_tf32_wgmma(s)) {
          Tensor scratch = tf32_scratch();
          if (kernels::cuda::channel_mlp_last_tf32_wgmma_fwd(x.data<float>(), w1.data<float>(), b1.data<float>(),
                                                             w2.data<float>(), b2.data<float>(), y.data<float>(),
                                                             scratch.data<float>(), s, detail::stream(), &rows,
                                                             prepared))
            return y;
        }
      });
    }
    return channel_mlp(gather_residual(op, x_in, *gathered), w1_in, b1_in, w2_in, b2_in, layout);
  }
  const bool last = is_last(layout), half = check_tokens(op, x_in, layout);
  WAFFLE_CHECK(x_in.ndim() == 3, op, ": x is ", x_in.describe(), last ? ", expected [B, N, F]" : ", expected [B, F, N]");
  const kernels::MlpShape s = mlp_shape(op, x_in, w1_in, b1_in, w2_in, b2_in, last);
  Tensor x = x_in.contiguous(), w1 = w1_in.contiguous(), b1 = b1_in.contiguous(), w2 = w2_in.contiguous(),
         b2 = b2_in.contiguous();
  Tensor y = empty_like(x);
  WAFFLE_DISPATCH(op, x, T,
                  {
                    auto* fwd = last ? kernels::cpu::channel_mlp_last_fwd<T> : kernels::cpu::channel_mlp_fwd<T>;
                    fwd(x.data<T>(), w1.data<T>(), b1.data<T>(), w2.data<T>(), b2.data<T>(), y.data<T>(), s);
                  },
                  {
                    // The fused channels-first TF32 kernel keeps the hidden layer in shared memory,
                    // the fp16 and TF32 wgmma kernels in registers.
                    bool done = false;
                    if (last && !half && kernels::cuda::channel_mlp_last_tf32_wgmma(s)) {
                      Tensor scratch = tf32_scratch();
                      done = kernels::cuda::channel_mlp_last_tf32_wgmma_fwd(
                          x.data<float>(), w1.data<float>(), b1.data<float>(), w2.data<float>(), b2.data<float>(),
                          y.data<float>(), scratch.data<float>(), s, stream, nullptr, prepared);
                    }
                    const bool keeps_hidden = done || (last ? half && kernels::cuda::channel_mlp_last_f16_wgmma(s)
                                                            : kernels::cuda::channel_mlp_fused(s));
                    Tensor hidden = keeps_hidden ? Tensor() : Tensor::empty({s.B * s.N * s.H}, x.dtype(), x.device());
                    if (half) {  // channels-last (check_tokens)
                      kernels::cuda::channel_mlp_last_fwd_f16(x.data_ptr(), w1.data_ptr(), b1.data_ptr(),
                                                              w2.data_ptr(), b2.data_ptr(), y.data_ptr(),
                                                              keeps_hidden ? nullptr : hidden.data_ptr(), s, stream);
                    } else if (!done) {
                      auto* fwd = last ? kernels::cuda::channel_mlp_last_fwd : kernels::cuda::channel_mlp_fwd;
                      fwd(x.data<float>(), w1.data<float>(), b1.data<float>(), w2.data<float>(), b2.data<float>(),
                          y.data<float>(), keeps_hidden ? nullptr : hidden.data<float>(), s, stream);
                    }
                  });
  if (half) return y;  // not differentiable: an inference storage mode
  if (auto n = make_node<ChannelMlpBackward>({&x_in, &w1_in, &b1_in, &w2_in, &b2_in})) {
    n->x = x.detach();
    n->w1 = w1.detach();
    n->b1 = b1.detach();
    n->w2 = w2.detach();
    n->b2 = b2.detach();
    n->layout = layout;
    attach(y, n);
  }
  return y;
}

}  // namespace waffle::ops
