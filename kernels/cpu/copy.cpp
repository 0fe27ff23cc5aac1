// CPU copies, casts and fills (see kernels/copy.h). Half and bfloat16 conversions round to
// nearest even, as CUDA's __float2half_rn / __float2bfloat16_rn do, so both devices agree.
#include "kernels/copy.h"

#include <algorithm>
#include <cmath>
#include <cstring>

namespace waffle::kernels::cpu {
namespace {

// Merges neighbouring dims that are contiguous in both source and destination (so a concat
// along channels copies whole channel blocks), drops dims of size 1.
StridedCopyParams coalesce(const StridedCopyParams& p) {
  StridedCopyParams c;
  c.elem_size = p.elem_size;
  for (int d = 0; d < p.ndim; ++d) {
    if (p.shape[d] == 1) continue;
    if (c.ndim > 0) {
      const int l = c.ndim - 1;  // the last kept dim (outer) and d (inner) merge
      if (c.src_strides[l] == p.shape[d] * p.src_strides[d] && c.dst_strides[l] == p.shape[d] * p.dst_strides[d]) {
        c.shape[l] *= p.shape[d];
        c.src_strides[l] = p.src_strides[d];
        c.dst_strides[l] = p.dst_strides[d];
        continue;
      }
    }
    c.shape[c.ndim] = p.shape[d];
    c.src_strides[c.ndim] = p.src_strides[d];
    c.dst_strides[c.ndim] = p.dst_strides[d];
    ++c.ndim;
  }
  return c;
}

// Row by row over the innermost dim: the outer index is decomposed once per row, and rows
// contiguous on both sides are one memcpy.
template <class E>
void copy_typed(const E* src, E* dst, const StridedCopyParams& p_in) {
  const StridedCopyParams p = coalesce(p_in);
  if (p.ndim == 0) {
    dst[0] = src[0];
    return;
  }
  const int last = p.ndim - 1;
  const int64_t inner = p.shape[last], ss = p.src_strides[last], ds = p.dst_strides[last];
  int64_t rows = 1;
  for (int d = 0; d < last; ++d) rows *= p.shape[d];
  // Few long rows (a concat's channel blocks): split each row between the threads.
  const int64_t chunk = rows >= 64 ? inner : std::max<int64_t>(4096, inner / 64);
  const int64_t pieces = (inner + chunk - 1) / chunk;
#pragma omp parallel for schedule(static) if (rows * inner > 65536)
  for (int64_t t = 0; t < rows * pieces; ++t) {
    const int64_t r = t / pieces, j0 = (t % pieces) * chunk, j1 = std::min(inner, j0 + chunk);
    int64_t rem = r, so = 0, dso = 0;
    for (int d = last - 1; d >= 0; --d) {
      const int64_t idx = rem % p.shape[d];
      rem /= p.shape[d];
      so += idx * p.src_strides[d];
      dso += idx * p.dst_strides[d];
    }
    if (ss == 1 && ds == 1) {
      std::memcpy(dst + dso + j0, src + so + j0, size_t(j1 - j0) * sizeof(E));
    } else {
      for (int64_t j = j0; j < j1; ++j) dst[dso + j * ds] = src[so + j * ss];
    }
  }
}

uint16_t f32_to_f16(float f) {
  uint32_t x;
  std::memcpy(&x, &f, 4);
  uint32_t sign = (x >> 16) & 0x8000u;
  uint32_t mag = x & 0x7fffffffu;
  if (mag >= 0x7f800000u) return static_cast<uint16_t>(sign | (mag > 0x7f800000u ? 0x7e00u : 0x7c00u));
  if (mag >= 0x477ff000u) return static_cast<uint16_t>(sign | 0x7c00u);  // rounds to inf
  if (mag < 0x38800000u) {  // subnormal half (or zero)
    float a;
    std::memcpy(&a, &mag, 4);
    // scale so the half subnormal unit (2^-24) becomes 1, then round to nearest even
    float scaled = a * 16777216.0f;
    uint32_t r = static_cast<uint32_t>(std::nearbyint(scaled));
    return static_cast<uint16_t>(sign | r);
  }
  uint32_t e = ((mag >> 23) - 112) << 10;
  uint32_t m = (mag >> 13) & 0x3ffu;
  uint32_t h = e | m;
  uint32_t rest = mag & 0x1fffu;
  if (rest > 0x1000u || (rest == 0x1000u && (h & 1u))) ++h;
  return static_cast<uint16_t>(sign | h);
}

float f16_to_f32(uint16_t h) {
  uint32_t sign = (h & 0x8000u) << 16;
  uint32_t e = (h >> 10) & 0x1fu, m = h & 0x3ffu;
  uint32_t x;
  if (e == 0) {
    float f = std::ldexp(static_cast<float>(m), -24);
    std::memcpy(&x, &f, 4);
    x |= sign;
  } else if (e == 31) {
    x = sign | 0x7f800000u | (m << 13);
  } else {
    x = sign | ((e + 112) << 23) | (m << 13);
  }
  float f;
  std::memcpy(&f, &x, 4);
  return f;
}

uint16_t f32_to_bf16(float f) {
  uint32_t x;
  std::memcpy(&x, &f, 4);
  if ((x & 0x7fffffffu) > 0x7f800000u) return static_cast<uint16_t>((x >> 16) | 0x40u);  // NaN
  x += 0x7fffu + ((x >> 16) & 1u);
  return static_cast<uint16_t>(x >> 16);
}
float bf16_to_f32(uint16_t b) {
  uint32_t x = static_cast<uint32_t>(b) << 16;
  float f;
  std::memcpy(&f, &x, 4);
  return f;
}

double load(const void* src, CastType t, int64_t i) {
  switch (t) {
    case CastType::F32: return static_cast<const float*>(src)[i];
    case CastType::F64: return static_cast<const double*>(src)[i];
    case CastType::F16: return f16_to_f32(static_cast<const uint16_t*>(src)[i]);
    case CastType::BF16: return bf16_to_f32(static_cast<const uint16_t*>(src)[i]);
  }
  return 0;
}
void store(void* dst, CastType t, int64_t i, double v) {
  switch (t) {
    case CastType::F32: static_cast<float*>(dst)[i] = static_cast<float>(v); break;
    case CastType::F64: static_cast<double*>(dst)[i] = v; break;
    // via float first, as on the GPU (double -> half directly could round differently)
    case CastType::F16: static_cast<uint16_t*>(dst)[i] = f32_to_f16(static_cast<float>(v)); break;
    case CastType::BF16: static_cast<uint16_t*>(dst)[i] = f32_to_bf16(static_cast<float>(v)); break;
  }
}

}  // namespace

void strided_copy(const void* src, void* dst, const StridedCopyParams& p) {
  switch (p.elem_size) {
    case 1: copy_typed(static_cast<const uint8_t*>(src), static_cast<uint8_t*>(dst), p); break;
    case 2: copy_typed(static_cast<const uint16_t*>(src), static_cast<uint16_t*>(dst), p); break;
    case 4: copy_typed(static_cast<const uint32_t*>(src), static_cast<uint32_t*>(dst), p); break;
    default: copy_typed(static_cast<const uint64_t*>(src), static_cast<uint64_t*>(dst), p); break;
  }
}

void cast(const void* src, CastType from, void* dst, CastType to, int64_t n) {
#pragma omp parallel for if (n > 65536)
  for (int64_t i = 0; i < n; ++i) store(dst, to, i, load(src, from, i));
}

void fill(void* dst, size_t elem_size, const void* value, int64_t n) {
  auto* d = static_cast<unsigned char*>(dst);
#pragma omp parallel for if (n > 65536)
  for (int64_t i = 0; i < n; ++i) std::memcpy(d + i * elem_size, value, elem_size);
}

}  // namespace waffle::kernels::cpu
