// The network's modules and forward passes (see model/network.h), and inference folding.
#include "model/network.h"

#include <chrono>

#include "engine/autograd.h"
#include "engine/checkpoint.h"
#include "engine/ops.h"
#include "engine/precision.h"
#include "kernels/device.h"
#include "kernels/index.h"

namespace waffle {
namespace {

std::vector<double> host_f64(const Tensor& t) { return t.detach().to(DType::F64).to_vector<double>(); }
void set_from(Tensor& dst, const std::vector<double>& v) {
  NoGradGuard ng;
  Tensor src = Tensor::from_vector(v, dst.shape()).to(dst.dtype());
  dst.copy_(src.to(dst.device()));
}

void check_input(bool ok, const std::string& what) {
  WAFFLE_CHECK(ok, "network input: ", what);
}

// Shapes and devices of the point inputs (feats, neighbors): sets p.B, p.N, p.K.
void check_points(const Tensor& feats, const Tensor& neighbors, const ModelConfig& cfg, PreparedInput& p) {
  check_input(feats.defined() && feats.ndim() == 3 && feats.size(1) == cfg.size_input && feats.dtype() == DType::F32,
              str("feats must be f32 [B, ", cfg.size_input, ", N], got ", feats.describe()));
  p.B = feats.size(0);
  p.N = feats.size(2);
  p.K = cfg.neighbors;
  check_input(p.N > cfg.neighbors, str("a cloud needs more than ", cfg.neighbors, " points, got ", p.N));
  check_input(neighbors.defined() && neighbors.dtype() == DType::I32 && neighbors.shape() == Shape{p.B, p.K + 1, p.N},
              str("neighbors must be i32 [", p.B, ", ", p.K + 1, ", ", p.N, "], got ", neighbors.describe()));
  check_input(neighbors.device() == feats.device(),
              str("feats and neighbors must be on one device; feats is on ", device_name(feats.device()),
                  ", neighbors on ", device_name(neighbors.device()), " (move them with .to(device))"));
}

// [B, K+1, N] (row 0 is the point itself) -> p.nbr_idx [B, N*K], neighbour k of point n at
// n*K + k. On CUDA without a host round trip (the ops that read the table check its range).
void neighbor_table(const Tensor& neighbors, PreparedInput& p) {
  if (neighbors.is_cuda()) {
    NoGradGuard ng;
    p.nbr_idx = neighbors.narrow(1, 1, p.K).transpose(1, 2).contiguous().reshape({p.B, p.N * p.K});
    return;
  }
  const auto nbr = neighbors.to_vector<int32_t>();
  std::vector<int32_t> ni(p.B * p.N * p.K);
  for (int64_t b = 0; b < p.B; ++b)
    for (int64_t n = 0; n < p.N; ++n)
      for (int64_t k = 0; k < p.K; ++k) {
        int32_t m = nbr[(b * (p.K + 1) + 1 + k) * p.N + n];
        if (m < 0 || m >= p.N)
          check_input(false, str("neighbour index ", m, " of point ", n, " is outside [0, ", p.N, ")"));
        ni[(b * p.N + n) * p.K + k] = m;
      }
  p.nbr_idx = Tensor::from_vector(ni, {p.B, p.N * p.K}, neighbors.device());
}

// The CUDA path of cell_tables: the same cells and weights, built on the device without a
// host round trip. Index ranges are checked by the plan.
void cell_tables_on_device(const NetworkInput& in, const ModelConfig& cfg, PreparedInput& p) {
#ifdef WAFFLE_WITH_CUDA
  NoGradGuard ng;
  const int64_t P = static_cast<int64_t>(cfg.projections.size());
  Tensor occ = in.occupied.contiguous();
  for (int64_t j = 0; j < P; ++j) {
    const Projection& proj = cfg.projections[j];
    Tensor idx = in.cells.narrow(1, j, 1).reshape({p.B, p.N}).contiguous();
    try {
      p.plans.push_back(ops::scatter_plan(idx, proj.cells()));
    } catch (const Error& e) {
      check_input(false, str("projection ", j, " (", projection_name(proj.kind), ", ", proj.grid_h, "x",
                             proj.grid_w, " grid): ", e.what()));
    }
    Tensor count = ops::scatter_add(occ.reshape({p.B, 1, p.N}), p.plans.back(), Tensor());
    Tensor weight = Tensor::empty({p.B, p.N}, DType::F32, Device::CUDA);
    kernels::cuda::cell_mean_weights(occ.data<float>(), idx.data<int32_t>(), count.data<float>(),
                                     weight.data<float>(), p.B, p.N, proj.cells(), kernels::cuda::current_stream());
    p.cell_idx.push_back(idx);
    p.cell_weight.push_back(weight);
  }
#else
  (void)in, (void)cfg, (void)p;
  throw Error("prepare_input: a CUDA tensor in a build without CUDA");
#endif
}

// Per projection the cell index, the per-point weights and the scatter plan (p.B, p.N set).
void cell_tables(const NetworkInput& in, const ModelConfig& cfg, PreparedInput& p) {
  const int64_t P = static_cast<int64_t>(cfg.projections.size());
  const Device dev = in.feats.device();
  check_input(in.cells.defined() && in.cells.dtype() == DType::I32 && in.cells.shape() == Shape{p.B, P, p.N},
              str("cells must be i32 [", p.B, ", ", P, ", ", p.N, "] (one row per projection of the config), got ",
                  in.cells.describe()));
  check_input(in.occupied.defined() && in.occupied.dtype() == DType::F32 && in.occupied.shape() == Shape{p.B, p.N},
              str("occupied must be f32 [", p.B, ", ", p.N, "], got ", in.occupied.describe()));
  check_input(in.cells.device() == dev && in.occupied.device() == dev,
              str("feats, cells, occupied and neighbors must be on one device; feats is on ", device_name(dev),
                  ", cells on ", device_name(in.cells.device()), ", occupied on ", device_name(in.occupied.device()),
                  ", neighbors on ", device_name(in.neighbors.device()), " (move them with .to(device))"));
  if (dev == Device::CUDA) {
    cell_tables_on_device(in, cfg, p);
    return;
  }
  auto cells = in.cells.to_vector<int32_t>();
  auto occ = in.occupied.to_vector<float>();
  for (int64_t j = 0; j < P; ++j) {
    const int64_t ncell = cfg.projections[j].cells();
    std::vector<float> count(p.B * ncell, 0.f), weight(p.B * p.N);
    std::vector<int32_t> idx(p.B * p.N);
    for (int64_t b = 0; b < p.B; ++b)
      for (int64_t n = 0; n < p.N; ++n) {
        int32_t c = cells[(b * P + j) * p.N + n];
        if (c < 0 || c >= ncell)  // the message is built only for a bad index (it costs per point)
          check_input(false, str("cell index ", c, " of point ", n, " (batch ", b, ", projection ", j, ", ",
                                 projection_name(cfg.projections[j].kind), ") is outside its ",
                                 cfg.projections[j].grid_h, "x", cfg.projections[j].grid_w, " grid"));
        idx[b * p.N + n] = c;
        count[b * ncell + c] += occ[b * p.N + n];
      }
    for (int64_t b = 0; b < p.B; ++b)
      for (int64_t n = 0; n < p.N; ++n)
        weight[b * p.N + n] = occ[b * p.N + n] / (count[b * ncell + idx[b * p.N + n]] + 1e-6f);
    p.cell_idx.push_back(Tensor::from_vector(idx, {p.B, p.N}, dev));
    p.cell_weight.push_back(Tensor::from_vector(weight, {p.B, p.N}, dev));
    p.plans.push_back(ops::scatter_plan(p.cell_idx.back(), ncell));
  }
}

}  // namespace

PreparedInput prepare_input(const NetworkInput& in, const ModelConfig& cfg) {
  PreparedInput p;
  check_points(in.feats, in.neighbors, cfg, p);
  cell_tables(in, cfg, p);
  neighbor_table(in.neighbors, p);
  return p;
}

// ---------------------------------------------------------------- Embedding
Embedding::Embedding(int64_t in, int64_t f, Generator& g) {
  norm_ = &child("norm", std::make_unique<BatchNorm>(in));
  conv1_ = &child("conv1", std::make_unique<Conv1x1>(in, f, true, 1, g));
  Group& conv2 = child("conv2", std::make_unique<Group>());
  bn_rel_ = &conv2.add("0", std::make_unique<BatchNorm>(in));
  conv_rel_ = &conv2.add("1", std::make_unique<Conv1x1>(in, f, false, 2, g));
  bn_hidden_ = &conv2.add("2", std::make_unique<BatchNorm>(f));
  conv_out_ = &conv2.add("4", std::make_unique<Conv1x1>(f, f, false, 2, g));  // "3" is the ReLU
  final_ = &child("final", std::make_unique<Conv1x1>(2 * f, f, true, 1, g));
}

Tensor Embedding::neighbourhood(const Tensor& x, const Tensor& nbr_idx, int64_t B, int64_t N, int64_t K) {
  Tensor self = ops::self_index(B, N, K, x.device());
  Tensor rel = ops::sub(ops::gather(x, nbr_idx), ops::gather(x, self)).reshape({B, x.size(1), N, K});
  Tensor h = ops::relu(bn_hidden_->forward(conv_rel_->forward(bn_rel_->forward(rel))));
  return ops::max_k(conv_out_->forward(h));
}

std::pair<Tensor, Tensor> Embedding::forward(const Tensor& feats, const PreparedInput& p, bool recompute,
                                             bool half_products, ops::TokenLayout layout) {
  const bool last = layout == ops::TokenLayout::ChannelsLast;
  // After folding, both branches read raw features: the norm lives in final_point_w_ (the
  // point branch) and in the one conv that holds BN(5) -> conv -> BN(F) over their differences.
  Tensor x = folded_ ? feats : norm_->forward(feats);
  if (folded_) {
    // One fused op: the [B, F, N, K] neighbourhood tensor never exists. The point branch is
    // folded into the final conv too (its [B, 2F, N] concatenation never exists either).
    const bool half = half_products && x.is_cuda() && half_w2_.defined();  // the op widens it if it must
    Tensor local = ops::edge_conv_max(x, p.nbr_idx, folded_w_, folded_b_, half ? half_w2_ : conv_out_->weight);
    // On CUDA the two products sum into the tokens in their layout (no turn, no add pass).
    if (x.is_cuda()) return {ops::linear_sum({{local, final_local_w_}, {x, final_point_w_}}, final_b_, layout), local};
    Tensor tokens = ops::add(ops::conv1x1(local, final_local_w_, final_b_), ops::conv1x1(x, final_point_w_));
    return {last ? tokens.transpose(1, 2) : tokens, local};
  }
  Tensor point = conv1_->forward(x);
  Tensor local;
  if (recompute && training()) {
    local = checkpoint("embedding.local", [this, nbr = p.nbr_idx, B = p.B, N = p.N, K = p.K](const std::vector<Tensor>& in) {
      return neighbourhood(in[0], nbr, B, N, K);
    }, {x});
  } else {
    local = neighbourhood(x, p.nbr_idx, p.B, p.N, p.K);
  }
  Tensor tokens = final_->forward(ops::concat({point, local}, 1));
  return {last ? tokens.transpose(1, 2) : tokens, local};
}

void Embedding::fold() {
  std::vector<double> s1, t1, s2, t2, s3, t3;
  norm_->eval_affine(s1, t1);
  bn_rel_->eval_affine(s2, t2);
  bn_hidden_->eval_affine(s3, t3);
  const int64_t F = conv1_->weight.size(0), C = conv1_->weight.size(1);
  auto w1 = host_f64(conv1_->weight), b1 = host_f64(conv1_->bias), wa = host_f64(conv_rel_->weight);
  std::vector<double> fw(F * C), fb(F, 0.0);
  for (int64_t o = 0; o < F; ++o) {
    double acc = 0, acc2 = 0;
    for (int64_t i = 0; i < C; ++i) {
      acc += w1[o * C + i] * t1[i];
      w1[o * C + i] *= s1[i];
      // the norm's shift cancels in the differences; its scale multiplies them
      fw[o * C + i] = s3[o] * wa[o * C + i] * s1[i] * s2[i];
      acc2 += wa[o * C + i] * t2[i];
    }
    b1[o] += acc;
    fb[o] = s3[o] * acc2 + t3[o];
  }
  // w1, b1: conv1 with the norm folded in, never stored: it lives on only inside the final conv.
  // final(concat(point, local)) = Wp (w1 x + b1) + Wl local + b = (Wp w1) x + Wl local + (Wp b1 + b),
  // Wp and Wl the final conv's halves over point and local channels.
  const auto wf = host_f64(final_->weight), bf = host_f64(final_->bias);
  std::vector<double> wx(F * C, 0.0), wl(F * F), bx(bf);
  for (int64_t o = 0; o < F; ++o) {
    for (int64_t i = 0; i < F; ++i) {
      const double wp = wf[o * 2 * F + i];
      for (int64_t c = 0; c < C; ++c) wx[o * C + c] += wp * w1[i * C + c];
      bx[o] += wp * b1[i];
      wl[o * F + i] = wf[o * 2 * F + F + i];
    }
  }
  // As the model's parameters are held: their dtype, on their device.
  auto held = [like = final_->weight](const std::vector<double>& v, const Shape& s) {
    return Tensor::from_vector(v, s).to(like.dtype()).to(like.device());
  };
  final_point_w_ = held(wx, {F, C});
  final_local_w_ = held(wl, {F, F});
  final_b_ = held(bx, {F});
  folded_w_ = held(fw, {F, C});
  folded_b_ = held(fb, {F});
  half_w2_ = conv_out_->weight.reshape({conv_out_->weight.size(0), conv_out_->weight.size(1)}).to(DType::F16);
  folded_ = true;
}

void Embedding::on_to(Device d) {
  if (folded_w_.defined()) {
    folded_w_ = folded_w_.to(d);
    folded_b_ = folded_b_.to(d);
    half_w2_ = half_w2_.to(d);
    final_point_w_ = final_point_w_.to(d);
    final_local_w_ = final_local_w_.to(d);
    final_b_ = final_b_.to(d);
  }
}

// ---------------------------------------------------------------- ChannelMix
ChannelMix::ChannelMix(int64_t f, double drop, bool layer_norm, Generator& g) {
  norm_ = &child("norm", make_norm(f, layer_norm));
  Group& mlp = child("mlp", std::make_unique<Group>());
  fc1_ = &mlp.add("0", std::make_unique<Conv1x1>(f, f, true, 1, g));
  fc2_ = &mlp.add("2", std::make_unique<Conv1x1>(f, f, true, 1, g));
  scale_ = &child("scale", std::make_unique<LayerScale>(f, g));
  drop_.p = drop;
}

Tensor ChannelMix::forward(const Tensor& tokens, Generator& rng, ops::TokenLayout layout,
                           const ops::GatheredResidual* gathered) {
  if (fused()) {  // the whole mix as one fused op; f16 tokens take the f16 copies, f32 ones on
                  // CUDA the TF32 kernel's (where it serves)
    const auto [w1, b1, w2, b2] = mlp(tokens.dtype() == DType::F16);
    const bool f32_cuda = tokens.is_cuda() && tokens.dtype() == DType::F32;
    // (Made at the first TF32 forward: strict fp32 runs never read the copy.)
    if (f32_cuda && matmul_precision() == MatmulPrecision::TF32 && !tf32_weights_tried_) {
      tf32_weights_ = ops::tf32_mlp_weights(w1, w2);
      tf32_weights_tried_ = true;
    }
    return ops::channel_mlp(tokens, w1, b1, w2, b2, layout, gathered, f32_cuda ? tf32_weights_ : Tensor());
  }
  WAFFLE_CHECK(!gathered, "channel mix: a gathered residual needs the fused block (a folded BatchNorm model in eval)");
  WAFFLE_CHECK(layout == ops::TokenLayout::ChannelsFirst,
               "channel mix: channels-last tokens need the fused block (a folded BatchNorm model in eval)");
  auto* bn = dynamic_cast<BatchNorm*>(norm_);
  if (training() && fuses(fusion_, tokens.device()) && bn && !norm_folded_ && !folded_)
    return ops::channel_mix_train(tokens, bn->batch_args(), fc1_->weight, fc1_->bias, fc2_->weight, fc2_->bias,
                                  scale_->weight, drop_.factors(tokens.size(0), training(), rng));
  Tensor h = norm_folded_ ? tokens : norm_->forward(tokens);
  h = fc2_->forward(ops::relu(fc1_->forward(h)));
  if (folded_) return ops::add(tokens, drop_.forward(h, training(), rng));
  return ops::scaled_residual(tokens, h, scale_->weight, drop_.factors(tokens.size(0), training(), rng));
}

void ChannelMix::fold() {
  const int64_t F = fc1_->weight.size(0);
  if (auto* bn = dynamic_cast<BatchNorm*>(norm_)) {
    std::vector<double> s, t;
    bn->eval_affine(s, t);
    auto w = host_f64(fc1_->weight), b = host_f64(fc1_->bias);
    for (int64_t o = 0; o < F; ++o)
      for (int64_t i = 0; i < F; ++i) {
        b[o] += w[o * F + i] * t[i];
        w[o * F + i] *= s[i];
      }
    set_from(fc1_->weight, w);
    set_from(fc1_->bias, b);
    norm_folded_ = true;
  }
  auto g = host_f64(scale_->weight), w = host_f64(fc2_->weight), b = host_f64(fc2_->bias);
  for (int64_t o = 0; o < F; ++o) {
    for (int64_t i = 0; i < F; ++i) w[o * F + i] *= g[o];
    b[o] *= g[o];
  }
  set_from(fc2_->weight, w);
  set_from(fc2_->bias, b);
  folded_ = true;
  half_w1_ = fc1_->weight.to(DType::F16);
  half_b1_ = fc1_->bias.to(DType::F16);
  half_w2_ = fc2_->weight.to(DType::F16);
  half_b2_ = fc2_->bias.to(DType::F16);
  tf32_weights_ = Tensor(), tf32_weights_tried_ = false;  // of the weights before
}

void ChannelMix::on_to(Device d) {
  for (Tensor* t : {&half_w1_, &half_b1_, &half_w2_, &half_b2_})
    if (t->defined()) *t = t->to(d);
  tf32_weights_ = Tensor(), tf32_weights_tried_ = false;  // made again on the device, where it serves
}

// ---------------------------------------------------------------- SpatialMix
SpatialMix::SpatialMix(int64_t f, Projection proj, double drop, bool layer_norm, Generator& g) : proj_(proj) {
  norm_ = &child("norm", make_norm(f, layer_norm));
  Group& ffn = child("ffn", std::make_unique<Group>());
  dw1_ = &ffn.add("0", std::make_unique<DepthwiseConv3x3>(f, g));
  dw2_ = &ffn.add("2", std::make_unique<DepthwiseConv3x3>(f, g));
  scale_ = &child("scale", std::make_unique<LayerScale>(f, g));
  drop_.p = drop;
}

Tensor SpatialMix::forward(const Tensor& tokens, const ops::ScatterPlan& plan, const Tensor& cell_weight,
                           Generator& rng, ops::TokenLayout layout) {
  const int64_t B = tokens.size(0), F = tokens.size(1);
  if (fused())  // the whole mix as one fused op
    return ops::spatial_mix(tokens, plan, cell_weight, norm_scale_, norm_shift_, dw1_->weight, dw1_->bias,
                            dw2_->weight, dw2_->bias, proj_.grid_h, proj_.grid_w, layout);
  WAFFLE_CHECK(layout == ops::TokenLayout::ChannelsFirst,
               "spatial mix: channels-last tokens need the fused block (a folded BatchNorm model in eval)");
  // Auto: grid_filter for the large planes, and for all of them in the fused training blocks
  // (H100, session 13, L48 B4 --tf32: 163.7 against 180.6 ms a step with the small planes' dense ops).
  const bool fusing = !folded_ && fuses(fusion_, tokens.device());
  const bool sparse = grid_branch_ == GridBranch::Sparse ||
                      (grid_branch_ == GridBranch::Auto && (proj_.cells() >= 16384 || (fusing && training())));
  const bool fuse = sparse && fusing;
  auto* bn = dynamic_cast<BatchNorm*>(norm_);
  if (fuse && bn && training())  // the whole mix, BatchNorm's batch statistics included, as one op
    return ops::spatial_mix_train(tokens, bn->batch_args(), plan, cell_weight, dw1_->weight, dw1_->bias, dw2_->weight,
                                  dw2_->bias, proj_.grid_h, proj_.grid_w, scale_->weight,
                                  drop_.factors(B, training(), rng));
  // The norm is not folded into a conv: it feeds a per-cell mean, where empty cells stay 0.
  const Tensor r = norm_->forward(tokens);
  Tensor h;
  if (fuse) {  // LayerScale, DropPath, residual in the gather: nothing of [B, F, N] kept
    const ops::GridFilterResidual res{tokens, scale_->weight, drop_.factors(B, training(), rng)};
    return ops::grid_filter(r, plan, cell_weight, dw1_->weight, dw1_->bias, dw2_->weight, dw2_->bias, proj_.grid_h,
                            proj_.grid_w, &res);
  }
  if (sparse) {
    h = ops::grid_filter(r, plan, cell_weight, dw1_->weight, dw1_->bias, dw2_->weight, dw2_->bias, proj_.grid_h,
                         proj_.grid_w);
  } else {
    Tensor grid = ops::scatter_add(r, plan, cell_weight).reshape({B, F, proj_.grid_h, proj_.grid_w});
    grid = dw2_->forward(ops::relu(dw1_->forward(grid))).reshape({B, F, proj_.cells()});
    h = ops::gather(grid, plan);
  }
  if (folded_) return ops::add(tokens, drop_.forward(h, training(), rng));
  // The scale after the gather (per channel, it commutes: the same products), on the points
  // rather than the larger grid, in the residual's pass.
  return ops::scaled_residual(tokens, h, scale_->weight, drop_.factors(B, training(), rng));
}

Tensor SpatialMix::filtered_grid(const Tensor& tokens, const ops::ScatterPlan& plan, const Tensor& cell_weight) const {
  WAFFLE_CHECK(fused(), "spatial mix: its filtered grid needs the fused block (a folded BatchNorm model in eval)");
  return ops::spatial_mix_grid(tokens, plan, cell_weight, norm_scale_, norm_shift_, dw1_->weight, dw1_->bias,
                               dw2_->weight, dw2_->bias, proj_.grid_h, proj_.grid_w);
}

void SpatialMix::fold() {
  const int64_t F = dw2_->weight.size(0);
  auto g = host_f64(scale_->weight), w = host_f64(dw2_->weight), b = host_f64(dw2_->bias);
  for (int64_t c = 0; c < F; ++c) {
    for (int k = 0; k < 9; ++k) w[c * 9 + k] *= g[c];
    b[c] *= g[c];
  }
  set_from(dw2_->weight, w);
  set_from(dw2_->bias, b);
  if (auto* bn = dynamic_cast<BatchNorm*>(norm_)) {  // LayerNorm is per point: it stays a layer
    std::vector<double> sc, sh;
    bn->eval_affine(sc, sh);
    const Device d = dw2_->weight.device();
    norm_scale_ = Tensor::from_vector(sc, {F}).to(dw2_->weight.dtype()).to(d);
    norm_shift_ = Tensor::from_vector(sh, {F}).to(dw2_->weight.dtype()).to(d);
  }
  folded_ = true;
}

void SpatialMix::on_to(Device d) {
  if (norm_scale_.defined()) {
    norm_scale_ = norm_scale_.to(d);
    norm_shift_ = norm_shift_.to(d);
  }
}

// ---------------------------------------------------------------- Segmenter
Segmenter::Segmenter(const ModelConfig& cfg, uint64_t seed) : cfg_(cfg), rng_(seed) {
  Generator init(seed);
  embed_ = &child("embed", std::make_unique<Embedding>(cfg.size_input, cfg.channels, init));
  Group& wi = child("waffleiron", std::make_unique<Group>());
  Group& cmix = wi.add("channel_mix", std::make_unique<Group>());
  Group& smix = wi.add("spatial_mix", std::make_unique<Group>());
  const size_t P = cfg.projections.size();
  for (int64_t d = 0; d < cfg.depth; ++d)
    channel_.push_back(&cmix.add(std::to_string(d), std::make_unique<ChannelMix>(cfg.channels, cfg.drop, cfg.layer_norm, init)));
  for (int64_t d = 0; d < cfg.depth; ++d)
    spatial_.push_back(&smix.add(std::to_string(d), std::make_unique<SpatialMix>(
                                                        cfg.channels, cfg.projections[d % P], cfg.drop, cfg.layer_norm, init)));
  classif_ = &child("classif", std::make_unique<Conv1x1>(cfg.channels, cfg.classes, true, 1, init));
}

namespace {
// Milliseconds since `since`, after the device finished its queued work.
double block_ms(std::chrono::steady_clock::time_point& since, Device d) {
  if (d == Device::CUDA) WAFFLE_CUDA_ONLY(kernels::cuda::synchronize(kernels::cuda::current_stream()));
  const auto now = std::chrono::steady_clock::now();
  const double ms = std::chrono::duration<double, std::milli>(now - since).count();
  since = now;
  return ms;
}
}  // namespace

Embedded Segmenter::embed(const Tensor& feats, const PreparedInput& p) {
  const Device dev = feats.device();
  const ops::TokenLayout layout = trunk_last(dev) ? ops::TokenLayout::ChannelsLast : ops::TokenLayout::ChannelsFirst;
  auto [tokens, local] = embed_->forward(feats, p, recompute_, trunk_f16(dev), layout);
  // One pass at most: a transposed view turns and casts together (Tensor::to).
  tokens = trunk_f16(dev) ? tokens.to(DType::F16) : tokens.contiguous();
  return {tokens, local};
}

bool Segmenter::trunk_f16(Device d) const { return trunk_f16_ && d == Device::CUDA && trunk_last(d); }

Tensor Segmenter::forward(const NetworkInput& in, BlockTimes* times) {
  auto t = std::chrono::steady_clock::now();
  const Device dev = in.feats.defined() ? in.feats.device() : Device::CPU;
  const size_t P = cfg_.projections.size();
  if (times) *times = BlockTimes(P);
  PreparedInput p = prepare_input(in, cfg_);
  if (times) times->prepare = block_ms(t, dev);
  const ops::TokenLayout layout = trunk_last(dev) ? ops::TokenLayout::ChannelsLast : ops::TokenLayout::ChannelsFirst;
  const bool f16 = trunk_f16(dev);
  auto [tokens, local] = embed(in.feats, p);
  if (times) times->embedding = block_ms(t, dev);
  // Inference in channels-last: each spatial mix stops at its filtered grid and the channel mix
  // after it makes its input (tokens + grid[cell]) itself: no gather pass over the tokens.
  const bool gather_in_channel_mix = layout == ops::TokenLayout::ChannelsLast && !grad_enabled();
  for (size_t d = 0; d < spatial_.size(); ++d) {
    if (gather_in_channel_mix) {
      const ops::GatheredResidual g{spatial_[d]->filtered_grid(tokens, p.plans[d % P], p.cell_weight[d % P]),
                                    p.plans[d % P]};
      if (times) times->spatial_mix[d % P] += block_ms(t, dev);
      tokens = channel_[d]->forward(tokens, rng_, layout, &g);
      if (times) times->channel_mix += block_ms(t, dev);
      continue;
    }
    // The plan and weights by value: a recomputing backward runs after this forward returned.
    tokens = run_block("spatial_mix", [s = spatial_[d], plan = p.plans[d % P], w = p.cell_weight[d % P], layout](
                                          const Tensor& x, Generator& g) { return s->forward(x, plan, w, g, layout); },
                       tokens);
    if (times) times->spatial_mix[d % P] += block_ms(t, dev);
    tokens = run_block("channel_mix",
                       [c = channel_[d], layout](const Tensor& x, Generator& g) { return c->forward(x, g, layout); },
                       tokens);
    if (times) times->channel_mix += block_ms(t, dev);
  }
  Tensor logits;
  if (dev == Device::CUDA && !grad_enabled()) {
    // classif(tokens + local) as two products summed into the logits, the tokens read in their
    // layout and storage: no turn, cast or add pass.
    std::vector<ops::LinearTerm> terms = {{tokens, classif_->weight, layout}};
    if (cfg_.arch == Arch::WaffleAndRange) terms.push_back({local, classif_->weight});  // the local-feature skip
    logits = ops::linear_sum(terms, classif_->bias, ops::TokenLayout::ChannelsFirst);
  } else {
    if (layout == ops::TokenLayout::ChannelsLast) tokens = tokens.transpose(1, 2);
    tokens = f16 ? tokens.to(DType::F32) : tokens.contiguous();
    if (cfg_.arch == Arch::WaffleAndRange) tokens = ops::add(tokens, local);  // the local-feature skip
    logits = classif_->forward(tokens);
  }
  if (times) times->head = block_ms(t, dev);
  return logits;
}

bool Segmenter::trunk_last(Device d) const {
  const bool want = trunk_layout_ == TrunkLayout::ChannelsLast || (trunk_layout_ == TrunkLayout::Auto && d == Device::CUDA);
  if (!want) return false;
  for (const auto* s : spatial_)
    if (!s->fused()) return false;
  for (const auto* c : channel_)
    if (!c->fused()) return false;
  return true;
}

Tensor Segmenter::run_block(const char* name, std::function<Tensor(const Tensor&, Generator&)> block,
                            const Tensor& x) {
  if (!recompute_ || !training() || !grad_enabled()) return block(x, rng_);
  // The first run draws from the model's generator (advancing it as without recompute); the
  // recomputing run replays the same draws from a copy of the state before the first.
  auto first = std::make_shared<bool>(true);
  return checkpoint(name, [block, first, live = &rng_, start = rng_](const std::vector<Tensor>& in) {
    if (*first) {
      *first = false;
      return block(in[0], *live);
    }
    Generator again = start;
    return block(in[0], again);
  }, {x});
}

void Segmenter::fold() {
  WAFFLE_CHECK(!training(), "fold: folding is for inference; call train(false) first");
  if (folded_) return;
  embed_->fold();
  for (auto* c : channel_) c->fold();
  for (auto* s : spatial_) s->fold();
  folded_ = true;
}

}  // namespace waffle
