// Names and sizes of dtypes and devices, and the CPU-only build's "no CUDA" error.
#include "engine/dtype.h"

#include "engine/error.h"

namespace waffle {

size_t dtype_size(DType t) {
  switch (t) {
    case DType::F32: return 4;
    case DType::F64: return 8;
    case DType::F16: return 2;
    case DType::BF16: return 2;
    case DType::I32: return 4;
    case DType::I64: return 8;
    case DType::U8: return 1;
  }
  return 0;
}

const char* dtype_name(DType t) {
  switch (t) {
    case DType::F32: return "f32";
    case DType::F64: return "f64";
    case DType::F16: return "f16";
    case DType::BF16: return "bf16";
    case DType::I32: return "i32";
    case DType::I64: return "i64";
    case DType::U8: return "u8";
  }
  return "?";
}

const char* device_name(Device d) { return d == Device::CPU ? "cpu" : "cuda"; }

void throw_no_cuda(const char* what) {
  throw Error(str(what, ": this build of waffle has no CUDA backend; rebuild with nvcc available "
                        "(cmake -DWAFFLE_CUDA=ON) or use the CPU device"));
}

}  // namespace waffle
