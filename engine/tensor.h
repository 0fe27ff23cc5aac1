// Tensor: a strided view of a Storage, with dtype, device and autograd metadata.
// Shapes follow the network's conventions: points [B, C, N], grids [B, C, H, W],
// neighbourhoods [B, C, N, K]. Views (reshape of contiguous, transpose, narrow, detach)
// share storage; ops read contiguous inputs (calling contiguous() where needed).
#pragma once
#include <cstdint>
#include <memory>
#include <string>
#include <vector>

#include "engine/dtype.h"
#include "engine/error.h"

namespace waffle {

using Shape = std::vector<int64_t>;
std::string shape_str(const Shape& s);  // "[2, 3, 4]"
int64_t shape_numel(const Shape& s);
Shape contiguous_strides(const Shape& s);

class Storage;
class Node;
struct AutogradMeta;
struct TensorImpl;

class Tensor {
 public:
  Tensor() = default;

  // Factories. Values are converted to the dtype.
  static Tensor empty(const Shape& shape, DType dtype = DType::F32, Device device = Device::CPU);
  static Tensor zeros(const Shape& shape, DType dtype = DType::F32, Device device = Device::CPU);
  static Tensor full(const Shape& shape, double value, DType dtype = DType::F32,
                     Device device = Device::CPU);
  template <class T>
  static Tensor from_vector(const std::vector<T>& values, const Shape& shape,
                            Device device = Device::CPU);
  // Copies `bytes` of host memory laid out contiguously as (shape, dtype).
  static Tensor from_host(const void* src, const Shape& shape, DType dtype,
                          Device device = Device::CPU);

  bool defined() const { return impl_ != nullptr; }
  const Shape& shape() const;
  int64_t size(int dim) const;  // negative dims count from the end
  int ndim() const;
  int64_t numel() const;
  const Shape& strides() const;
  int64_t offset() const;  // in elements, into the storage
  DType dtype() const;
  Device device() const;
  bool is_cuda() const { return device() == Device::CUDA; }
  bool is_contiguous() const;
  size_t nbytes() const;  // numel * element size
  void* data_ptr() const;  // first element of this view
  template <class T>
  T* data() const;  // checks that T matches dtype()
  const std::shared_ptr<Storage>& storage() const;
  std::string describe() const;  // "f32[2, 3] cuda"

  // Differentiable copies and views.
  Tensor contiguous() const;
  Tensor to(Device device) const;
  Tensor to(DType dtype) const;  // float <-> float casts are differentiable
  Tensor reshape(const Shape& shape) const;  // one dim may be -1
  Tensor transpose(int a, int b) const;  // view
  Tensor narrow(int dim, int64_t start, int64_t length) const;  // view
  Tensor clone() const;  // a contiguous copy (differentiable)

  // Not differentiable.
  Tensor detach() const;  // same storage, no autograd history
  Tensor& fill_(double value);
  Tensor& copy_(const Tensor& src);  // same shape; any devices; dtypes must match
  template <class T>
  std::vector<T> to_vector() const;  // contiguous host copy; T must match dtype()
  double item() const;  // one-element float or index tensor, as double

  // Autograd.
  bool requires_grad() const;
  Tensor& set_requires_grad(bool on = true);  // leaves only
  Tensor grad() const;  // undefined until a backward reached this leaf
  void set_grad(const Tensor& g);
  void zero_grad() { set_grad(Tensor()); }
  std::shared_ptr<Node> grad_fn() const;
  // Reverse-mode pass from this tensor; grad defaults to ones for a one-element tensor.
  void backward(const Tensor& grad = Tensor()) const;

  // For the engine: autograd metadata (created on demand).
  const std::shared_ptr<AutogradMeta>& autograd_meta() const;
  static Tensor make_view(const Tensor& base, const Shape& shape, const Shape& strides,
                          int64_t offset);

 private:
  std::shared_ptr<TensorImpl> impl_;
  friend struct TensorImpl;
};

}  // namespace waffle
