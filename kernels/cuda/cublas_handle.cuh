// The calling thread's cuBLAS handle on stream s, in TF32 or strict fp32 math. Per thread:
// cuBLAS handles must not be shared by concurrent threads.
#pragma once
#include <cublas_v2.h>

#include "kernels/common.h"
#include "kernels/cuda/check.cuh"
#include "kernels/cuda/cublas_check.cuh"

namespace waffle::kernels::cuda {

inline cublasHandle_t cublas_handle(Stream s, bool tf32) {
  struct Handle {
    cublasHandle_t h = nullptr;
    Handle() { WAFFLE_CUBLAS_CHECK(cublasCreate(&h)); }
    ~Handle() { if (h) cublasDestroy(h); }
  };
  thread_local Handle th;
  WAFFLE_CUBLAS_CHECK(cublasSetStream(th.h, as_cuda(s)));
  WAFFLE_CUBLAS_CHECK(cublasSetMathMode(th.h, tf32 ? CUBLAS_TF32_TENSOR_OP_MATH : CUBLAS_DEFAULT_MATH));
  return th.h;
}

}  // namespace waffle::kernels::cuda
