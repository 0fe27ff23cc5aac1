// Lovasz-softmax loss (Berman et al., CVPR 2018), as WaffleIron trains with it: the batch is
// flattened, ignored points dropped, and for every class c present in the labels
//   errors_j = |fg_j - p_cj|, sorted descending (stable: ties keep point order),
//   loss_c   = sum_i errors_sorted[i] * lovasz_grad(fg_sorted)[i];
// loss = mean of loss_c over present classes (0 when no point is valid).
// Layout: probs [B, C, N], labels [B, N] (validated by the engine: [0, C) or ignore), the
// point index j = b * N + n. The forward also writes weight [C, B*N]:
//   weight[c, j] = lovasz_grad at j's sorted position / n_present (0 for ignored points and
//   absent classes), so loss = sum_cj errors_cj * weight[c, j] and the backward is pointwise:
//   dprobs[b, c, n] = g * sign(p_cj - fg_cj) * weight[c, j]     (sign(0) = 0, as torch.abs).
// lovasz_grad(i) = jac(i) - jac(i-1), jac(i) = 1 - inter_i / union_i, with integer inter/union
// (cumulative foreground counts); it is evaluated as one division of exact int64 products, in
// double on both devices, so CPU and CUDA weights are bitwise identical and free of the
// cancellation of subtracting two nearby Jaccard values.
// cpu: OpenMP over classes, std::stable_sort per class. cuda: one cub radix sort of all
//      (class, error) keys at once (stable), an integer scan of the sorted foreground flags,
//      a per-position weight kernel with fixed-partition double partial sums (deterministic).
#pragma once
#include <cstddef>
#include <cstdint>

#include "kernels/common.h"
#include "kernels/softmax.h"

namespace waffle::kernels {

struct LovaszParams {
  SoftmaxShape sh;
  int ignore = 255;
  int64_t valid = 0;    // points with a label != ignore (from label_stats)
  int64_t present = 0;  // classes with at least one valid point
};

namespace cpu {
// class_counts [C]: valid points per class (label_stats + kLabelHeader).
template <class T>
void lovasz_fwd(const T* probs, const int32_t* labels, const int32_t* class_counts, const LovaszParams& lp,
                T* weight, T* loss);
template <class T>
void lovasz_bwd(const T* probs, const int32_t* labels, const T* weight, const T* g, const LovaszParams& lp,
                T* dprobs);
}  // namespace cpu

namespace cuda {
// `workspace` needs lovasz_workspace_bytes(sh) bytes of device memory; class_counts on device.
size_t lovasz_workspace_bytes(SoftmaxShape sh);
void lovasz_fwd(const float* probs, const int32_t* labels, const int32_t* class_counts, const LovaszParams& lp,
                float* weight, float* loss, void* workspace, Stream s);
void lovasz_bwd(const float* probs, const int32_t* labels, const float* weight, const float* g,
                const LovaszParams& lp, float* dprobs, Stream s);
}  // namespace cuda

// The weight at sorted position i of one class (shared by both devices): gts = points of the
// class, cf = foreground count among positions 0..i, cf_prev among 0..i-1.
#if defined(__CUDACC__)
__host__ __device__
#endif
inline double lovasz_grad_at(int64_t i, int64_t gts, int64_t cf, int64_t cf_prev) {
  const int64_t inter = gts - cf, uni = gts + (i + 1 - cf);  // uni >= 1 always
  if (i == 0) return double(uni - inter) / double(uni);
  const int64_t inter_p = gts - cf_prev, uni_p = gts + (i - cf_prev);
  // jac(i) - jac(i-1) = inter_p / uni_p - inter / uni
  return double(inter_p * uni - inter * uni_p) / (double(uni) * double(uni_p));
}

}  // namespace waffle::kernels
