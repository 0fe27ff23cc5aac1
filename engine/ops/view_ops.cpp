// The differentiable Tensor methods: contiguous, to(Device), to(DType), reshape, transpose,
// narrow, clone; and concat along a dim. All are data movement (kernels/copy).
#include <algorithm>

#include "engine/autograd.h"
#include "engine/ops.h"
#include "engine/tensor_impl.h"
#include "kernels/device.h"

namespace waffle {
namespace {

Tensor copy_contiguous(const Tensor& x) {
  Tensor y = Tensor::empty(x.shape(), x.dtype(), x.device());
  copy_strided(x, y);
  return y;
}

struct IdentityBackward : Node {  // contiguous / clone: the gradient passes through
  IdentityBackward() : Node("contiguous") {}
  std::vector<Tensor> backward(const Tensor& g) override { return {g}; }
};
struct ToDeviceBackward : Node {
  Device src;
  explicit ToDeviceBackward(Device d) : Node("to_device"), src(d) {}
  std::vector<Tensor> backward(const Tensor& g) override { return {g.to(src)}; }
};
struct CastBackward : Node {
  DType src;
  explicit CastBackward(DType d) : Node("cast"), src(d) {}
  std::vector<Tensor> backward(const Tensor& g) override { return {g.to(src)}; }
};
struct ReshapeBackward : Node {
  Shape in;
  explicit ReshapeBackward(Shape s) : Node("reshape"), in(std::move(s)) {}
  std::vector<Tensor> backward(const Tensor& g) override { return {g.reshape(in)}; }
};
struct TransposeBackward : Node {
  int a, b;
  TransposeBackward(int a_, int b_) : Node("transpose"), a(a_), b(b_) {}
  std::vector<Tensor> backward(const Tensor& g) override { return {g.transpose(a, b)}; }
};
struct NarrowBackward : Node {
  Shape in;
  int dim;
  int64_t start;
  NarrowBackward(Shape s, int d, int64_t st) : Node("narrow"), in(std::move(s)), dim(d), start(st) {}
  std::vector<Tensor> backward(const Tensor& g) override {
    Tensor dx = Tensor::zeros(in, g.dtype(), g.device());
    copy_strided(g, dx.narrow(dim, start, g.size(dim)));
    return {dx};
  }
};
struct ConcatBackward : Node {
  int dim;
  std::vector<int64_t> sizes;
  ConcatBackward(int d, std::vector<int64_t> s) : Node("concat"), dim(d), sizes(std::move(s)) {}
  std::vector<Tensor> backward(const Tensor& g) override {
    std::vector<Tensor> r;
    int64_t at = 0;
    for (size_t i = 0; i < sizes.size(); ++i) {
      if (needs_grad(i)) r.push_back(g.narrow(dim, at, sizes[i]).contiguous());
      else r.emplace_back();
      at += sizes[i];
    }
    return r;
  }
};

int norm_dim(int d, int ndim, const char* op) {
  int r = d < 0 ? d + ndim : d;
  WAFFLE_CHECK(r >= 0 && r < ndim, op, ": dim ", d, " out of range for ", ndim, " dims");
  return r;
}

}  // namespace

Tensor Tensor::contiguous() const {
  if (is_contiguous()) return *this;
  Tensor y = copy_contiguous(*this);
  if (auto n = make_node<IdentityBackward>({this})) attach(y, n);
  return y;
}

Tensor Tensor::clone() const {
  Tensor y = copy_contiguous(*this);
  if (auto n = make_node<IdentityBackward>({this})) attach(y, n);
  return y;
}

Tensor Tensor::to(Device device) const {
  if (device == this->device()) return *this;
  Tensor y = Tensor::empty(shape(), dtype(), device);
  y.copy_(detach());
  if (auto n = make_node<ToDeviceBackward>({this}, this->device())) attach(y, n);
  return y;
}

Tensor Tensor::to(DType dtype) const {
  if (dtype == this->dtype()) return *this;
  Tensor y = Tensor::empty(shape(), dtype, device());
  if (is_floating(dtype) && is_floating(this->dtype())) {
    auto from = cast_type(this->dtype(), "cast"), to = cast_type(dtype, "cast");
    // A transposed view turns and casts in one pass on the GPU (the network's layout turns).
    bool turned = false;
    if (is_cuda() && !is_contiguous() && numel() > 0)
      WAFFLE_CUDA_ONLY(turned = kernels::cuda::cast_turn(data_ptr(), from, y.data_ptr(), to, copy_params(*this, y),
                                                         kernels::cuda::current_stream()));
    if (!turned) {
      const Tensor x = detach().contiguous();
      if (is_cuda())
        WAFFLE_CUDA_ONLY(kernels::cuda::cast(x.data_ptr(), from, y.data_ptr(), to, numel(),
                                             kernels::cuda::current_stream()));
      else
        kernels::cpu::cast(x.data_ptr(), from, y.data_ptr(), to, numel());
    }
    if (auto n = make_node<CastBackward>({this}, this->dtype())) attach(y, n);
    return y;
  }
  // Index and byte conversions: on the host (rare, small: labels and indices).
  WAFFLE_CHECK(!is_floating(dtype) && !is_floating(this->dtype()), "cast: ", describe(), " to ",
               dtype_name(dtype), " is not supported (float<->index casts are not differentiable; "
               "convert on the host)");
  Tensor h = detach().contiguous().to(Device::CPU);
  Tensor out = Tensor::empty(shape(), dtype, Device::CPU);
  auto get = [&](int64_t i) -> int64_t {
    switch (h.dtype()) {
      case DType::I32: return h.data<int32_t>()[i];
      case DType::I64: return h.data<int64_t>()[i];
      default: return h.data<uint8_t>()[i];
    }
  };
  for (int64_t i = 0; i < numel(); ++i) {
    int64_t v = get(i);
    switch (dtype) {
      case DType::I32: out.data<int32_t>()[i] = static_cast<int32_t>(v); break;
      case DType::I64: out.data<int64_t>()[i] = v; break;
      default: out.data<uint8_t>()[i] = static_cast<uint8_t>(v); break;
    }
  }
  return out.to(device());
}

Tensor Tensor::reshape(const Shape& new_shape) const {
  Shape s = new_shape;
  int64_t known = 1;
  int infer = -1;
  for (size_t i = 0; i < s.size(); ++i) {
    if (s[i] == -1) {
      WAFFLE_CHECK(infer < 0, "reshape: more than one -1 in ", shape_str(new_shape));
      infer = static_cast<int>(i);
    } else {
      known *= s[i];
    }
  }
  if (infer >= 0) {
    WAFFLE_CHECK(known > 0 && numel() % known == 0, "reshape: cannot reshape ", describe(), " to ",
                 shape_str(new_shape));
    s[infer] = numel() / known;
  }
  WAFFLE_CHECK(shape_numel(s) == numel(), "reshape: ", describe(), " has ", numel(),
               " elements, ", shape_str(new_shape), " needs ", shape_numel(s));
  Tensor base = contiguous();
  Tensor y = make_view(base, s, contiguous_strides(s), base.offset());
  if (auto n = make_node<ReshapeBackward>({&base}, shape())) attach(y, n);
  return y;
}

Tensor Tensor::transpose(int a, int b) const {
  a = norm_dim(a, ndim(), "transpose");
  b = norm_dim(b, ndim(), "transpose");
  Shape s = shape(), st = strides();
  std::swap(s[a], s[b]);
  std::swap(st[a], st[b]);
  Tensor y = make_view(*this, s, st, offset());
  if (auto n = make_node<TransposeBackward>({this}, a, b)) attach(y, n);
  return y;
}

Tensor Tensor::narrow(int dim, int64_t start, int64_t length) const {
  dim = norm_dim(dim, ndim(), "narrow");
  WAFFLE_CHECK(start >= 0 && length >= 0 && start + length <= shape()[dim], "narrow: [", start, ", ",
               start + length, ") out of range for dim ", dim, " of ", describe());
  Shape s = shape();
  s[dim] = length;
  Tensor y = make_view(*this, s, strides(), offset() + start * strides()[dim]);
  if (auto n = make_node<NarrowBackward>({this}, shape(), dim, start)) attach(y, n);
  return y;
}

namespace ops {

Tensor concat(const std::vector<Tensor>& xs, int dim) {
  WAFFLE_CHECK(!xs.empty(), "concat: no tensors given");
  const Tensor& first = xs[0];
  dim = norm_dim(dim, first.ndim(), "concat");
  Shape out_shape = first.shape();
  out_shape[dim] = 0;
  std::vector<int64_t> sizes;
  for (const Tensor& x : xs) {
    Shape a = x.shape(), b = first.shape();
    WAFFLE_CHECK(x.ndim() == first.ndim() && x.dtype() == first.dtype() &&
                     x.device() == first.device(),
                 "concat: ", x.describe(), " does not match ", first.describe());
    a[dim] = b[dim] = 0;
    WAFFLE_CHECK(a == b, "concat: shapes ", shape_str(x.shape()), " and ", shape_str(first.shape()),
                 " differ outside dim ", dim);
    sizes.push_back(x.size(dim));
    out_shape[dim] += x.size(dim);
  }
  Tensor y = Tensor::empty(out_shape, first.dtype(), first.device());
  int64_t at = 0;
  for (const Tensor& x : xs) {
    copy_strided(x, y.narrow(dim, at, x.size(dim)).detach());
    at += x.size(dim);
  }
  bool need = false;
  for (const Tensor& x : xs) need = need || x.requires_grad();
  if (need && grad_enabled()) {
    auto n = std::make_shared<ConcatBackward>(dim, sizes);
    for (const Tensor& x : xs) {
      n->input_shapes.push_back(x.shape());
      n->inputs.push_back(x.requires_grad() ? x.autograd_meta() : nullptr);
    }
    attach(y, n);
  }
  return y;
}

}  // namespace ops
}  // namespace waffle
