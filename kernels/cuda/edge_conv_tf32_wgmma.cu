// edge_conv_max on Hopper's TF32 warpgroup products (wgmma, sm_90a), the TF32 embedding
// (--precision tf32) at the model's F = G = 256 (K = 16, C <= 5): y[b, g, n] = max over the 16
// neighbours m of (w2 h)[g], h = relu(b1 + w1 (x[m] - x[n])), with w2 and h rounded to TF32.
// cuBLAS's TF32 chunks (edge_conv_gemm.cu) write each chunk's hidden layer and product to memory
// and read them back: 2.39 ms on an H100 (session 18). Here, as in the fp16 kernel
// (edge_conv_wgmma.cu, whose hidden-layer pieces edge_conv_wgmma.cuh shares):
//   - the hidden layer comes from the tensor cores, a quarter of F (64 channels) at a time: one
//     64 x 64 x 16 fp16 product of the split differences and w1 (about 22 bits kept), then
//     relu(. + b1) rounded to TF32 straight into the TF32 products' A fragments;
//   - a block holds one half of w2 (128 output channels x 256, TF32 in fp32 words: 128 KB,
//     128-byte swizzled), so each tile is taken by two blocks, one a half (the hidden layer made
//     twice: two small products a tile); each quarter's 8 k steps are 64 x 128 x 8 TF32 products;
//   - the fp32 accumulator fragment holds columns (2q, 2q + 1) of each 8, the TF32 A fragment
//     (q, q + 4): taking the one as the other reads a k step's hidden channels in the order
//     0, 2, 4, 6, 1, 3, 5, 7, so w2's columns are stored in that order (wgmma::tf32_fragment_column);
//   - the max over a point's 16 rows from the accumulators (nan_max, lanes_max), then through
//     shared memory to y [B, G, N].
// Roundings: h and w2 to TF32 once (to nearest, ties away), fp32 sums; the CPU's fp32 sums in
// another order: agreement within the TF32 bound (tests/test_edge_conv_tf32.cpp). Fixed
// orders: deterministic. On by default (kernels/fused.h, WgmmaKernel::kEmbeddingTf32): the L48
// TF32 network 12.8 ms with it against 14.2 with cuBLAS's chunks (H100, session 19).
#include <algorithm>

#include "kernels/cuda/check.cuh"
#include "kernels/cuda/edge_conv_wgmma.cuh"
#include "kernels/fused.h"

namespace waffle::kernels::cuda {
namespace {
using namespace edge_wgmma;

constexpr int kG = 256, kOut = 128;  // w2's rows a block: one half of G (wgmma m64n128k8)
constexpr int kQuarter = 64;         // hidden channels a hidden product (wgmma m64n64k16)
constexpr int kQuarters = kF / kQuarter;
constexpr int kStepsPerQuarter = kQuarter / 8;  // TF32 k steps
// w2's half: 8 boxes of 32 input channels (128-byte rows) x 128 rows, swizzled; then the hidden
// products' operands (edge_conv_wgmma.cuh); each warpgroup's [kPoints][kOut] staging of y.
constexpr int kBoxCols = 32;
constexpr int kBoxBytes = kOut * 128;                  // 16 KB
constexpr int kW2Bytes = (kF / kBoxCols) * kBoxBytes;  // 128 KB
constexpr int kSmemBytes = kAlign + kW2Bytes + kW1Bytes + 2 * kF * 4 + 2 * kPoints * kOut * 4;

#if defined(__CUDA_ARCH_FEAT_SM90_ALL)

__global__ void __launch_bounds__(kThreads, 1)
    edge_conv_tf32_wgmma_k(const float* __restrict__ x, const int32_t* __restrict__ nbr, const float* __restrict__ w1,
                           const float* __restrict__ b1, const float* __restrict__ w2, float* __restrict__ y,
                           EdgeConvShape s, uint64_t* bad) {
  extern __shared__ __align__(128) unsigned char smem_raw[];
  const SharedLayout l = shared_layout(smem_raw, kW2Bytes);
  unsigned char *w2s = l.w2s, *w1s = l.w1s;
  float *b1s = l.b1s, *w1_up = l.w1_up;
  const int tid = threadIdx.x, wg = tid >> 7, warp = (tid >> 5) & 3, lane = tid & 31, q = lane & 3;
  float* out_s = l.rest + wg * kPoints * kOut;  // the warpgroup's [kPoints][kOut]
  const int half = static_cast<int>(blockIdx.x & 1);  // w2's rows 128 half ..
  const int64_t N = s.N;

  for (int i = tid; i < kOut * kF; i += kThreads) {  // w2[128 half + g][k], rounded to TF32, to its place
    const int g = i / kF, k = i % kF, col = wgmma::tf32_fragment_column(k), cc = col % kBoxCols;
    *reinterpret_cast<uint32_t*>(w2s + (col / kBoxCols) * kBoxBytes + g * 128 + (((cc / 4) ^ (g % 8)) << 4) +
                                 (cc % 4) * 4) = wgmma::to_tf32(w2[(half * kOut + g) * kF + k]);
  }
  Scale column[kMaxC];
  load_hidden_operands(w1, b1, static_cast<int>(s.C), w1s, b1s, w1_up, column);
  wgmma::fence_proxy_async();  // the operands' writes visible to the products
  __syncthreads();

  const uint32_t w2a = wgmma::smem_address(w2s), w1a = wgmma::smem_address(w1s);
  const int64_t per_batch = (N + kPoints - 1) / kPoints, tiles = s.B * per_batch;
  const int64_t stride = static_cast<int64_t>(gridDim.x / 2) * 2;  // the half's blocks, two tiles each
  float acc[64];                          // y's 64 x 128 of the half
  float hacc[32];                         // a quarter's hidden sums, 64 x 64
  uint32_t frag[kStepsPerQuarter][4];     // that quarter as TF32 A fragments
  float rel[2][kMaxC];
  int64_t t = static_cast<int64_t>(blockIdx.x / 2) * 2 + wg;
  if (t < tiles) tile_differences(x, nbr, s, t, per_batch, bad, rel);
  for (; t < tiles; t += stride) {
    uint32_t a[4];
    float up[2];
    difference_fragment(rel, column, q, a, up);
#pragma unroll
    for (int u = 0; u < kQuarters; ++u) {
      wgmma::fence();
      wgmma::mma_rs_n64_first(hacc, a, wgmma::descriptor(w1a + u * (kQuarter / 8) * kW1GroupBytes, kCoreBytes,
                                                          kW1GroupBytes));
      wgmma::commit();
      wgmma::wait<0>();  // (and the last quarter's TF32 products: their fragments are rewritten below)
      wgmma::fence_operands(hacc);
#pragma unroll
      for (int j = 0; j < kStepsPerQuarter; ++j) {
        const int f = u * kQuarter + 8 * j + 2 * q;
        const float2 bias = *reinterpret_cast<const float2*>(b1s + f), wu = *reinterpret_cast<const float2*>(w1_up + f);
        // hacc[4j ..]: (r, f), (r, f + 1), (r + 8, f), (r + 8, f + 1); the ReLU keeps a NaN
        auto h = [&](int i, int e, float u_f, float b_f) {
          const float z = fmaf(hacc[4 * j + i] * up[e], u_f, b_f);
          return wgmma::to_tf32(z < 0.f ? 0.f : z);
        };
        frag[j][0] = h(0, 0, wu.x, bias.x);  // (r, k step column q): channel f
        frag[j][1] = h(2, 1, wu.x, bias.x);  // (r + 8, q)
        frag[j][2] = h(1, 0, wu.y, bias.y);  // (r, q + 4): channel f + 1
        frag[j][3] = h(3, 1, wu.y, bias.y);  // (r + 8, q + 4)
      }
      wgmma::fence();
#pragma unroll
      for (int j = 0; j < kStepsPerQuarter; ++j) {
        const int step = u * kStepsPerQuarter + j;  // hidden channels 8 step ..
        const uint64_t b = wgmma::swizzled_descriptor(w2a + (step / 4) * kBoxBytes + (step % 4) * 32);
        if (step == 0)
          wgmma::mma_tf32_rs_n128_first(acc, frag[j], b);
        else
          wgmma::mma_tf32_rs_n128(acc, frag[j], b);
      }
      wgmma::commit();
      if (u == 0 && t + stride < tiles) tile_differences(x, nbr, s, t + stride, per_batch, bad, rel);
    }
    wgmma::wait<0>();
    wgmma::fence_operands(acc);
    asm volatile("bar.sync %0, 128;" ::"r"(wg + 1) : "memory");  // the last tile's out_s was read
#pragma unroll
    for (int j = 0; j < kOut / 8; ++j)
#pragma unroll
      for (int e = 0; e < 2; ++e) {
        const float v = lanes_max(nan_max(acc[4 * j + e], acc[4 * j + 2 + e]));
        if (lane < 4) out_s[warp * kOut + 8 * j + 2 * q + e] = v;
      }
    asm volatile("bar.sync %0, 128;" ::"r"(wg + 1) : "memory");
    // y[b, 128 half + g, n0 .. n0 + 3]: a thread a channel, its 4 points' values in a row.
    const int64_t b = t / per_batch, n0 = (t % per_batch) * kPoints;
    const int points = static_cast<int>(std::min<int64_t>(kPoints, N - n0));
    const int g = tid & 127;
    float* dst = y + (b * kG + half * kOut + g) * N + n0;
    for (int p = 0; p < points; ++p) dst[p] = out_s[p * kOut + g];
  }
}

#else
__global__ void edge_conv_tf32_wgmma_k(const float*, const int32_t*, const float*, const float*, const float*, float*,
                                       EdgeConvShape, uint64_t*) {
  __trap();  // not built for sm_90a: the host never launches it (edge_conv_tf32_wgmma)
}
#endif

}  // namespace

bool edge_conv_tf32_wgmma(const EdgeConvShape& s) { return serves(s, WgmmaKernel::kEmbeddingTf32, kSmemBytes); }

void edge_conv_max_tf32_wgmma_fwd(const float* x, const int32_t* nbr, const float* w1, const float* b1, const float* w2,
                                  float* y, const EdgeConvShape& s, uint64_t* bad, Stream st) {
  if (s.B * s.N == 0) return;
  check_serves(edge_conv_tf32_wgmma(s), "TF32 wgmma", s);
  static const int sms = [] {
    WAFFLE_CUDA_CHECK(
        cudaFuncSetAttribute(edge_conv_tf32_wgmma_k, cudaFuncAttributeMaxDynamicSharedMemorySize, kSmemBytes));
    return device_attribute<cudaDevAttrMultiProcessorCount>();
  }();
  const int64_t pairs = tile_pairs(s);
  const unsigned per_half = static_cast<unsigned>(std::max<int64_t>(1, std::min<int64_t>(sms / 2, pairs)));
  edge_conv_tf32_wgmma_k<<<2 * per_half, kThreads, kSmemBytes, as_cuda(st)>>>(x, nbr, w1, b1, w2, y, s, bad);
  WAFFLE_CUDA_LAUNCH_CHECK("edge_conv_max (TF32, wgmma)");
}

}  // namespace waffle::kernels::cuda
