// Thin Tensor wrappers over the pre-processing arrays (model/preprocess.h): a batch as
// Tensors on a device, and the voxels and kNN graph computed on a device (the GPU path the
// model uses when it runs on CUDA).
//   features f32 [B, 5, Nmax], cells i32 [B, P, Nmax], occupied f32 [B, Nmax],
//   neighbours i32 [B, K + 1, Nmax]; knn_graph_tensor: xyz f32 [N, 3] -> i32 [K + 1, N].
#include "engine/error.h"
#include "kernels/device.h"
#include "kernels/knn.h"
#include "kernels/voxel.h"
#include "model/preprocess.h"

namespace waffle::model {

BatchTensors batch_to_tensors(const Batch& b, Device device) {
  const int64_t B = b.batch, N = b.n_max;
  BatchTensors t;
  t.features = Tensor::from_host(b.features.data(), {B, 5, N}, DType::F32, device);
  t.cells = Tensor::from_host(b.cells.data(), {B, int64_t(b.projections), N}, DType::I32, device);
  t.occupied = Tensor::from_host(b.occupied.data(), {B, N}, DType::F32, device);
  t.neighbors = Tensor::from_host(b.neighbors.data(), {B, int64_t(b.k) + 1, N}, DType::I32, device);
  return t;
}

std::vector<int64_t> voxelize_on(const float* xyz, int64_t n, int64_t stride, double voxel_size, Device device) {
  if (device != Device::CUDA || voxel_size <= 0 || n == 0) return voxelize(xyz, n, stride, voxel_size);
#ifdef WAFFLE_WITH_CUDA
  const Tensor pts = Tensor::from_host(xyz, {n, stride}, DType::F32, Device::CUDA);
  Tensor kept = Tensor::empty({n}, DType::I32, Device::CUDA);
  const int64_t count = kernels::cuda::voxelize(pts.data<float>(), n, stride, float(voxel_size),
                                                kept.data<int32_t>(), kernels::cuda::current_stream());
  if (count < 0) return voxelize(xyz, n, stride, voxel_size);  // too wide for 21-bit keys
  const std::vector<int32_t> idx = kept.narrow(0, 0, count).to_vector<int32_t>();
  return std::vector<int64_t>(idx.begin(), idx.end());
#else
  throw Error("voxelize_on: CUDA in a build without CUDA");
#endif
}

Tensor knn_graph_tensor(const Tensor& xyz, int k, const float* bounds) {
  WAFFLE_CHECK(xyz.defined() && xyz.dtype() == DType::F32 && xyz.ndim() == 2 && xyz.size(1) == 3,
               "knn_graph_tensor: xyz must be f32 [N, 3], got ",
               xyz.defined() ? xyz.describe() : std::string("an undefined tensor"));
  const Tensor x = xyz.contiguous();
  const int64_t n = x.size(0);
  WAFFLE_CHECK(n >= 1, "knn_graph_tensor: empty cloud");
  if (!x.is_cuda() || n - 1 < k) {  // tiny clouds take the host path (it pads with self)
    const std::vector<float> h = x.to_vector<float>();
    const std::vector<int32_t> g = knn_graph(h.data(), n, k, Device::CPU);
    return Tensor::from_host(g.data(), {int64_t(k) + 1, n}, DType::I32, x.device());
  }
#ifdef WAFFLE_WITH_CUDA
  Tensor out = Tensor::empty({int64_t(k) + 1, n}, DType::I32, Device::CUDA);
  kernels::KnnParams p = kernels::knn_graph_params(n, k);
  p.bounds = bounds;
  const float* d = x.data<float>();
  kernels::cuda::knn(d, d, p, out.data<int32_t>(), nullptr, kernels::cuda::current_stream());
  return out;
#else
  throw Error("knn_graph_tensor: a CUDA tensor in a build without CUDA");
#endif
}

AsyncNearest::AsyncNearest(const Tensor& kept_xyz, const Tensor& queries, const float* kept_bounds)
    : kept_(kept_xyz), queries_(queries) {
  auto good = [](const Tensor& t) {
    return t.defined() && t.is_cuda() && t.dtype() == DType::F32 && t.ndim() == 2 && t.size(1) == 3 &&
           t.is_contiguous();
  };
  WAFFLE_CHECK(good(kept_xyz) && kept_xyz.size(0) >= 1, "AsyncNearest: kept points must be contiguous CUDA f32 [N, 3], got ",
               kept_xyz.defined() ? kept_xyz.describe() : std::string("an undefined tensor"));
  WAFFLE_CHECK(good(queries), "AsyncNearest: the original points must be contiguous CUDA f32 [n, 3], got ",
               queries.defined() ? queries.describe() : std::string("an undefined tensor"));
#ifdef WAFFLE_WITH_CUDA
  const int64_t n = queries.size(0);
  idx_ = Tensor::empty({n}, DType::I32, Device::CUDA);
  stream_ = kernels::cuda::create_stream();
  // The search's stream does not wait on the thread's by itself (non-blocking): its inputs, and
  // the pool's reuse of these buffers, are ordered on the thread's stream up to here.
  kernels::cuda::stream_wait(stream_, kernels::cuda::current_stream());
  if (n > 0)
    kernels::cuda::nearest(kept_.data<float>(), kept_.size(0), queries_.data<float>(), n, idx_.data<int32_t>(),
                           nullptr, stream_, kept_bounds);
#else
  throw Error("AsyncNearest: a build without CUDA");
#endif
}

std::vector<int32_t> AsyncNearest::wait() {
  WAFFLE_CHECK(!done_, "AsyncNearest::wait: called twice");
  done_ = true;
  std::vector<int32_t> out(size_t(idx_.numel()));
#ifdef WAFFLE_WITH_CUDA
  if (!out.empty()) kernels::cuda::memcpy_d2h(out.data(), idx_.data_ptr(), out.size() * sizeof(int32_t), stream_);
  kernels::cuda::synchronize(stream_);
#endif
  return out;
}

AsyncNearest::~AsyncNearest() {
#ifdef WAFFLE_WITH_CUDA
  if (stream_) {
    try {  // the buffers go back to the pool only after the search is done
      kernels::cuda::synchronize(stream_);
      kernels::cuda::destroy_stream(stream_);
    } catch (...) {
    }
  }
#endif
}

}  // namespace waffle::model
