// CPU 1x1 convolution (see kernels/gemm.h) on Eigen's GEMM.
#include <algorithm>

#include "kernels/cpu/eigen_maps.h"
#include "kernels/gemm.h"

namespace waffle::kernels::cpu {

// Wide inputs go column tile by column tile, one tile per OpenMP thread (Eigen single-threaded
// inside): a 256-column tile of x and y stays in L2, where the whole-width product streams
// x and y through memory (87 -> ~150 GFLOP/s at 256 x 256 x 58,568 here).
constexpr int64_t kColumnTile = 256;

template <class T> void conv1x1_fwd_tiled(const T* x, const T* w, const T* bias, T* y, const GemmShape& g) {
  const int64_t cig = g.Ci / g.groups, cog = g.Co / g.groups, tiles = (g.S + kColumnTile - 1) / kColumnTile;
#pragma omp parallel for schedule(static)
  for (int64_t t = 0; t < g.B * g.groups * tiles; ++t) {
    const int64_t b = t / (g.groups * tiles), gr = (t / tiles) % g.groups, s0 = (t % tiles) * kColumnTile;
    const int64_t cols = std::min(kColumnTile, g.S - s0);
    CRowMap<T> W(w + gr * cog * cig, cog, cig);
    CStridedRows<T> X(x + (b * g.Ci + gr * cig) * g.S + s0, cig, cols, Eigen::OuterStride<>(g.S));
    StridedRows<T> Y(y + (b * g.Co + gr * cog) * g.S + s0, cog, cols, Eigen::OuterStride<>(g.S));
    Y.noalias() = W * X;
    if (bias) Y.colwise() += Eigen::Map<const Eigen::Matrix<T, Eigen::Dynamic, 1>>(bias + gr * cog, cog);
  }
}

template <class T> void conv1x1_fwd(const T* x, const T* w, const T* bias, T* y, const GemmShape& g) {
  const int64_t cig = g.Ci / g.groups, cog = g.Co / g.groups;
  if (g.S >= 8 * kColumnTile && cig >= 16) return conv1x1_fwd_tiled(x, w, bias, y, g);
  for (int64_t b = 0; b < g.B; ++b)
    for (int gr = 0; gr < g.groups; ++gr) {
      CRowMap<T> W(w + gr * cog * cig, cog, cig);
      CRowMap<T> X(x + (b * g.Ci + gr * cig) * g.S, cig, g.S);
      RowMap<T> Y(y + (b * g.Co + gr * cog) * g.S, cog, g.S);
      if (bias) {  // start from the bias, row by row (Y is row-major), and accumulate the product
        for (int64_t o = 0; o < cog; ++o) Y.row(o).setConstant(bias[gr * cog + o]);
        Y.noalias() += W * X;
      } else {
        Y.noalias() = W * X;
      }
    }
}

template <class T> void conv1x1_bwd_input(const T* dy, const T* w, T* dx, const GemmShape& g) {
  const int64_t cig = g.Ci / g.groups, cog = g.Co / g.groups;
  for (int64_t b = 0; b < g.B; ++b)
    for (int gr = 0; gr < g.groups; ++gr) {
      CRowMap<T> W(w + gr * cog * cig, cog, cig);
      CRowMap<T> DY(dy + (b * g.Co + gr * cog) * g.S, cog, g.S);
      RowMap<T> DX(dx + (b * g.Ci + gr * cig) * g.S, cig, g.S);
      DX.noalias() = W.transpose() * DY;
    }
}

template <class T>
void conv1x1_bwd_weight(const T* x, const T* dy, T* dw, T* dbias, const GemmShape& g) {
  const int64_t cig = g.Ci / g.groups, cog = g.Co / g.groups;
  RowMap<T> DW(dw, g.Co, cig);
  DW.setZero();
  if (dbias) Eigen::Map<Eigen::Matrix<T, Eigen::Dynamic, 1>>(dbias, g.Co).setZero();
  for (int64_t b = 0; b < g.B; ++b)
    for (int gr = 0; gr < g.groups; ++gr) {
      CRowMap<T> X(x + (b * g.Ci + gr * cig) * g.S, cig, g.S);
      CRowMap<T> DY(dy + (b * g.Co + gr * cog) * g.S, cog, g.S);
      RowMap<T>(dw + gr * cog * cig, cog, cig).noalias() += DY * X.transpose();
      if (dbias)
        Eigen::Map<Eigen::Matrix<T, Eigen::Dynamic, 1>>(dbias + gr * cog, cog) +=
            DY.rowwise().sum();
    }
}

template void conv1x1_fwd<float>(const float*, const float*, const float*, float*, const GemmShape&);
template void conv1x1_fwd<double>(const double*, const double*, const double*, double*, const GemmShape&);
template void conv1x1_bwd_input<float>(const float*, const float*, float*, const GemmShape&);
template void conv1x1_bwd_input<double>(const double*, const double*, double*, const GemmShape&);
template void conv1x1_bwd_weight<float>(const float*, const float*, float*, float*, const GemmShape&);
template void conv1x1_bwd_weight<double>(const double*, const double*, double*, double*, const GemmShape&);

}  // namespace waffle::kernels::cpu
