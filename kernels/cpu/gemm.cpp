// CPU 1x1 convolution (see kernels/gemm.h) on Eigen's GEMM.
#include <algorithm>
#include <vector>

#include "kernels/cpu/eigen_maps.h"
#include "kernels/gemm.h"

namespace waffle::kernels::cpu {

// Wide inputs go column tile by column tile, one tile per OpenMP thread (Eigen single-threaded
// inside): a 256-column tile of x and y stays in L2, where the whole-width product streams
// x and y through memory (87 -> ~150 GFLOP/s at 256 x 256 x 58,568 here).
constexpr int64_t kColumnTile = 256;
static bool tiled(const GemmShape& g) { return g.S >= 8 * kColumnTile && g.Ci / g.groups >= 16; }

// body(b, group, first column, columns) for every column tile, one tile per OpenMP iteration.
template <class Body> void for_column_tiles(const GemmShape& g, Body&& body) {
  const int64_t tiles = (g.S + kColumnTile - 1) / kColumnTile;
#pragma omp parallel for schedule(static)
  for (int64_t t = 0; t < g.B * g.groups * tiles; ++t) {
    const int64_t b = t / (g.groups * tiles), gr = (t / tiles) % g.groups, s0 = (t % tiles) * kColumnTile;
    body(b, gr, s0, std::min(kColumnTile, g.S - s0));
  }
}

template <class T> void conv1x1_fwd_tiled(const T* x, const T* w, const T* bias, T* y, const GemmShape& g) {
  const int64_t cig = g.Ci / g.groups, cog = g.Co / g.groups;
  for_column_tiles(g, [&](int64_t b, int64_t gr, int64_t s0, int64_t cols) {
    CRowMap<T> W(w + gr * cog * cig, cog, cig);
    CStridedRows<T> X(x + (b * g.Ci + gr * cig) * g.S + s0, cig, cols, Eigen::OuterStride<>(g.S));
    StridedRows<T> Y(y + (b * g.Co + gr * cog) * g.S + s0, cog, cols, Eigen::OuterStride<>(g.S));
    Y.noalias() = W * X;
    if (bias) Y.colwise() += Eigen::Map<const Eigen::Matrix<T, Eigen::Dynamic, 1>>(bias + gr * cog, cog);
  });
}

template <class T> void conv1x1_fwd(const T* x, const T* w, const T* bias, T* y, const GemmShape& g) {
  const int64_t cig = g.Ci / g.groups, cog = g.Co / g.groups;
  if (tiled(g)) return conv1x1_fwd_tiled(x, w, bias, y, g);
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

// Wide backwards go tile by tile too: the input gradient is the forward's shape with W^T.
template <class T> void conv1x1_bwd_input(const T* dy, const T* w, T* dx, const GemmShape& g) {
  const int64_t cig = g.Ci / g.groups, cog = g.Co / g.groups;
  if (tiled(g)) {
    for_column_tiles(g, [&](int64_t b, int64_t gr, int64_t s0, int64_t cols) {
      CRowMap<T> W(w + gr * cog * cig, cog, cig);
      CStridedRows<T> DY(dy + (b * g.Co + gr * cog) * g.S + s0, cog, cols, Eigen::OuterStride<>(g.S));
      StridedRows<T> DX(dx + (b * g.Ci + gr * cig) * g.S + s0, cig, cols, Eigen::OuterStride<>(g.S));
      DX.noalias() = W.transpose() * DY;
    });
    return;
  }
  for (int64_t b = 0; b < g.B; ++b)
    for (int gr = 0; gr < g.groups; ++gr) {
      CRowMap<T> W(w + gr * cog * cig, cog, cig);
      CRowMap<T> DY(dy + (b * g.Co + gr * cog) * g.S, cog, g.S);
      RowMap<T> DX(dx + (b * g.Ci + gr * cig) * g.S, cig, g.S);
      DX.noalias() = W.transpose() * DY;
    }
}

// The weight gradient sums over S: each fixed chunk of columns (its size depends on S only, not
// on the thread count) gets its own partial product, and the partials are added in chunk order,
// so the result is the same bits on any number of threads.
template <class T>
void conv1x1_bwd_weight_tiled(const T* x, const T* dy, T* dw, T* dbias, const GemmShape& g) {
  const int64_t cig = g.Ci / g.groups, cog = g.Co / g.groups;
  const int64_t chunk = std::max<int64_t>(8 * kColumnTile, (g.S + 63) / 64);  // at most 64 per batch item
  const int64_t chunks = (g.S + chunk - 1) / chunk, units = g.B * chunks;
  const int64_t wsize = cog * cig, part = wsize + cog;  // one chunk's weight and bias partials
  for (int gr = 0; gr < g.groups; ++gr) {
    std::vector<T> partial(static_cast<size_t>(units * part));
#pragma omp parallel for schedule(static)
    for (int64_t u = 0; u < units; ++u) {
      const int64_t b = u / chunks, s0 = (u % chunks) * chunk, cols = std::min(chunk, g.S - s0);
      CStridedRows<T> X(x + (b * g.Ci + gr * cig) * g.S + s0, cig, cols, Eigen::OuterStride<>(g.S));
      CStridedRows<T> DY(dy + (b * g.Co + gr * cog) * g.S + s0, cog, cols, Eigen::OuterStride<>(g.S));
      T* p = partial.data() + u * part;
      RowMap<T>(p, cog, cig).noalias() = DY * X.transpose();
      Eigen::Map<Eigen::Matrix<T, Eigen::Dynamic, 1>>(p + wsize, cog) = DY.rowwise().sum();
    }
    // Sum the partials in unit order, element by element (parallel over elements).
    T* out_w = dw + gr * wsize;
#pragma omp parallel for schedule(static)
    for (int64_t e = 0; e < part; ++e) {
      T acc = 0;
      for (int64_t u = 0; u < units; ++u) acc += partial[static_cast<size_t>(u * part + e)];
      if (e < wsize)
        out_w[e] = acc;
      else if (dbias)
        dbias[gr * cog + (e - wsize)] = acc;
    }
  }
}

template <class T>
void conv1x1_bwd_weight(const T* x, const T* dy, T* dw, T* dbias, const GemmShape& g) {
  if (g.B > 0 && tiled(g)) return conv1x1_bwd_weight_tiled(x, dy, dw, dbias, g);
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
