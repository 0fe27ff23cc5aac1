// Fused inference blocks of the network (SPEC section 3): each reads its input once and keeps
// its wide intermediates in cache (CPU) or registers and shared memory (CUDA).
//
// edge_conv_max: the embedding's neighbourhood branch without the [B, F, N, K] tensor.
//   x [B, C, N], nbr [B, N*K] (neighbour k of point n at n*K + k), w1 [F, C], b1 [F], w2 [G, F]:
//   y[b, g, n] = max_k sum_f w2[g, f] relu(b1[f] + sum_c w1[f, c] (x[b, c, nbr] - x[b, c, n]))
//   (the max keeps the first of equal values and lets a NaN win, the rule of max_k).
// channel_mlp: the channel mix's two products with the ReLU and the residual between them.
//   x [B, F, N], w1 [H, F], b1 [H], w2 [F, H], b2 [F]:  y = x + w2 relu(w1 x + b1) + b2.
// spatial_mix: the spatial mix of one layer (BatchNorm folded to a per-channel affine).
//   x [B, C, N], plan (kernels/index.h) of the cell index idx [B, N] into H x W cells,
//   weight [B, N], scale / shift [C], w1 / w2 [C, 3, 3], b1 / b2 [C]:
//   g = scatter_add(x * scale + shift, plan, weight) -> [B, C, H, W]
//   y = x + gather(dw3x3(relu(dw3x3(g, w1, b1)), w2, b2), idx)      (dw3x3: depth-wise, zero pad 1)
// cpu: one (b, c) plane at a time per OpenMP thread: scatter, both convolutions, gather and the
//   residual add happen on planes that stay in L2 (a 250 x 250 plane is 250 KB).
// cpu: tiles of points (edge_conv_max: 32 points x K; channel_mlp: 256 columns) per OpenMP
//   thread, Eigen products on the tiles, so the intermediates never leave the core's cache.
// cuda: edge_conv_max is chunks of points through cuBLAS (kernels/cuda/edge_conv_gemm.cu; C <= 8):
//   the hidden ReLU layer of a chunk, cuBLAS's product, the max over k. (A 128 x 128 SIMT tile
//   with the hidden layer computed on the fly took 7.2 ms against cuBLAS's 4.6 strict / 2.2 TF32
//   and was removed in session 6.) spatial_mix is three passes
//   (kernels/cuda/spatial_mix.cu): the scatter with the affine, both convolutions with the ReLU
//   in shared memory, the gather with the residual add. channel_mlp
//   (kernels/cuda/channel_mlp.cu) in TF32 is one tensor-core kernel that keeps a 64-point tile
//   of x and of the hidden layer in shared memory (F, H multiples of 16 up to 256); in strict
//   fp32, or for other widths, the two cuBLAS products of kernels/gemm.h with an in-place ReLU
//   and residual add (the products dominate).
#pragma once
#include <cstdint>

#include "kernels/common.h"

namespace waffle::kernels {

struct EdgeConvShape {
  int64_t B = 1, C = 1, N = 1, K = 1, F = 1, G = 1;
};
struct MlpShape {
  int64_t B = 1, F = 1, H = 1, N = 1;
  bool tf32 = false;  // CUDA only: TF32 tensor cores for the products
};

struct SpatialMixShape {
  int64_t B = 1, C = 1, N = 1, H = 1, W = 1;
};
struct ScatterPlanView;

namespace cpu {
template <class T>
void spatial_mix_fwd(const T* x, const int32_t* idx, const ScatterPlanView& plan, const T* weight, const T* scale,
                     const T* shift, const T* w1, const T* b1, const T* w2, const T* b2, T* y,
                     const SpatialMixShape& s);
template <class T>
void edge_conv_max_fwd(const T* x, const int32_t* nbr, const T* w1, const T* b1, const T* w2, T* y,
                       const EdgeConvShape& s);
template <class T>
void channel_mlp_fwd(const T* x, const T* w1, const T* b1, const T* w2, const T* b2, T* y, const MlpShape& s);
}  // namespace cpu

namespace cuda {
// edge_conv_max through cuBLAS, chunk_cols columns (chunk_cols / K points) at a time
// (kernels/cuda/edge_conv_gemm.cu); tf32: TF32 tensor-core products, else strict fp32. scratch:
// at least edge_conv_gemm_scratch_floats(s, chunk_cols) floats. bad: the bad-index word of
// kernels/index.h (first out-of-range position of nbr), or null.
// Columns per chunk: on the H100 (sessions 5-6) 8,192 / 16,384 / 65,536 / 131,072 / 262,144 /
// 1,048,576 (one chunk at the model's 937,088 columns) took 10.1 / 6.6 / 2.8 / 2.3 / 2.1 / 1.9 ms
// in TF32 at the model's shape: a chunk costs ~86 us beyond its work (not yet profiled: cuBLAS
// on short products, or the hidden-layer kernel of a small chunk filling few SMs), so few large
// chunks beat L2 residency. 262,144 keeps the scratch at 2 x 256 MB (F = G = 256) for 90 % of
// one chunk's speed (which needs 2 x 1 GB).
constexpr int64_t kEdgeConvChunkCols = 262144;
int64_t edge_conv_gemm_scratch_floats(const EdgeConvShape& s, int64_t chunk_cols);
void edge_conv_max_gemm_fwd(const float* x, const int32_t* nbr, const float* w1, const float* b1, const float* w2,
                            float* y, float* scratch, int64_t chunk_cols, bool tf32, const EdgeConvShape& s,
                            uint64_t* bad, Stream st);
// edge_conv_max in one kernel with fp16 tensor-core products (kernels/cuda/edge_conv_fused.cu;
// the --precision fp16 embedding): w2 [G, F] as __half (void* keeps cuda_fp16.h out of this
// header); x, w1, b1, y fp32; the hidden layer rounded once to fp16; fp32 sums. For K = 16,
// G = 256, F a multiple of 16 up to 256, C <= 8 (the model's shapes; edge_conv_f16_supported
// says whether this device takes them).
bool edge_conv_f16_supported(const EdgeConvShape& s);
// Hopper's warpgroup products (wgmma, sm_90a): the channels-last fp16 channel mix
// (kernels/cuda/channel_mlp_last_wgmma.cu) and, at F = 256, the fp16 embedding
// (kernels/cuda/edge_conv_wgmma.cu; in TF32, kernels/cuda/edge_conv_tf32_wgmma.cu) take
// one-kernel wgmma forms on compute capability 9.0
// devices, in builds with sm_90a code (CMAKE_CUDA_ARCHITECTURES 90a), each when switched on:
// set_wgmma (which returns the previous setting), or WAFFLE_WGMMA in the environment ("1" both,
// "0" none, or a list of "channel_mix", "embedding", "embedding_tf32", "channel_mix_tf32": A/B
// timings in one run); the defaults are
// wgmma_switch.cu's kOnByDefault.
enum class WgmmaKernel { kChannelMix, kEmbedding, kEmbeddingTf32, kChannelMixTf32 };
bool wgmma_built();                 // this build holds the sm_90a code
bool wgmma_device();                // built, and a compute capability 9.0 device
bool wgmma_on(WgmmaKernel kernel);  // wgmma_device(), and the kernel switched on
bool set_wgmma(WgmmaKernel kernel, bool enabled);
struct ScopedWgmma {  // set_wgmma for a scope, then back as it was
  WgmmaKernel kernel;
  bool before;
  ScopedWgmma(WgmmaKernel k, bool on) : kernel(k), before(set_wgmma(k, on)) {}
  ~ScopedWgmma() { set_wgmma(kernel, before); }
};
// The fp16 embedding's wgmma form (edge_conv_max_f16_fwd takes it where it serves: K = 16,
// G = F = 256, C <= 5, wgmma_on(kEmbedding)).
bool edge_conv_wgmma(const EdgeConvShape& s);
void edge_conv_max_wgmma_fwd(const float* x, const int32_t* nbr, const float* w1, const float* b1, const void* w2,
                             float* y, const EdgeConvShape& s, uint64_t* bad, Stream st);
// Its form with y in quarters, two accumulator sets (one quarter's max under the next one's
// products): off unless set or WAFFLE_EMBED_OVERLAP=1; returns the previous setting.
bool set_edge_conv_wgmma_overlap(bool on);
void edge_conv_max_f16_fwd(const float* x, const int32_t* nbr, const float* w1, const float* b1, const void* w2,
                           float* y, const EdgeConvShape& s, uint64_t* bad, Stream st);
// The TF32 embedding's wgmma form (edge_conv_max takes it for f32 w2 in TF32 mode where it
// serves: K = 16, G = F = 256, C <= 5, wgmma_on(kEmbeddingTf32)); w2 f32.
bool edge_conv_tf32_wgmma(const EdgeConvShape& s);
void edge_conv_max_tf32_wgmma_fwd(const float* x, const int32_t* nbr, const float* w1, const float* b1, const float* w2,
                                  float* y, const EdgeConvShape& s, uint64_t* bad, Stream st);
// grid, filtered: scratch of B * C * H * W floats each; idx must be in range (a plan's is).
void spatial_mix_fwd(const float* x, const int32_t* idx, const ScatterPlanView& plan, const float* weight,
                     const float* scale, const float* shift, const float* w1, const float* b1, const float* w2,
                     const float* b2, float* y, float* grid, float* filtered, const SpatialMixShape& s, Stream st);
// Whether channel_mlp_fwd takes the fused TF32 kernel for this shape on the current device
// (then it needs no hidden scratch).
bool channel_mlp_fused(const MlpShape& s);
// hidden: scratch of B * H * N floats; may be null when channel_mlp_fused(s).
void channel_mlp_fwd(const float* x, const float* w1, const float* b1, const float* w2, const float* b2, float* y,
                     float* hidden, const MlpShape& s, Stream st);
}  // namespace cuda

}  // namespace waffle::kernels
