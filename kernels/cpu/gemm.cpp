// CPU 1x1 convolution (see kernels/gemm.h) on Eigen's GEMM.
#include <Eigen/Core>

#include "kernels/gemm.h"

namespace waffle::kernels::cpu {
namespace {
template <class T>
using RowMat = Eigen::Matrix<T, Eigen::Dynamic, Eigen::Dynamic, Eigen::RowMajor>;
template <class T>
using Map = Eigen::Map<RowMat<T>>;
template <class T>
using CMap = Eigen::Map<const RowMat<T>>;
}  // namespace

template <class T> void conv1x1_fwd(const T* x, const T* w, const T* bias, T* y, const GemmShape& g) {
  const int64_t cig = g.Ci / g.groups, cog = g.Co / g.groups;
  for (int64_t b = 0; b < g.B; ++b)
    for (int gr = 0; gr < g.groups; ++gr) {
      CMap<T> W(w + gr * cog * cig, cog, cig);
      CMap<T> X(x + (b * g.Ci + gr * cig) * g.S, cig, g.S);
      Map<T> Y(y + (b * g.Co + gr * cog) * g.S, cog, g.S);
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
      CMap<T> W(w + gr * cog * cig, cog, cig);
      CMap<T> DY(dy + (b * g.Co + gr * cog) * g.S, cog, g.S);
      Map<T> DX(dx + (b * g.Ci + gr * cig) * g.S, cig, g.S);
      DX.noalias() = W.transpose() * DY;
    }
}

template <class T>
void conv1x1_bwd_weight(const T* x, const T* dy, T* dw, T* dbias, const GemmShape& g) {
  const int64_t cig = g.Ci / g.groups, cog = g.Co / g.groups;
  Map<T> DW(dw, g.Co, cig);
  DW.setZero();
  if (dbias) Eigen::Map<Eigen::Matrix<T, Eigen::Dynamic, 1>>(dbias, g.Co).setZero();
  for (int64_t b = 0; b < g.B; ++b)
    for (int gr = 0; gr < g.groups; ++gr) {
      CMap<T> X(x + (b * g.Ci + gr * cig) * g.S, cig, g.S);
      CMap<T> DY(dy + (b * g.Co + gr * cog) * g.S, cog, g.S);
      Map<T>(dw + gr * cog * cig, cog, cig).noalias() += DY * X.transpose();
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
