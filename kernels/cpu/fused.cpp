// CPU fused blocks (see kernels/fused.h): OpenMP over tiles of points, Eigen products inside
// a tile. Eigen runs single-threaded inside the parallel region, and a tile's intermediates
// (a 256 x 512 hidden layer is 512 KB) stay in the core's L2 instead of streaming through memory.
#include <algorithm>
#include <vector>

#include "kernels/cpu/eigen_maps.h"
#include "kernels/fused.h"
#include "kernels/index.h"
#include "kernels/max_rule.h"

namespace waffle::kernels::cpu {
namespace {
template <class T>
using ColMat = Eigen::Matrix<T, Eigen::Dynamic, Eigen::Dynamic, Eigen::ColMajor>;
template <class T>
using Vec = Eigen::Matrix<T, Eigen::Dynamic, 1>;

constexpr int64_t kEdgeTilePoints = 32;
constexpr int64_t kMlpTileColumns = 256;

}  // namespace

template <class T>
void edge_conv_max_fwd(const T* x, const int32_t* nbr, const T* w1, const T* b1, const T* w2, T* y,
                       const EdgeConvShape& s) {
  const int64_t tiles_per_batch = (s.N + kEdgeTilePoints - 1) / kEdgeTilePoints;
  CRowMap<T> W2(w2, s.G, s.F);
  const ColMat<T> w1t = CRowMap<T>(w1, s.F, s.C);  // column c = w1[:, c], contiguous
#pragma omp parallel
  {
    const int64_t cols_max = kEdgeTilePoints * s.K;
    ColMat<T> rel(s.C, cols_max), hidden(s.F, cols_max), out(s.G, cols_max);
    Vec<T> best(s.G);
#pragma omp for schedule(static)
    for (int64_t t = 0; t < s.B * tiles_per_batch; ++t) {
      const int64_t b = t / tiles_per_batch, n0 = (t % tiles_per_batch) * kEdgeTilePoints;
      const int64_t pts = std::min(kEdgeTilePoints, s.N - n0), cols = pts * s.K;
      const T* xb = x + b * s.C * s.N;
      const int32_t* nb = nbr + b * s.N * s.K + n0 * s.K;
      for (int64_t j = 0; j < cols; ++j) {
        const int64_t n = n0 + j / s.K, m = nb[j];
        for (int64_t c = 0; c < s.C; ++c) rel(c, j) = xb[c * s.N + m] - xb[c * s.N + n];
      }
      // hidden column j = relu(b1 + sum_c w1[:, c] rel[c, j]): C axpys over contiguous columns
      for (int64_t j = 0; j < cols; ++j) {
        T* hj = hidden.col(j).data();
        for (int64_t f = 0; f < s.F; ++f) hj[f] = b1[f];
        for (int64_t c = 0; c < s.C; ++c) {
          const T r = rel(c, j);
          const T* wc = w1t.col(c).data();
          for (int64_t f = 0; f < s.F; ++f) hj[f] += wc[f] * r;
        }
        for (int64_t f = 0; f < s.F; ++f) hj[f] = std::max(hj[f], T(0));
      }
      auto o = out.leftCols(cols);
      o.noalias() = W2 * hidden.leftCols(cols);
      for (int64_t p = 0; p < pts; ++p) {
        best = o.col(p * s.K);
        T* bp = best.data();
        for (int64_t k = 1; k < s.K; ++k) {
          const T* v = o.col(p * s.K + k).data();
          for (int64_t g = 0; g < s.G; ++g) bp[g] = max_beats(v[g], bp[g]) ? v[g] : bp[g];
        }
        T* yb = y + b * s.G * s.N + n0 + p;
        for (int64_t g = 0; g < s.G; ++g) yb[g * s.N] = best[g];
      }
    }
  }
}

template <class T>
void channel_mlp_fwd(const T* x, const T* w1, const T* b1, const T* w2, const T* b2, T* y, const MlpShape& s) {
  const int64_t tiles_per_batch = (s.N + kMlpTileColumns - 1) / kMlpTileColumns;
  CRowMap<T> W1(w1, s.H, s.F), W2(w2, s.F, s.H);
  Eigen::Map<const Vec<T>> B1(b1, s.H), B2(b2, s.F);
#pragma omp parallel
  {
    ColMat<T> hidden(s.H, kMlpTileColumns), out(s.F, kMlpTileColumns);
#pragma omp for schedule(static)
    for (int64_t t = 0; t < s.B * tiles_per_batch; ++t) {
      const int64_t b = t / tiles_per_batch, n0 = (t % tiles_per_batch) * kMlpTileColumns;
      const int64_t cols = std::min(kMlpTileColumns, s.N - n0);
      CStridedRows<T> X(x + b * s.F * s.N + n0, s.F, cols, Eigen::OuterStride<>(s.N));
      StridedRows<T> Y(y + b * s.F * s.N + n0, s.F, cols, Eigen::OuterStride<>(s.N));
      auto h = hidden.leftCols(cols);
      auto o = out.leftCols(cols);
      h.noalias() = W1 * X;
      h = (h.colwise() + B1).cwiseMax(T(0));
      o.noalias() = W2 * h;
      // bias then residual, in the unfused order: (W2 h + b2) + x
      Y = (o.colwise() + B2) + X;
    }
  }
}

namespace {
// out = bias + sum of the 3 x 3 taps over `in`, a plane with a zero border of one cell
// ((H + 2) x (W + 2)); out has row stride `ostride` and offset `ooff` (to write a bordered plane).
template <bool kRelu, class T>
void dw3x3_plane(const T* __restrict__ in, const T* __restrict__ w, T bias, T* __restrict__ out, int64_t H,
                 int64_t W, int64_t ostride, int64_t ooff) {
  const int64_t P = W + 2;
  for (int64_t i = 0; i < H; ++i) {
    T* __restrict__ o = out + ooff + i * ostride;
    const T* r0 = in + i * P;
    const T* r1 = r0 + P;
    const T* r2 = r1 + P;
    for (int64_t j = 0; j < W; ++j) {
      T acc = bias;
      acc += w[0] * r0[j] + w[1] * r0[j + 1] + w[2] * r0[j + 2];
      acc += w[3] * r1[j] + w[4] * r1[j + 1] + w[5] * r1[j + 2];
      acc += w[6] * r2[j] + w[7] * r2[j + 1] + w[8] * r2[j + 2];
      o[j] = kRelu ? std::max(acc, T(0)) : acc;
    }
  }
}
}  // namespace

template <class T>
void spatial_mix_fwd(const T* x, const int32_t* idx, const ScatterPlanView& plan, const T* weight, const T* scale,
                     const T* shift, const T* w1, const T* b1, const T* w2, const T* b2, T* y,
                     const SpatialMixShape& s) {
  const int64_t H = s.H, W = s.W, P = W + 2, cells = H * W;
  // Per batch, the plan's points with their cell (bordered-plane position) and weight, in plan
  // order: every channel then walks them without branching on segment ends.
  std::vector<int32_t> at(s.B * s.N);
  std::vector<T> wsorted(s.B * s.N);
  for (int64_t b = 0; b < s.B; ++b)
    for (int64_t k = 0; k < s.N; ++k) {
      const int32_t n = plan.order[b * s.N + k], cell = idx[b * s.N + n];
      at[b * s.N + k] = static_cast<int32_t>((cell / W + 1) * P + cell % W + 1);
      wsorted[b * s.N + k] = weight[b * s.N + n];
    }
#pragma omp parallel
  {
    std::vector<T> grid((H + 2) * P), hidden((H + 2) * P, T(0)), out(cells);
    std::vector<double> sums((H + 2) * P);
#pragma omp for schedule(static)
    for (int64_t bc = 0; bc < s.B * s.C; ++bc) {
      const int64_t b = bc / s.C, c = bc % s.C;
      const T* xr = x + bc * s.N;
      const int32_t* order = plan.order + b * s.N;
      const int32_t* ab = at.data() + b * s.N;
      const T* wb = wsorted.data() + b * s.N;
      const double sc = scale[c], sh = shift[c];
      // The per-cell weighted sum in plan order, in double: a running sum that restarts where
      // the cell changes, stored at every point, so each cell keeps its full segment's sum.
      std::fill(sums.begin(), sums.end(), 0.0);
      double acc = 0;
      int32_t prev = -1;
      for (int64_t k = 0; k < s.N; ++k) {
        const int32_t a = ab[k];
        acc = a == prev ? acc : 0.0;
        acc += double(wb[k]) * double(static_cast<T>(double(xr[order[k]]) * sc + sh));
        sums[a] = acc;
        prev = a;
      }
      for (size_t i = 0; i < grid.size(); ++i) grid[i] = static_cast<T>(sums[i]);
      dw3x3_plane<true>(grid.data(), w1 + c * 9, b1[c], hidden.data(), H, W, P, P + 1);
      dw3x3_plane<false>(hidden.data(), w2 + c * 9, b2[c], out.data(), H, W, W, 0);
      const int32_t* ib = idx + b * s.N;
      T* yr = y + bc * s.N;
      for (int64_t n = 0; n < s.N; ++n) yr[n] = xr[n] + out[ib[n]];
    }
  }
}

#define WAFFLE_INSTANTIATE(T)                                                                         \
  template void edge_conv_max_fwd<T>(const T*, const int32_t*, const T*, const T*, const T*, T*, \
                                     const EdgeConvShape&);                                          \
  template void channel_mlp_fwd<T>(const T*, const T*, const T*, const T*, const T*, T*, const MlpShape&); \
  template void spatial_mix_fwd<T>(const T*, const int32_t*, const ScatterPlanView&, const T*, const T*, const T*, \
                                   const T*, const T*, const T*, const T*, T*, const SpatialMixShape&);
WAFFLE_INSTANTIATE(float)
WAFFLE_INSTANTIATE(double)
#undef WAFFLE_INSTANTIATE

}  // namespace waffle::kernels::cpu
