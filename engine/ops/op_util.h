// Checks and dispatch shared by the engine's op files.
//   check_float(op, "x", x)          floating input, CPU f32/f64 or CUDA f32
//   check_same(op, a, "a", b, "b")   same device and dtype
//   WAFFLE_DISPATCH(op, x, T, cpu_body, cuda_body)  runs cpu_body with T = float or double on
//   the CPU, cuda_body on CUDA (float only), with `stream` in scope.
#pragma once
#include "engine/autograd.h"
#include "engine/op_profile.h"
#include "engine/ops.h"
#include "engine/precision.h"
#include "engine/tensor.h"
#include "kernels/device.h"
#include "kernels/index.h"

namespace waffle::detail {

inline void check_defined(const char* op, const char* name, const Tensor& t) {
  WAFFLE_CHECK(t.defined(), op, ": input '", name, "' is undefined");
}

inline void check_float(const char* op, const char* name, const Tensor& t) {
  check_defined(op, name, t);
  if (t.is_cuda())
    WAFFLE_CHECK(t.dtype() == DType::F32, op, ": input '", name, "' is ", t.describe(),
                 "; CUDA ops take f32 (cast with .to(DType::F32))");
  else
    WAFFLE_CHECK(t.dtype() == DType::F32 || t.dtype() == DType::F64, op, ": input '", name,
                 "' is ", t.describe(), "; CPU ops take f32 or f64");
}

inline void check_same(const char* op, const Tensor& a, const char* an, const Tensor& b, const char* bn) {
  WAFFLE_CHECK(a.device() == b.device() && a.dtype() == b.dtype(), op, ": '", an, "' is ",
               a.describe(), " but '", bn, "' is ", b.describe(), " (same device and dtype needed)");
}

inline void check_index(const char* op, const char* name, const Tensor& t, const Tensor& like) {
  check_defined(op, name, t);
  WAFFLE_CHECK(t.dtype() == DType::I32 && t.device() == like.device(), op, ": index '", name,
               "' is ", t.describe(), "; expected i32 on ", device_name(like.device()));
}

inline void check_shape(const char* op, const char* name, const Tensor& t, const Shape& expect) {
  WAFFLE_CHECK(t.shape() == expect, op, ": '", name, "' has shape ", shape_str(t.shape()),
               ", expected ", shape_str(expect));
}

// t has n elements (any shape of them) on x's device and dtype: a per-channel vector.
inline void check_vector(const char* op, const char* name, const Tensor& t, const Tensor& x, int64_t n) {
  check_float(op, name, t);
  check_same(op, x, "x", t, name);
  WAFFLE_CHECK(t.numel() == n, op, ": ", name, " ", t.describe(), " needs ", n, " elements");
}

// A fused training op's BatchNorm over x [B, C, N] with the batch's statistics: its vectors, the
// running statistics it updates in place, more than one value a channel, eps and momentum.
inline void check_training_batch_norm(const char* op, const ops::BatchNormArgs& bn, const Tensor& x) {
  const int64_t C = x.size(1), values = x.size(0) * x.size(2);
  check_vector(op, "bn weight", bn.weight, x, C);
  check_vector(op, "bn bias", bn.bias, x, C);
  for (const Tensor* t : {&bn.running_mean, &bn.running_var})
    if (t->defined()) {
      check_vector(op, "running statistics", *t, x, C);
      WAFFLE_CHECK(t->is_contiguous(), op, ": running statistics ", t->describe(),
                   " are updated in place and must be contiguous");
    }
  WAFFLE_CHECK(values > 1, op, ": training needs more than one value per channel, but x ", shape_str(x.shape()),
               " has ", values);
  WAFFLE_CHECK(bn.eps > 0 && bn.momentum >= 0 && bn.momentum <= 1, op, ": eps ", bn.eps,
               " must be positive and momentum ", bn.momentum, " in [0, 1]");
}

// DropPath's per-sample factors: none (all 1) or one a sample.
inline void check_sample_factors(const char* op, const std::vector<double>& keep, int64_t B) {
  WAFFLE_CHECK(keep.empty() || int64_t(keep.size()) == B, op, ": ", keep.size(), " sample factors for a batch of ", B);
}
// The factors as a [B] tensor of like's dtype and device, for the kernels (undefined when none).
inline Tensor sample_factors(const std::vector<double>& keep, const Tensor& like) {
  if (keep.empty()) return Tensor();
  return Tensor::from_vector(keep, {int64_t(keep.size())}).to(like.dtype()).to(like.device());
}

inline Tensor empty_like(const Tensor& t) { return Tensor::empty(t.shape(), t.dtype(), t.device()); }
// An optional output's pointer: null when the tensor is undefined (not wanted).
template <class T> T* mut_ptr(const Tensor& t) { return t.defined() ? t.data<T>() : nullptr; }

inline kernels::Stream stream() { return kernels::cuda::current_stream(); }

// A plan as the kernels take it.
inline kernels::ScatterPlanView view_of(const ops::ScatterPlan& plan) {
  return {plan.order.data<int32_t>(), plan.offsets.data<int32_t>(), plan.idx.size(0), plan.idx.size(1), plan.cells};
}
inline bool use_tf32() { return matmul_precision() == MatmulPrecision::TF32; }

// Token layouts: whether l is channels-last, and t's [B, C, N] <-> [B, N, C] view for it.
inline bool is_last(ops::TokenLayout l) { return l == ops::TokenLayout::ChannelsLast; }
inline Tensor swap_layout(const Tensor& t, ops::TokenLayout l) { return is_last(l) ? t.transpose(1, 2) : t; }

}  // namespace waffle::detail

#define WAFFLE_DISPATCH(op, x, T, cpu_body, cuda_body)                              \
  do {                                                                              \
    ::waffle::op_profile::Scope op_profile_scope_("", (op), (x).device());          \
    if ((x).is_cuda()) {                                                            \
      [[maybe_unused]] auto stream = ::waffle::detail::stream();                    \
      WAFFLE_CUDA_ONLY(cuda_body);                                                  \
    } else if ((x).dtype() == ::waffle::DType::F64) {                               \
      using T = double;                                                             \
      cpu_body;                                                                     \
    } else {                                                                        \
      using T = float;                                                              \
      cpu_body;                                                                     \
    }                                                                               \
  } while (0)
