// Softmax and log-softmax over the channel dim, the fused cross-entropy loss, and the label
// statistics the losses share (valid count, per-class counts, first bad label).
// Layout: x [B, C, N] (N = product of the trailing dims), labels [B, N] int32 in [0, C) or
// == ignore. A "point" is one (b, n); every kernel reduces over C for each point.
// cpu: templated on float/double, OpenMP over blocks of points; each block walks the C rows
//      of its points so reads stay sequential; sums accumulate in double.
// cuda: float, one thread per point looping over C (consecutive threads read consecutive n,
//      so every access is coalesced). The loss mean uses per-block partial sums (double) of a
//      fixed partition and one final block: bitwise reproducible, no atomics on floats.
#pragma once
#include <cstddef>
#include <cstdint>

#include "kernels/common.h"

namespace waffle::kernels {

struct SoftmaxShape {
  int64_t B = 1, C = 1, N = 1;
  constexpr int64_t points() const { return B * N; }  // constexpr: callable from device code
};

// label_stats output, int32: [kValid, kBad, kFirstBad, kFirstBadValue, class counts (C)...].
// kFirstBad is the smallest flat index b*N+n of a label outside [0, C) that is not `ignore`
// (-1 if none), kFirstBadValue its value. Counts are integers, so any order gives the same.
enum LabelStat : int { kLabelValid = 0, kLabelBad = 1, kLabelFirstBad = 2, kLabelFirstBadValue = 3,
                       kLabelHeader = 4 };
inline int64_t label_stats_size(int64_t classes) { return kLabelHeader + classes; }

namespace cpu {
template <class T> void softmax_fwd(const T* x, T* y, SoftmaxShape sh);
template <class T> void softmax_bwd(const T* y, const T* dy, T* dx, SoftmaxShape sh);  // uses y
template <class T> void log_softmax_fwd(const T* x, T* y, SoftmaxShape sh);
template <class T> void log_softmax_bwd(const T* y, const T* dy, T* dx, SoftmaxShape sh);  // uses y
void label_stats(const int32_t* labels, int64_t points, int64_t classes, int ignore, int32_t* stats);
// loss = sum over valid points of (lse - x[label]) / valid (0 when valid == 0); also writes
// lse [B, N] (log-sum-exp of every point, ignored ones included) for the backward.
template <class T>
void cross_entropy_fwd(const T* x, const int32_t* labels, SoftmaxShape sh, int ignore, int64_t valid,
                       T* lse, T* loss);
// dx = g / valid * (softmax(x) - onehot(label)) at valid points, 0 at ignored ones.
// g points at the 0-d upstream gradient.
template <class T>
void cross_entropy_bwd(const T* x, const int32_t* labels, const T* lse, const T* g, SoftmaxShape sh,
                       int ignore, int64_t valid, T* dx);
}  // namespace cpu

namespace cuda {
void softmax_fwd(const float* x, float* y, SoftmaxShape sh, Stream s);
void softmax_bwd(const float* y, const float* dy, float* dx, SoftmaxShape sh, Stream s);
void log_softmax_fwd(const float* x, float* y, SoftmaxShape sh, Stream s);
void log_softmax_bwd(const float* y, const float* dy, float* dx, SoftmaxShape sh, Stream s);
// One block (counts are integers: shared-memory integer atomics, deterministic). stats is a
// device buffer of label_stats_size(classes) int32.
void label_stats(const int32_t* labels, int64_t points, int64_t classes, int ignore, int32_t* stats,
                 Stream s);
// `workspace` needs cross_entropy_workspace_bytes(sh) bytes of device memory.
size_t cross_entropy_workspace_bytes(SoftmaxShape sh);
void cross_entropy_fwd(const float* x, const int32_t* labels, SoftmaxShape sh, int ignore, int64_t valid,
                       float* lse, float* loss, void* workspace, Stream s);
void cross_entropy_bwd(const float* x, const int32_t* labels, const float* lse, const float* g,
                       SoftmaxShape sh, int ignore, int64_t valid, float* dx, Stream s);
}  // namespace cuda

}  // namespace waffle::kernels
