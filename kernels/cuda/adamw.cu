// CUDA AdamW update (see kernels/adamw.h): the same per-element operations, in the same order,
// as the CPU reference. Elementwise and memory bound (16 bytes read + 12 written per element):
// a grid-stride loop for one flat buffer; one block per span for a span table.
#include "kernels/adamw.h"
#include "kernels/cuda/check.cuh"

namespace waffle::kernels::cuda {
namespace {

constexpr int kThreads = 256;

struct Coef {
  float decay, b1, omb1, b2, omb2, step_size, bc2_sqrt, eps;
};
Coef coef(const AdamWScalars& s) {
  return {float(s.decay), float(s.beta1), float(s.one_minus_beta1), float(s.beta2), float(s.one_minus_beta2),
          float(s.step_size), float(s.bc2_sqrt), float(s.eps)};
}

__device__ inline void update_one(float* p, const float* g, float* m, float* v, int64_t i, const Coef& k) {
  const float gi = g[i];
  const float pi = p[i] * k.decay;
  const float mi = m[i] * k.b1 + k.omb1 * gi;
  const float vi = v[i] * k.b2 + k.omb2 * gi * gi;
  const float denom = sqrtf(vi) / k.bc2_sqrt + k.eps;
  m[i] = mi;
  v[i] = vi;
  p[i] = pi - k.step_size * (mi / denom);
}

__global__ void adamw_k(float* p, const float* g, float* m, float* v, int64_t n, Coef k) {
  for (int64_t i = blockIdx.x * (int64_t)blockDim.x + threadIdx.x; i < n; i += (int64_t)gridDim.x * blockDim.x)
    update_one(p, g, m, v, i, k);
}

__global__ void adamw_spans_k(const AdamWSpan<float>* spans, Coef k) {
  const AdamWSpan<float> s = spans[blockIdx.x];
  for (int64_t i = threadIdx.x; i < s.n; i += blockDim.x) update_one(s.p, s.g, s.m, s.v, i, k);
}

}  // namespace

void adamw_update(float* p, const float* g, float* m, float* v, int64_t n, const AdamWScalars& s, Stream st) {
  if (n == 0) return;
  adamw_k<<<grid_for(n, kThreads), kThreads, 0, as_cuda(st)>>>(p, g, m, v, n, coef(s));
  WAFFLE_CUDA_LAUNCH_CHECK("adamw_update");
}

void adamw_update_spans(const AdamWSpan<float>* spans, int64_t count, const AdamWScalars& s, Stream st) {
  if (count == 0) return;
  WAFFLE_CHECK(count <= 0x7fffffff, "adamw_update_spans: ", count, " spans exceed one launch");
  adamw_spans_k<<<static_cast<unsigned>(count), kThreads, 0, as_cuda(st)>>>(spans, coef(s));
  WAFFLE_CUDA_LAUNCH_CHECK("adamw_update_spans");
}

}  // namespace waffle::kernels::cuda
