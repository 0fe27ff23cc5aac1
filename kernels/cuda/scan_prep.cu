// CUDA pre-processing of a scan after its voxel choice (see kernels/scan_prep.h). Every float
// operation is written with its rounding (__fmul_rn and friends), so nvcc cannot fuse a multiply
// and an add that the host computes apart.
#include <cub/device/device_select.cuh>

#include <cfloat>
#include <climits>
#include <cstring>

#include "kernels/cuda/check.cuh"
#include "kernels/cuda/scratch.cuh"
#include "kernels/device.h"
#include "kernels/scan_prep.h"

namespace waffle::kernels::cuda {
namespace {

constexpr int kThreads = 256;

__global__ void first_nonfinite_k(const float* __restrict__ p, int64_t n, int64_t stride,
                                  unsigned long long* first) {
  unsigned long long local = n;
  for (int64_t i = blockIdx.x * (int64_t)blockDim.x + threadIdx.x; i < n; i += (int64_t)gridDim.x * blockDim.x)
    for (int a = 0; a < 4; ++a)
      if (!isfinite(p[i * stride + a]) && (unsigned long long)i < local) local = i;
  if (local < (unsigned long long)n) atomicMin(first, local);
}

// Floats as ints whose signed order is the floats' (NaN-free values), for atomic min / max.
__device__ int ordered(float f) {
  const int i = __float_as_int(f);
  return i >= 0 ? i : i ^ 0x7fffffff;
}
float unordered(int i) {
  const int b = i >= 0 ? i : i ^ 0x7fffffff;
  float f;
  memcpy(&f, &b, sizeof f);
  return f;
}

struct CropScratch {
  int64_t kept;
  int box[6];  // ordered() of lo x, y, z, hi x, y, z
};

__global__ void crop_flags_k(const float* __restrict__ p, int64_t stride, const int32_t* __restrict__ heads,
                             int64_t nv, CropBox box, uint8_t* __restrict__ flag, CropScratch* out) {
  int lo[3] = {INT_MAX, INT_MAX, INT_MAX}, hi[3] = {INT_MIN, INT_MIN, INT_MIN};
  for (int64_t j = blockIdx.x * (int64_t)blockDim.x + threadIdx.x; j < nv; j += (int64_t)gridDim.x * blockDim.x) {
    const float* q = p + stride * heads[j];
    bool inside = true;
    for (int a = 0; a < 3; ++a) inside = inside && double(q[a]) > box.lo[a] && double(q[a]) < box.hi[a];
    flag[j] = inside;
    if (inside)
      for (int a = 0; a < 3; ++a) {
        const int o = ordered(q[a]);
        lo[a] = min(lo[a], o), hi[a] = max(hi[a], o);
      }
  }
  for (int a = 0; a < 3; ++a)  // a warp's bounds, then one atomic per warp and axis
    for (int s = 16; s > 0; s /= 2) {
      lo[a] = min(lo[a], __shfl_xor_sync(0xffffffffu, lo[a], s));
      hi[a] = max(hi[a], __shfl_xor_sync(0xffffffffu, hi[a], s));
    }
  if (threadIdx.x % 32 == 0)
    for (int a = 0; a < 3; ++a) {
      if (lo[a] != INT_MAX) atomicMin(&out->box[a], lo[a]);
      if (hi[a] != INT_MIN) atomicMax(&out->box[3 + a], hi[a]);
    }
}

// The host's CellRule (model/preprocess.cpp), operation for operation.
__device__ int32_t plane_cell(const ProjectionRule& r, const float* p) {
  long long q0 = (long long)trunc((double(p[r.a0]) - r.lo0) / r.r0);
  long long q1 = (long long)trunc((double(p[r.a1]) - r.lo1) / r.r1);
  q0 = q0 < 0 ? 0 : (q0 > r.g0 - 1 ? r.g0 - 1 : q0);
  q1 = q1 < 0 ? 0 : (q1 > r.g1 - 1 ? r.g1 - 1 : q1);
  return int32_t(q0 * r.g1 + q1);
}

__device__ float depth_of(float x, float y, float z) {
  return __fsqrt_rn(__fadd_rn(__fadd_rn(__fmul_rn(x, x), __fmul_rn(y, y)), __fmul_rn(z, z)));
}

__device__ int32_t range_cell(const ProjectionRule& r, const float* p) {
  const float pi_f = float(M_PI), W = float(r.width), H = float(r.height);
  const float x = p[0], y = p[1], z = p[2];
  const float depth = depth_of(x, y, z);
  // libm's atan2f and asinf are correctly rounded nearly always: so is the double's rounding.
  const float yaw = -float(atan2(double(y), double(x)));
  const float pitch = depth > 0 ? float(asin(double(__fdiv_rn(z, depth)))) : 0.0f;
  const float uf = floorf(__fmul_rn(__fmul_rn(0.5f, __fadd_rn(__fdiv_rn(yaw, pi_f), 1.0f)), W));
  const float vf = floorf(__fmul_rn(__fsub_rn(1.0f, __fdiv_rn(__fadd_rn(pitch, r.adown), r.fov)), H));
  int u = isfinite(uf) ? int(fminf(fmaxf(uf, -1.0f), W)) : 0;
  int v = isfinite(vf) ? int(fminf(fmaxf(vf, -1.0f), H)) : 0;
  u = min(max(u, 0), r.width - 1);
  v = min(max(v, 0), r.height - 1);
  return int32_t(v * r.width + u);
}

struct Rules {
  ProjectionRule r[kMaxProjections];
};

__global__ void kept_rows_k(const float* __restrict__ p, int64_t stride, const int32_t* __restrict__ kept, int64_t N,
                            Rules rules, int P, float* __restrict__ xyz, float* __restrict__ feat,
                            int32_t* __restrict__ cells) {
  for (int64_t j = blockIdx.x * (int64_t)blockDim.x + threadIdx.x; j < N; j += (int64_t)gridDim.x * blockDim.x) {
    const float* q = p + stride * kept[j];
    const float x = q[0], y = q[1], z = q[2];
    xyz[3 * j] = x, xyz[3 * j + 1] = y, xyz[3 * j + 2] = z;
    feat[j] = q[3];
    feat[N + j] = x, feat[2 * N + j] = y, feat[3 * N + j] = z;
    feat[4 * N + j] = depth_of(x, y, z);
    for (int r = 0; r < P; ++r)
      cells[r * N + j] = rules.r[r].plane ? plane_cell(rules.r[r], q) : range_cell(rules.r[r], q);
  }
}

__global__ void rows_xyz_k(const float* __restrict__ p, int64_t n, int64_t stride, float* __restrict__ xyz) {
  for (int64_t i = blockIdx.x * (int64_t)blockDim.x + threadIdx.x; i < n; i += (int64_t)gridDim.x * blockDim.x)
    for (int a = 0; a < 3; ++a) xyz[3 * i + a] = p[i * stride + a];
}

size_t align_up(size_t b) { return (b + 255) & ~size_t(255); }

}  // namespace

int64_t first_nonfinite(const float* pts, int64_t n, int64_t stride, Stream st) {
  if (n == 0) return 0;
  cudaStream_t s = as_cuda(st);
  const Scratch word(sizeof(unsigned long long), st);
  auto* first = word.as<unsigned long long>();
  unsigned long long host = n;
  memcpy_h2d(first, &host, sizeof host, st);
  first_nonfinite_k<<<grid_for(n, kThreads, 1024), kThreads, 0, s>>>(pts, n, stride, first);
  WAFFLE_CUDA_LAUNCH_CHECK("first_nonfinite");
  memcpy_d2h(&host, first, sizeof host, st);
  return int64_t(host);
}

CropResult crop_heads(const float* pts, int64_t stride, const int32_t* heads, int64_t nv, const CropBox& box,
                      int32_t* kept, Stream st) {
  CropResult r;
  if (nv == 0) return r;
  WAFFLE_CHECK(nv < (int64_t(1) << 31), "crop_heads (CUDA): ", nv, " points exceed the int32 index");
  cudaStream_t s = as_cuda(st);
  const int n32 = static_cast<int>(nv);
  size_t select_bytes = 0;
  WAFFLE_CUDA_CHECK(cub::DeviceSelect::Flagged(nullptr, select_bytes, (const int32_t*)nullptr, (const uint8_t*)nullptr,
                                               (int32_t*)nullptr, (int64_t*)nullptr, n32, s));
  // One scratch block: the count and bounds, the flags, cub's temporary storage.
  const size_t head = align_up(sizeof(CropScratch)), fb = align_up(size_t(nv));
  const Scratch block(head + fb + select_bytes, st);
  char* base = block.as<char>();
  CropScratch* scratch = reinterpret_cast<CropScratch*>(base);
  uint8_t* flag = reinterpret_cast<uint8_t*>(base + head);
  CropScratch host{0, {INT_MAX, INT_MAX, INT_MAX, INT_MIN, INT_MIN, INT_MIN}};
  memcpy_h2d(scratch, &host, sizeof host, st);
  crop_flags_k<<<grid_for(nv, kThreads, 1024), kThreads, 0, s>>>(pts, stride, heads, nv, box, flag, scratch);
  WAFFLE_CUDA_LAUNCH_CHECK("crop_flags");
  WAFFLE_CUDA_CHECK(
      cub::DeviceSelect::Flagged(base + head + fb, select_bytes, heads, flag, kept, &scratch->kept, n32, s));
  memcpy_d2h(&host, scratch, sizeof host, st);
  r.kept = host.kept;
  for (int a = 0; a < 6; ++a) r.box[a] = unordered(host.box[a]);
  return r;
}

void kept_rows(const float* pts, int64_t stride, const int32_t* kept, int64_t N, const ProjectionRule* rules, int P,
               float* xyz, float* features, int32_t* cells, Stream st) {
  WAFFLE_CHECK(P >= 1 && P <= kMaxProjections, "kept_rows (CUDA): ", P, " projections (1 to ", kMaxProjections,
               " supported)");
  if (N == 0) return;
  Rules r;
  for (int i = 0; i < P; ++i) r.r[i] = rules[i];
  kept_rows_k<<<grid_for(N, kThreads), kThreads, 0, as_cuda(st)>>>(pts, stride, kept, N, r, P, xyz, features, cells);
  WAFFLE_CUDA_LAUNCH_CHECK("kept_rows");
}

void rows_xyz(const float* pts, int64_t n, int64_t stride, float* xyz, Stream st) {
  if (n == 0) return;
  rows_xyz_k<<<grid_for(n, kThreads), kThreads, 0, as_cuda(st)>>>(pts, n, stride, xyz);
  WAFFLE_CUDA_LAUNCH_CHECK("rows_xyz");
}

}  // namespace waffle::kernels::cuda
