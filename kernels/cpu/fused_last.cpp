// CPU channels-last mixes (see kernels/fused_last.h): the references the CUDA trunk is checked
// against, with the channels-first kernels' numerics (Eigen products in T, per-cell sums in
// double, the same tap order).
#include <algorithm>
#include <vector>

#include "kernels/cpu/eigen_maps.h"
#include "kernels/fused_last.h"
#include "kernels/index.h"

namespace waffle::kernels::cpu {
namespace {
template <class T>
using RowVec = Eigen::Matrix<T, 1, Eigen::Dynamic>;

constexpr int64_t kMlpTileRows = 256;

// out[cell, :] = bias + the 3 x 3 taps over `in` (one batch's [H, W, C] plane stack, zero
// outside), for every cell; rows of taps summed as dw3x3_plane sums them.
template <bool kRelu, class T>
void dw3x3_last(const T* in, const T* w, const T* bias, T* out, int64_t H, int64_t W, int64_t C) {
#pragma omp parallel for schedule(static)
  for (int64_t hw = 0; hw < H * W; ++hw) {
    const int64_t h = hw / W, v = hw % W;
    T* o = out + hw * C;
    for (int64_t c = 0; c < C; ++c) {
      T acc = bias[c];
      for (int i = 0; i < 3; ++i) {
        const int64_t hh = h + i - 1;
        T row = 0;
        for (int j = 0; j < 3; ++j) {
          const int64_t vv = v + j - 1;
          const T tap = (hh >= 0 && hh < H && vv >= 0 && vv < W) ? in[(hh * W + vv) * C + c] : T(0);
          row += w[c * 9 + i * 3 + j] * tap;
        }
        acc += row;
      }
      o[c] = kRelu ? std::max(acc, T(0)) : acc;
    }
  }
}
}  // namespace

template <class T>
void channel_mlp_last_fwd(const T* x, const T* w1, const T* b1, const T* w2, const T* b2, T* y,
                          const MlpShape& s) {
  const int64_t M = s.B * s.N, tiles = (M + kMlpTileRows - 1) / kMlpTileRows;
  CRowMap<T> W1(w1, s.H, s.F), W2(w2, s.F, s.H);
  Eigen::Map<const RowVec<T>> B1(b1, s.H), B2(b2, s.F);
#pragma omp parallel
  {
    RowMat<T> hidden(kMlpTileRows, s.H), out(kMlpTileRows, s.F);
#pragma omp for schedule(static)
    for (int64_t t = 0; t < tiles; ++t) {
      const int64_t r0 = t * kMlpTileRows, rows = std::min(kMlpTileRows, M - r0);
      CRowMap<T> X(x + r0 * s.F, rows, s.F);
      RowMap<T> Y(y + r0 * s.F, rows, s.F);
      auto h = hidden.topRows(rows);
      auto o = out.topRows(rows);
      h.noalias() = X * W1.transpose();
      h = (h.rowwise() + B1).cwiseMax(T(0));
      o.noalias() = h * W2.transpose();
      Y = (o.rowwise() + B2) + X;  // (w2 h + b2) + x, the unfused order
    }
  }
}

template <class T>
void spatial_mix_last_grid(const T* x, const ScatterPlanView& plan, const T* weight, const T* scale, const T* shift,
                           const T* w1, const T* b1, const T* w2, const T* b2, T* filtered, const SpatialMixShape& s) {
  const int64_t C = s.C, cells = s.H * s.W;
  std::vector<T> grid(cells * C), hidden(cells * C);
  for (int64_t b = 0; b < s.B; ++b) {
    const T* xb = x + b * s.N * C;
#pragma omp parallel
    {
      std::vector<double> sum(C);
#pragma omp for schedule(static)
      for (int64_t cell = 0; cell < cells; ++cell) {
        std::fill(sum.begin(), sum.end(), 0.0);
        const int64_t key = b * cells + cell;
        for (int32_t k = plan.offsets[key]; k < plan.offsets[key + 1]; ++k) {
          const int32_t n = plan.order[k];
          const double wt = weight[b * s.N + n];
          for (int64_t c = 0; c < C; ++c)
            sum[c] += wt * double(static_cast<T>(double(xb[n * C + c]) * double(scale[c]) + double(shift[c])));
        }
        for (int64_t c = 0; c < C; ++c) grid[cell * C + c] = static_cast<T>(sum[c]);
      }
    }
    dw3x3_last<true>(grid.data(), w1, b1, hidden.data(), s.H, s.W, C);
    dw3x3_last<false>(hidden.data(), w2, b2, filtered + b * cells * C, s.H, s.W, C);
  }
}

template <class T>
void gather_add_last(const T* x, const int32_t* idx, const T* filtered, T* y, const SpatialMixShape& s) {
  const int64_t C = s.C, cells = s.H * s.W;
#pragma omp parallel for schedule(static)
  for (int64_t p = 0; p < s.B * s.N; ++p) {
    const T* o = filtered + ((p / s.N) * cells + idx[p]) * C;
    for (int64_t c = 0; c < C; ++c) y[p * C + c] = x[p * C + c] + o[c];
  }
}

template <class T>
void spatial_mix_last_fwd(const T* x, const int32_t* idx, const ScatterPlanView& plan, const T* weight,
                          const T* scale, const T* shift, const T* w1, const T* b1, const T* w2, const T* b2,
                          T* y, const SpatialMixShape& s) {
  std::vector<T> filtered(s.B * s.H * s.W * s.C);
  spatial_mix_last_grid(x, plan, weight, scale, shift, w1, b1, w2, b2, filtered.data(), s);
  gather_add_last(x, idx, filtered.data(), y, s);
}

#define WAFFLE_INSTANTIATE(T)                                                                               \
  template void channel_mlp_last_fwd<T>(const T*, const T*, const T*, const T*, const T*, T*, const MlpShape&); \
  template void spatial_mix_last_fwd<T>(const T*, const int32_t*, const ScatterPlanView&, const T*, const T*,      \
                                        const T*, const T*, const T*, const T*, const T*, T*,                      \
                                        const SpatialMixShape&);                                          \
  template void spatial_mix_last_grid<T>(const T*, const ScatterPlanView&, const T*, const T*, const T*, const T*,  \
                                         const T*, const T*, const T*, T*, const SpatialMixShape&);               \
  template void gather_add_last<T>(const T*, const int32_t*, const T*, T*, const SpatialMixShape&);
WAFFLE_INSTANTIATE(float)
WAFFLE_INSTANTIATE(double)
#undef WAFFLE_INSTANTIATE

}  // namespace waffle::kernels::cpu
