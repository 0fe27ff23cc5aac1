// The gathered residual's rows in the wgmma channel-mix kernels (GatheredRows, kernels/fused_last.h;
// channel_mlp_last_wgmma.cu in fp16, channel_mlp_last_tf32_wgmma.cu in fp32): which row of the
// filtered grid each row of a tile takes, and a thread's share of one 128-byte box of them.
#pragma once
#include <cuda_runtime.h>

#include <cstdint>

namespace waffle::kernels::cuda {

template <class T>
struct GatherView {  // GatheredRows in a kernel: row p's grid row is (p / N) cells + idx[p]
  const T* grid = nullptr;
  const int32_t* idx = nullptr;
  int64_t M = 0, B = 1, N = 1, cells = 0;
};

#if defined(__CUDA_ARCH_FEAT_SM90_ALL)

// A warp takes rows 64 wg + warp + 4 k (k < 16) of the tile at row0; lane k < 16 returns row
// k's grid row (-1 past M), which load_box's shuffles hand on.
template <class T>
__device__ __forceinline__ long long row_cell(const GatherView<T>& g, int64_t row0, int wg, int warp, int lane) {
  long long cell = -1;
  if (lane < 16) {
    const int64_t p = row0 + wg * 64 + warp + 4 * lane;
    if (p < g.M) cell = (g.B == 1 ? 0 : p / g.N) * g.cells + g.idx[p];
  }
  return cell;
}

// Box b's 4 chunks of this thread (grid rows of kWidth elements, boxes of kBoxCols: 128 bytes):
// rows 64 wg + warp + 4 k, k = 4 i + lane / 8, the 16 bytes at column kBoxCols b + (lane % 8)
// 16-byte steps (8 lanes a row's 128 bytes of the box).
template <int kWidth, int kBoxCols, class T>
__device__ __forceinline__ void load_box(uint4 (&r)[4], const GatherView<T>& g, long long cells, int b, int lane) {
#pragma unroll
  for (int i = 0; i < 4; ++i) {
    const long long c = __shfl_sync(0xffffffffu, cells, 4 * i + (lane >> 3));
    r[i] = c >= 0 ? __ldg(reinterpret_cast<const uint4*>(g.grid + c * kWidth + b * kBoxCols) + (lane & 7))
                  : make_uint4(0, 0, 0, 0);
  }
}

#endif  // __CUDA_ARCH_FEAT_SM90_ALL

}  // namespace waffle::kernels::cuda
