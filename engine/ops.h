// The differentiable ops the network is built from. Each op checks its inputs (throwing a
// waffle::Error naming the op, the shapes and what it expected), runs the CPU or CUDA kernel
// of its family, and records a backward when an input requires grad.
// CPU ops accept float32 and float64 (float64 is for gradient checks); CUDA ops take float32.
// Index tensors are int32. Shapes: points [B, C, N], grids [B, C, H, W], neighbourhoods
// [B, C, N, K]; "channels" is always dim 1.
#pragma once
#include <cstdint>
#include <memory>
#include <vector>

#include "engine/random.h"
#include "engine/tensor.h"

namespace waffle::ops {

// --- matrix products (kernels/gemm) ---
// 1x1 convolution: x [B, Ci, ...] (any trailing dims, flattened), w [Co, Ci/groups] (trailing
// 1-sized dims allowed, as in PyTorch's [Co, Ci, 1]), optional bias [Co] -> [B, Co, ...].
Tensor conv1x1(const Tensor& x, const Tensor& w, const Tensor& bias = Tensor(), int groups = 1);

// --- elementwise (kernels/elementwise) ---
Tensor relu(const Tensor& x);
Tensor gelu(const Tensor& x);  // exact (erf) form, like PyTorch's default
Tensor add(const Tensor& a, const Tensor& b);  // same shapes
Tensor sub(const Tensor& a, const Tensor& b);
Tensor mul(const Tensor& a, const Tensor& b);
Tensor scale(const Tensor& x, double s);  // s * x
// LayerScale / grouped 1x1 conv with groups = C: y[b, c, ...] = w[c] * x[b, c, ...]; w [C]
// (or PyTorch's [C, 1, 1]).
Tensor channel_scale(const Tensor& x, const Tensor& w);
// Stochastic depth: in training each sample b is kept with probability 1 - p and scaled by
// 1 / (1 - p), else zeroed; identity when !training or p == 0.
Tensor drop_path(const Tensor& x, double p, bool training, Generator& rng);
// drop_path's per-sample factors for a batch of B (1 / (1 - p) or 0, drawn from rng as drop_path
// draws them); empty when !training or p == 0 (every factor 1).
std::vector<double> drop_path_factors(int64_t B, double p, bool training, Generator& rng);
// A residual block's end in one pass: y[b, c, ...] = x + keep[b] * (w[c] * h), the sum of
// add(x, drop_path(channel_scale(h, w))) with drop_path's factors keep (empty: all 1), with the
// same roundings. x, h [B, C, ...]; w [C] (or [C, 1, 1]).
Tensor scaled_residual(const Tensor& x, const Tensor& h, const Tensor& w, const std::vector<double>& keep);

// --- copies and views (kernels/copy) ---
Tensor concat(const std::vector<Tensor>& xs, int dim = 1);
// (contiguous, to(Device), to(DType), reshape, transpose, narrow are Tensor methods.)

// --- reductions (kernels/reduce) ---
Tensor sum(const Tensor& x);   // all elements -> 0-d tensor
Tensor mean(const Tensor& x);  // all elements -> 0-d tensor

// --- depth-wise convolution (kernels/conv_dw) ---
// x [B, C, H, W], w [C, 1, 3, 3], bias [C]; stride 1, zero padding 1 -> [B, C, H, W].
Tensor conv_dw3x3(const Tensor& x, const Tensor& w, const Tensor& bias);

// --- normalization (kernels/norm) ---
// x [B, C, ...]; statistics per channel over B and every trailing dim. In training, uses the
// batch statistics (biased variance) and updates running_mean / running_var in place with
// `momentum` (unbiased variance, as PyTorch); in eval, uses the running statistics.
// weight and bias [C] may be undefined (no affine).
Tensor batch_norm(const Tensor& x, const Tensor& weight, const Tensor& bias,
                  Tensor& running_mean, Tensor& running_var, bool training,
                  double momentum = 0.1, double eps = 1e-5);
// x [B, C, N]: normalizes over C for each (b, n); weight and bias [C].
Tensor layer_norm(const Tensor& x, const Tensor& weight, const Tensor& bias, double eps = 1e-5);

// --- the training channel mix (kernels/channel_mix_train) ---
// A BatchNorm's tensors for an op that normalizes with the batch's statistics: running_mean /
// running_var (undefined: not kept) are updated in place as batch_norm updates them.
struct BatchNormArgs {
  Tensor weight, bias, running_mean, running_var;
  double momentum = 0.1, eps = 1e-5;
};
// x [B, F, N]: y = x + keep[b] scale (w2 relu(w1 batch_norm(x) + b1) + b2) with w1 [H, F, 1...],
// b1 [H], w2 [F, H, 1...], b2 / scale [F] and keep drop_path's factors (empty: all 1). The same
// values as those ops in sequence; backward keeps only x and the hidden layer.
Tensor channel_mix_train(const Tensor& x, const BatchNormArgs& bn, const Tensor& w1, const Tensor& b1,
                         const Tensor& w2, const Tensor& b2, const Tensor& scale, const std::vector<double>& keep);

// --- indexing (kernels/index) ---
// x [B, C, M], idx [B, P] int32 in [0, M) -> [B, C, P]: out[b, c, p] = x[b, c, idx[b, p]].
// (idx may have more trailing dims, e.g. neighbours [B, N, K] -> [B, C, N, K].)
// An index out of range throws, naming the first bad position.
Tensor gather(const Tensor& x, const Tensor& idx);
// [B, N*K] int32 holding n at n*K + k: pairs each of a point's K neighbours (an index laid out
// like the neighbour index) with the point itself, e.g. gather(x, nbr) - gather(x, self_index).
Tensor self_index(int64_t B, int64_t N, int64_t K, Device device);
// x [B, C, N], idx [B, N] int32 in [0, cells), weight [B, N] or undefined (= 1), not
// differentiated -> [B, C, cells]: out[b, c, idx[b, n]] += weight[b, n] * x[b, c, n].
// Deterministic on CUDA: points are sorted by cell and each cell reduces its segment.
Tensor scatter_add(const Tensor& x, const Tensor& idx, const Tensor& weight, int64_t cells);
// The sorted form of a cell index (kernels/index.h ScatterPlanView). The ops above build one
// per call (gather in its backward); a caller that reuses an index across layers (one per scan
// and projection) builds it once here and passes it instead, which also skips re-validating.
struct GridCellLists;  // grid_filter's occupied and needed cells (engine/ops/grid_filter_ops.cpp)
struct GridCellCache {
  std::shared_ptr<const GridCellLists> lists;  // for a W-wide grid
  int64_t W = 0;
  // The CUDA channels-last scatter's counters of cut cells (i32, zero between its calls, which
  // leave them so): one set for all the plan's layers, no memset a layer.
  Tensor scatter_counters;
};
struct ScatterPlan {
  Tensor idx;      // i32 [B, N], what it was built from
  Tensor order;    // i32 [B*N]: points of each batch sorted by cell, stable
  Tensor offsets;  // i32 [B*cells + 1]: CSR segment starts
  int64_t cells = 0;
  // Filled by the first grid_filter (or CUDA spatial mix) through the plan and shared by its
  // copies: the layers of a projection filter the same cells, so they find them once.
  std::shared_ptr<GridCellCache> grid_cache = std::make_shared<GridCellCache>();
  bool defined() const { return idx.defined(); }
};
ScatterPlan scatter_plan(const Tensor& idx, int64_t cells);  // checks idx in [0, cells)
// x [B, C, plan.cells] -> [B, C, N]: gather(x, plan.idx), its backward using the plan.
Tensor gather(const Tensor& x, const ScatterPlan& plan);
Tensor scatter_add(const Tensor& x, const ScatterPlan& plan, const Tensor& weight);
// x [B, C, N, K] -> [B, C, N], max over K; the gradient goes to the (first) argmax.
Tensor max_k(const Tensor& x);
// x [B, C, N] -> i32 [B, N]: the first channel of the largest value (labels from logits; NaN
// wins, as in max_k). Not differentiable.
Tensor argmax_channels(const Tensor& x);

// --- fused inference blocks (kernels/fused, kernels/fused_last) ---
// The token layout of channel_mlp and spatial_mix: [B, C, N] (the checkpoint's, the CPU
// network's) or [B, N, C] (the CUDA inference trunk's: a point's channels contiguous).
enum class TokenLayout { ChannelsFirst, ChannelsLast };
// x [B, C, N], nbr [B, N*K] int32 (neighbour k of point n at n*K + k), w1 [F, C], b1 [F],
// w2 [G, F] -> [B, G, N]: max over k of w2 relu(w1 (x[nbr] - x[n]) + b1), without the
// [B, F, N, K] neighbourhood tensor (the embedding's local branch, folded).
Tensor edge_conv_max(const Tensor& x, const Tensor& nbr, const Tensor& w1, const Tensor& b1, const Tensor& w2);
// x [B, F, N], w1 [H, F], b1 [H], w2 [F, H], b2 [F] -> x + w2 relu(w1 x + b1) + b2 (the channel mix, folded);
// x and the result [B, N, F] with TokenLayout::ChannelsLast.
// With `gathered` (channels-last, inference only: no gradient), x is the spatial mix's input and
// the channel mix's input its output, x + grid[b, plan.idx[b, n]] (spatial_mix_grid's grid): the
// fp16 and TF32 wgmma kernels make it in their tile loads, saving the gather's pass over the
// tokens; elsewhere the gather runs first (the same values).
struct GatheredResidual;
// tf32_weights (optional): tf32_mlp_weights(w1, w2), made once where the weights stay fixed
// (a folded model), for the TF32 wgmma kernel, which otherwise makes them each call.
Tensor channel_mlp(const Tensor& x, const Tensor& w1, const Tensor& b1, const Tensor& w2, const Tensor& b2,
                   TokenLayout layout = TokenLayout::ChannelsFirst, const GatheredResidual* gathered = nullptr,
                   const Tensor& tf32_weights = Tensor());
// The TF32 wgmma channel mix's own copy of w1 [256, 256] and w2 [256, 256] (f32 on CUDA): both
// rounded to TF32 to nearest, w2's columns in the kernel's fragment order, one f32 tensor of
// 131,072; undefined where that kernel does not serve (another device, width or dtype; no
// Hopper, or the kernel switched off). Not differentiable.
Tensor tf32_mlp_weights(const Tensor& w1, const Tensor& w2);
// The sum of pointwise linear maps of token tensors over one point set, y = sum_i w_i x_i + bias:
// x_i [B, C_i, N] (layout ChannelsFirst) or [B, N, C_i] (ChannelsLast), f32 (f64 on the CPU;
// f16 for the CUDA channels-last trunk: its product in fp16 with fp32 sums, w_i rounded to
// fp16), w_i [F, C_i] (or [F, C_i, 1]), bias [F] or undefined; y in out_layout. On CUDA without
// gradients, one GEMM a term summing into y: no term, turn or cast of an input is made (the
// embedding's final conv into the channels-last trunk, the classifier straight from it).
// Elsewhere, and where an input requires grad, conv1x1, add and transposes (differentiable).
struct LinearTerm {
  Tensor x, w;
  TokenLayout layout = TokenLayout::ChannelsFirst;
};
Tensor linear_sum(const std::vector<LinearTerm>& terms, const Tensor& bias, TokenLayout out_layout);
// The spatial mix (its BatchNorm as a per-channel affine): x [B, C, N], plan over H x W cells,
// weight [B, N] (not differentiated), scale / shift [C], w1 / w2 [C, 1, 3, 3], b1 / b2 [C] ->
// gather(conv_dw3x3(relu(conv_dw3x3(scatter_add(x, plan, weight), w1, b1)), w2, b2), plan) for
// x [B, C, N], computed on the occupied cells and their neighbours only (kernels/grid_filter.h):
// the spatial mix's grid branch when training. weight takes no gradient. With a residual, the
// result is scaled_residual(residual.x, that, residual.scale, residual.keep) (the same values)
// and nothing of [B, C, N] is kept for backward.
struct GridFilterResidual {
  Tensor x, scale;            // [B, C, N], [C] (LayerScale's weight)
  std::vector<double> keep;   // drop_path's factors (empty: all 1)
};
Tensor grid_filter(const Tensor& x, const ScatterPlan& plan, const Tensor& weight, const Tensor& w1, const Tensor& b1,
                   const Tensor& w2, const Tensor& b2, int64_t H, int64_t W,
                   const GridFilterResidual* residual = nullptr);
// x [B, C, N]: a training layer's spatial mix, y = x + keep[b] scale (grid_filter(batch_norm(x),
// plan, weight, w1, b1, w2, b2)) with BatchNorm's batch statistics (running ones updated), scale
// [C] (any shape of C elements) and keep drop_path's factors (empty: all 1). The same values as
// those ops in sequence (bit for bit on the CPU); backward keeps x and the grid_filter's cells.
Tensor spatial_mix_train(const Tensor& x, const BatchNormArgs& bn, const ScatterPlan& plan, const Tensor& weight,
                         const Tensor& w1, const Tensor& b1, const Tensor& w2, const Tensor& b2, int64_t H, int64_t W,
                         const Tensor& scale, const std::vector<double>& keep);
// x + gather(conv_dw3x3(relu(conv_dw3x3(scatter_add(x * scale + shift, plan, weight), w1, b1)), w2, b2), plan);
// x and the result [B, N, C] with TokenLayout::ChannelsLast.
Tensor spatial_mix(const Tensor& x, const ScatterPlan& plan, const Tensor& weight, const Tensor& scale,
                   const Tensor& shift, const Tensor& w1, const Tensor& b1, const Tensor& w2, const Tensor& b2,
                   int64_t H, int64_t W, TokenLayout layout = TokenLayout::ChannelsFirst);
// The spatial mix before its gather, channels-last x [B, N, C] -> its filtered grid [B, H * W, C]
// in x's storage, conv_dw3x3(relu(conv_dw3x3(scatter_add(x * scale + shift, plan, weight), w1, b1)),
// w2, b2): for channel_mlp's gathered residual. Inference only (no gradient). Only the cells that
// points fall in are defined (the CUDA kernels skip the others; the gather reads no other).
Tensor spatial_mix_grid(const Tensor& x, const ScatterPlan& plan, const Tensor& weight, const Tensor& scale,
                        const Tensor& shift, const Tensor& w1, const Tensor& b1, const Tensor& w2, const Tensor& b2,
                        int64_t H, int64_t W);
struct GatheredResidual {
  Tensor grid;  // [B, cells, F]
  ScatterPlan plan;
};

// --- softmax and losses (kernels/softmax, kernels/lovasz) ---
Tensor softmax(const Tensor& x);      // over dim 1
Tensor log_softmax(const Tensor& x);  // over dim 1
// logits [B, C, N], labels [B, N] int32 in [0, C) or == ignore -> 0-d mean over valid points
// (F.cross_entropy with ignore_index). Any other label value throws, naming it and its [b, n].
// When every label is ignored the loss is 0 with a zero gradient (PyTorch gives NaN, 0 / 0).
Tensor cross_entropy(const Tensor& logits, const Tensor& labels, int ignore = 255);
// probs [B, C, N] (softmax output), labels as above -> 0-d Lovasz-softmax loss over the valid
// points of the whole batch, averaged over the classes present in the labels (0, with a zero
// gradient, when no label is valid). Tied errors are ordered stably, identically on CPU and CUDA.
Tensor lovasz_softmax(const Tensor& probs, const Tensor& labels, int ignore = 255);

// --- optimizer (kernels/adamw); not differentiable, updates in place ---
struct AdamWParams {
  double lr = 1e-3, beta1 = 0.9, beta2 = 0.999, eps = 1e-8, weight_decay = 1e-2;
  int64_t step = 1;  // 1-based step count, for the bias corrections
};
// PyTorch's AdamW: p -= lr*wd*p; m, v moments; p -= lr/bc1 * m / (sqrt(v)/sqrt(bc2) + eps).
// param, m, v contiguous, same shape/device/dtype as grad.
void adamw_update(Tensor& param, const Tensor& grad, Tensor& m, Tensor& v, const AdamWParams& hp);
// Every slot of a model with one hyper-parameter set in one launch (kernels/adamw.h's table of
// spans): the values of adamw_update on each. All slots on one device, in one dtype.
struct AdamWSlot {
  Tensor* param;
  Tensor grad;
  Tensor *m, *v;
};
void adamw_update(const std::vector<AdamWSlot>& slots, const AdamWParams& hp);

}  // namespace waffle::ops
