// Tensor: factories, views, copies between devices and dtypes, and autograd accessors.
#include "engine/tensor.h"

#include <cstring>
#include <numeric>

#include "engine/autograd.h"
#include "engine/op_profile.h"
#include "engine/tensor_impl.h"
#include "kernels/copy.h"
#include "kernels/device.h"

namespace waffle {
namespace kc = kernels::cpu;

std::string shape_str(const Shape& s) {
  std::string r = "[";
  for (size_t i = 0; i < s.size(); ++i) r += (i ? ", " : "") + std::to_string(s[i]);
  return r + "]";
}
int64_t shape_numel(const Shape& s) {
  int64_t n = 1;
  for (int64_t d : s) n *= d;
  return n;
}
Shape contiguous_strides(const Shape& s) {
  Shape st(s.size());
  int64_t acc = 1;
  for (int i = static_cast<int>(s.size()) - 1; i >= 0; --i) {
    st[i] = acc;
    acc *= s[i];
  }
  return st;
}

kernels::CastType cast_type(DType t, const char* op) {
  switch (t) {
    case DType::F32: return kernels::CastType::F32;
    case DType::F64: return kernels::CastType::F64;
    case DType::F16: return kernels::CastType::F16;
    case DType::BF16: return kernels::CastType::BF16;
    default: throw Error(str(op, ": cannot cast ", dtype_name(t), " (floating dtypes only)"));
  }
}

kernels::StridedCopyParams copy_params(const Tensor& src, const Tensor& dst) {
  WAFFLE_CHECK(src.ndim() <= kernels::kMaxDims, "copy: at most ", kernels::kMaxDims, " dims, got ", src.ndim());
  kernels::StridedCopyParams p;
  p.ndim = src.ndim();
  p.elem_size = dtype_size(src.dtype());
  for (int d = 0; d < p.ndim; ++d) {
    p.shape[d] = src.shape()[d];
    p.src_strides[d] = src.strides()[d];
    p.dst_strides[d] = dst.strides()[d];
  }
  return p;
}

void copy_strided(const Tensor& src, const Tensor& dst) {
  WAFFLE_CHECK(src.shape() == dst.shape() && src.dtype() == dst.dtype() &&
                   src.device() == dst.device(),
               "copy: ", src.describe(), " into ", dst.describe(), " needs equal shapes, dtypes, devices");
  if (src.numel() == 0) return;
  const kernels::StridedCopyParams p = copy_params(src, dst);
  op_profile::Scope prof("", "copy (contiguous, strided)", src.device());
  if (src.is_cuda())
    WAFFLE_CUDA_ONLY(kernels::cuda::strided_copy(src.data_ptr(), dst.data_ptr(), p,
                                                 kernels::cuda::current_stream()));
  else
    kc::strided_copy(src.data_ptr(), dst.data_ptr(), p);
}

// ---- factories ----
Tensor Tensor::empty(const Shape& shape, DType dtype, Device device) {
  for (int64_t d : shape) WAFFLE_CHECK(d >= 0, "Tensor::empty: negative dim in ", shape_str(shape));
  Tensor t;
  t.impl_ = std::make_shared<TensorImpl>();
  t.impl_->storage = std::make_shared<Storage>(shape_numel(shape) * dtype_size(dtype), device);
  t.impl_->shape = shape;
  t.impl_->strides = contiguous_strides(shape);
  t.impl_->dtype = dtype;
  t.impl_->device = device;
  return t;
}
Tensor Tensor::zeros(const Shape& shape, DType dtype, Device device) {
  return full(shape, 0.0, dtype, device);
}
Tensor Tensor::full(const Shape& shape, double value, DType dtype, Device device) {
  Tensor t = empty(shape, dtype, device);
  t.fill_(value);
  return t;
}
Tensor Tensor::from_host(const void* src, const Shape& shape, DType dtype, Device device) {
  Tensor t = empty(shape, dtype, device);
  if (t.nbytes() == 0) return t;
  if (device == Device::CPU)
    std::memcpy(t.data_ptr(), src, t.nbytes());
  else
    WAFFLE_CUDA_ONLY(kernels::cuda::memcpy_h2d(t.data_ptr(), src, t.nbytes(),
                                               kernels::cuda::current_stream()));
  return t;
}
template <class T>
Tensor Tensor::from_vector(const std::vector<T>& values, const Shape& shape, Device device) {
  WAFFLE_CHECK(static_cast<int64_t>(values.size()) == shape_numel(shape), "Tensor::from_vector: ",
               values.size(), " values for shape ", shape_str(shape));
  return from_host(values.data(), shape, dtype_of<T>(), device);
}
template Tensor Tensor::from_vector(const std::vector<float>&, const Shape&, Device);
template Tensor Tensor::from_vector(const std::vector<double>&, const Shape&, Device);
template Tensor Tensor::from_vector(const std::vector<int32_t>&, const Shape&, Device);
template Tensor Tensor::from_vector(const std::vector<int64_t>&, const Shape&, Device);
template Tensor Tensor::from_vector(const std::vector<uint8_t>&, const Shape&, Device);

// ---- accessors ----
#define WAFFLE_NEED_DEFINED(what) WAFFLE_CHECK(impl_, what, ": the tensor is undefined")
const Shape& Tensor::shape() const { WAFFLE_NEED_DEFINED("shape"); return impl_->shape; }
int Tensor::ndim() const { return static_cast<int>(shape().size()); }
int64_t Tensor::size(int dim) const {
  int d = dim < 0 ? dim + ndim() : dim;
  WAFFLE_CHECK(d >= 0 && d < ndim(), "size(", dim, "): tensor has shape ", shape_str(shape()));
  return impl_->shape[d];
}
int64_t Tensor::numel() const { return shape_numel(shape()); }
const Shape& Tensor::strides() const { WAFFLE_NEED_DEFINED("strides"); return impl_->strides; }
int64_t Tensor::offset() const { WAFFLE_NEED_DEFINED("offset"); return impl_->offset; }
DType Tensor::dtype() const { WAFFLE_NEED_DEFINED("dtype"); return impl_->dtype; }
Device Tensor::device() const { WAFFLE_NEED_DEFINED("device"); return impl_->device; }
size_t Tensor::nbytes() const { return numel() * dtype_size(dtype()); }
const std::shared_ptr<Storage>& Tensor::storage() const { WAFFLE_NEED_DEFINED("storage"); return impl_->storage; }
void* Tensor::data_ptr() const {
  WAFFLE_NEED_DEFINED("data");
  return static_cast<char*>(impl_->storage->data()) + impl_->offset * dtype_size(impl_->dtype);
}
template <class T>
T* Tensor::data() const {
  WAFFLE_CHECK(dtype() == dtype_of<T>(), "data<", dtype_name(dtype_of<T>()), ">() on ", describe());
  return static_cast<T*>(data_ptr());
}
template float* Tensor::data<float>() const;
template double* Tensor::data<double>() const;
template int32_t* Tensor::data<int32_t>() const;
template int64_t* Tensor::data<int64_t>() const;
template uint8_t* Tensor::data<uint8_t>() const;

bool Tensor::is_contiguous() const {
  const Shape& s = shape();
  int64_t expect = 1;
  for (int i = static_cast<int>(s.size()) - 1; i >= 0; --i) {
    if (s[i] != 1 && impl_->strides[i] != expect) return false;
    expect *= s[i];
  }
  return true;
}
std::string Tensor::describe() const {
  if (!impl_) return "undefined tensor";
  return str(dtype_name(dtype()), shape_str(shape()), " ", device_name(device()));
}

Tensor Tensor::make_view(const Tensor& base, const Shape& shape, const Shape& strides,
                         int64_t offset) {
  Tensor t;
  t.impl_ = std::make_shared<TensorImpl>(*base.impl_);
  t.impl_->shape = shape;
  t.impl_->strides = strides;
  t.impl_->offset = offset;
  t.impl_->meta = nullptr;
  return t;
}
Tensor Tensor::detach() const { return make_view(*this, shape(), strides(), offset()); }

// ---- in-place, not differentiable ----
Tensor& Tensor::fill_(double value) {
  WAFFLE_NEED_DEFINED("fill_");
  unsigned char buf[8];
  switch (dtype()) {
    case DType::F32: { float v = static_cast<float>(value); std::memcpy(buf, &v, 4); break; }
    case DType::F64: std::memcpy(buf, &value, 8); break;
    case DType::I32: { int32_t v = static_cast<int32_t>(value); std::memcpy(buf, &v, 4); break; }
    case DType::I64: { int64_t v = static_cast<int64_t>(value); std::memcpy(buf, &v, 8); break; }
    case DType::U8: buf[0] = static_cast<uint8_t>(value); break;
    case DType::F16:
    case DType::BF16: {
      float v = static_cast<float>(value);
      kc::cast(&v, kernels::CastType::F32, buf, cast_type(dtype(), "fill_"), 1);
      break;
    }
  }
  if (!is_contiguous()) {
    Tensor tmp = Tensor::full(shape(), value, dtype(), device());
    copy_strided(tmp, *this);
    return *this;
  }
  if (is_cuda())
    WAFFLE_CUDA_ONLY(kernels::cuda::fill(data_ptr(), dtype_size(dtype()), buf, numel(),
                                         kernels::cuda::current_stream()));
  else
    kc::fill(data_ptr(), dtype_size(dtype()), buf, numel());
  return *this;
}

Tensor& Tensor::copy_(const Tensor& src) {
  WAFFLE_CHECK(src.shape() == shape() && src.dtype() == dtype(), "copy_: ", src.describe(),
               " into ", describe(), " needs equal shapes and dtypes");
  if (src.device() == device()) {
    copy_strided(src, *this);
    return *this;
  }
  Tensor s = src.detach().contiguous();
  Tensor d = is_contiguous() ? *this : Tensor::empty(shape(), dtype(), device());
  if (s.nbytes() > 0) {
    [[maybe_unused]] auto stream = kernels::cuda::current_stream();
    if (device() == Device::CUDA)
      WAFFLE_CUDA_ONLY(kernels::cuda::memcpy_h2d(d.data_ptr(), s.data_ptr(), s.nbytes(), stream));
    else
      WAFFLE_CUDA_ONLY(kernels::cuda::memcpy_d2h(d.data_ptr(), s.data_ptr(), s.nbytes(), stream));
  }
  if (!d.impl_ || d.impl_ != impl_) copy_strided(d, *this);
  return *this;
}

template <class T>
std::vector<T> Tensor::to_vector() const {
  WAFFLE_CHECK(dtype() == dtype_of<T>(), "to_vector<", dtype_name(dtype_of<T>()), ">() on ", describe());
  Tensor h = detach().to(Device::CPU).contiguous();
  const T* p = static_cast<const T*>(h.data_ptr());
  return std::vector<T>(p, p + h.numel());
}
template std::vector<float> Tensor::to_vector() const;
template std::vector<double> Tensor::to_vector() const;
template std::vector<int32_t> Tensor::to_vector() const;
template std::vector<int64_t> Tensor::to_vector() const;
template std::vector<uint8_t> Tensor::to_vector() const;

double Tensor::item() const {
  WAFFLE_CHECK(numel() == 1, "item(): needs one element, got ", describe());
  Tensor h = detach().to(Device::CPU).contiguous();
  switch (dtype()) {
    case DType::F32: return *h.data<float>();
    case DType::F64: return *h.data<double>();
    case DType::I32: return *h.data<int32_t>();
    case DType::I64: return static_cast<double>(*h.data<int64_t>());
    case DType::U8: return *h.data<uint8_t>();
    default: return h.to(DType::F32).item();
  }
}

// ---- autograd accessors ----
const std::shared_ptr<AutogradMeta>& Tensor::autograd_meta() const {
  WAFFLE_NEED_DEFINED("autograd");
  if (!impl_->meta) impl_->meta = std::make_shared<AutogradMeta>();
  return impl_->meta;
}
bool Tensor::requires_grad() const { return impl_ && impl_->meta && impl_->meta->requires_grad; }
Tensor& Tensor::set_requires_grad(bool on) {
  WAFFLE_CHECK(!grad_fn(), "set_requires_grad: only leaves (tensors not produced by an op) can "
                           "change requires_grad; use detach() first");
  WAFFLE_CHECK(!on || is_floating(dtype()), "set_requires_grad: ", describe(), " is not floating");
  autograd_meta()->requires_grad = on;
  return *this;
}
Tensor Tensor::grad() const { return impl_ && impl_->meta ? impl_->meta->grad : Tensor(); }
void Tensor::set_grad(const Tensor& g) { autograd_meta()->grad = g; }
std::shared_ptr<Node> Tensor::grad_fn() const {
  return impl_ && impl_->meta ? impl_->meta->grad_fn : nullptr;
}
void Tensor::backward(const Tensor& grad) const { run_backward(*this, grad); }

}  // namespace waffle
