// The data behind a Tensor handle, and helpers the engine's op files share.
#pragma once
#include <memory>

#include "engine/autograd.h"
#include "engine/storage.h"
#include "engine/tensor.h"
#include "kernels/copy.h"

namespace waffle {

struct TensorImpl {
  std::shared_ptr<Storage> storage;
  Shape shape, strides;
  int64_t offset = 0;
  DType dtype = DType::F32;
  Device device = Device::CPU;
  std::shared_ptr<AutogradMeta> meta;  // created on demand
};

// Strided copy between two tensors of one device and dtype with equal shapes.
void copy_strided(const Tensor& src, const Tensor& dst);
kernels::StridedCopyParams copy_params(const Tensor& src, const Tensor& dst);  // shapes and strides in elements
kernels::CastType cast_type(DType t, const char* op);

}  // namespace waffle
