// The cuBLAS / cuBLASLt status check shared by the .cu files that call them: a failure becomes
// a waffle::Error naming the call and cuBLAS's reason.
#pragma once
#include <cublas_api.h>

#include "engine/error.h"

#define WAFFLE_CUBLAS_CHECK(call)                                                           \
  do {                                                                                      \
    cublasStatus_t st_ = (call);                                                            \
    if (st_ != CUBLAS_STATUS_SUCCESS)                                                       \
      throw ::waffle::Error(::waffle::str(#call, " failed: ", cublasGetStatusString(st_))); \
  } while (0)
