// Eigen views of our row-major buffers, shared by the CPU kernels that multiply with Eigen
// (gemm.cpp, fused.cpp). Internal to kernels/cpu.
#pragma once
// GCC 12 reports a false -Wmaybe-uninitialized inside Eigen's AVX-512 packing of double
// operands (the instantiations the float64 gradient checks use), attributed to the including
// file; it is off for the rest of each file that multiplies through Eigen.
#pragma GCC diagnostic ignored "-Wmaybe-uninitialized"
#include <Eigen/Core>

namespace waffle::kernels::cpu {

template <class T>
using RowMat = Eigen::Matrix<T, Eigen::Dynamic, Eigen::Dynamic, Eigen::RowMajor>;
template <class T>
using RowMap = Eigen::Map<RowMat<T>>;
template <class T>
using CRowMap = Eigen::Map<const RowMat<T>>;
// A column block of a row-major [rows, S] matrix (row stride S).
template <class T>
using StridedRows = Eigen::Map<RowMat<T>, 0, Eigen::OuterStride<>>;
template <class T>
using CStridedRows = Eigen::Map<const RowMat<T>, 0, Eigen::OuterStride<>>;

}  // namespace waffle::kernels::cpu
