// Pointwise ops on contiguous buffers of n elements: activations, binary arithmetic, scalar
// and per-channel scaling (LayerScale) and per-sample scaling (DropPath).
// Layout for channel_scale: x [B, C, S] (S = product of the trailing dims);
// for sample_scale: x [B, S].
// scaled_residual: y = x + keep[b] * (w[c] * h) on [B, C, S] (x null: without it; keep null:
// all 1), LayerScale, DropPath and the residual add of a block in one pass over the tokens.
// channel_scale_bwd_weight with keep: dw[c] = sum over b of keep[b] * sum over s of x dy.
// cpu: templated on float/double, OpenMP over elements. cuda: float, grid-stride loops;
// reductions (channel_scale_bwd_weight) sum fixed chunks per channel in double, then each
// channel's partials in order (deterministic).
#pragma once
#include <cstdint>

#include "kernels/common.h"

namespace waffle::kernels {

enum class BinaryOp { Add, Sub, Mul };

struct ChannelShape {
  int64_t B = 1, C = 1, S = 1;
};

namespace cpu {
template <class T> void relu_fwd(const T* x, T* y, int64_t n);
template <class T> void relu_bwd(const T* y, const T* dy, T* dx, int64_t n);  // uses the output
template <class T> void gelu_fwd(const T* x, T* y, int64_t n);
template <class T> void gelu_bwd(const T* x, const T* dy, T* dx, int64_t n);
template <class T> void binary_fwd(BinaryOp op, const T* a, const T* b, T* y, int64_t n);
template <class T> void scale_fwd(const T* x, double s, T* y, int64_t n);
template <class T> void channel_scale_fwd(const T* x, const T* w, T* y, ChannelShape sh);
template <class T>
void channel_scale_bwd_weight(const T* x, const T* dy, T* dw, ChannelShape sh, const T* keep = nullptr);
template <class T> void sample_scale_fwd(const T* x, const T* s, T* y, int64_t B, int64_t S);
template <class T>
void scaled_residual_fwd(const T* x, const T* h, const T* w, const T* keep, T* y, ChannelShape sh);
}  // namespace cpu

namespace cuda {
void relu_fwd(const float* x, float* y, int64_t n, Stream st);
void relu_bwd(const float* y, const float* dy, float* dx, int64_t n, Stream st);
void gelu_fwd(const float* x, float* y, int64_t n, Stream st);
void gelu_bwd(const float* x, const float* dy, float* dx, int64_t n, Stream st);
void binary_fwd(BinaryOp op, const float* a, const float* b, float* y, int64_t n, Stream st);
void scale_fwd(const float* x, double s, float* y, int64_t n, Stream st);
void channel_scale_fwd(const float* x, const float* w, float* y, ChannelShape sh, Stream st);
void channel_scale_bwd_weight(const float* x, const float* dy, float* dw, ChannelShape sh, Stream st,
                              const float* keep = nullptr);
void sample_scale_fwd(const float* x, const float* s, float* y, int64_t B, int64_t S, Stream st);
void scaled_residual_fwd(const float* x, const float* h, const float* w, const float* keep, float* y,
                         ChannelShape sh, Stream st);
}  // namespace cuda

}  // namespace waffle::kernels
