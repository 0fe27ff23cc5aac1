// ops::spatial_mix_grid and channel_mlp's gathered residual: the inference trunk's layer with the
// spatial mix's gather made by the channel mix (model/network.cpp). The composition must give the
// values of spatial_mix then channel_mlp: bit for bit where both run the same kernels (the CPU;
// the fp16 wgmma kernel, whose tile loads round x + grid[cell] to fp16 exactly as the gather
// pass does), within fp32 rounding between CUDA and the float64 CPU reference.
#include <gtest/gtest.h>

#include <cmath>
#include <cstdio>
#include <cstring>
#include <string>

#include "engine/autograd.h"
#include "engine/ops.h"
#include "engine/precision.h"
#include "engine/random.h"
#include "kernels/device.h"
#include "kernels/fused.h"
#include "kernels/fused_last.h"
#include "tests/op_registry.h"
#include "tests/mix_kernel_settings.h"
#include "tests/test_util.h"

namespace waffle {
namespace {

constexpr auto kLast = ops::TokenLayout::ChannelsLast;

// A layer's operands: tokens [B, N, C], a random cell a point, the spatial mix's affine and taps,
// the channel mix's products (F = C, hidden H = C).
struct Layer {
  int64_t B, C, N, H, W;
  Tensor x, idx, weight, scale, shift, dw1, db1, dw2, db2, w1, b1, w2, b2;

  Layer(int64_t B_, int64_t C_, int64_t N_, int64_t H_, int64_t W_, uint64_t seed) : B(B_), C(C_), N(N_), H(H_), W(W_) {
    Generator g(seed);
    x = randn({B, N, C}, g);
    std::vector<int32_t> cells(B * N);
    for (auto& c : cells) c = static_cast<int32_t>(g.next_u64() % (H * W));
    idx = Tensor::from_vector(cells, {B, N});
    weight = rand_uniform({B, N}, 0.0, 1.0, g);
    scale = randn({C}, g), shift = randn({C}, g);
    dw1 = ops::scale(randn({C, 1, 3, 3}, g), 1.0 / 3), db1 = randn({C}, g);
    dw2 = ops::scale(randn({C, 1, 3, 3}, g), 1.0 / 3), db2 = randn({C}, g);
    w1 = ops::scale(randn({C, C}, g), 1 / std::sqrt(double(C))), b1 = ops::scale(randn({C}, g), 0.1);
    w2 = ops::scale(randn({C, C}, g), 1 / std::sqrt(double(C))), b2 = ops::scale(randn({C}, g), 0.1);
  }

  // The layer on `dev` with tokens and the channel mix's parameters in `tokens` (f16 on CUDA:
  // the fp16 trunk), the spatial mix's parameters f32 there (f64 with f64 tokens).
  Tensor run(Device dev, DType tokens, bool gathered) const {
    NoGradGuard ng;
    const DType params = tokens == DType::F16 ? DType::F32 : tokens;
    auto p = [&](const Tensor& t) { return t.to(params).to(dev); };
    auto q = [&](const Tensor& t) { return t.to(tokens).to(dev); };
    const Tensor xt = q(x);
    const ops::ScatterPlan plan = ops::scatter_plan(idx.to(dev), H * W);
    if (!gathered) {
      const Tensor s = ops::spatial_mix(xt, plan, p(weight), p(scale), p(shift), p(dw1), p(db1), p(dw2), p(db2), H, W, kLast);
      return ops::channel_mlp(s, q(w1), q(b1), q(w2), q(b2), kLast);
    }
    const ops::GatheredResidual g{
        ops::spatial_mix_grid(xt, plan, p(weight), p(scale), p(shift), p(dw1), p(db1), p(dw2), p(db2), H, W), plan};
    return ops::channel_mlp(xt, q(w1), q(b1), q(w2), q(b2), kLast, &g);
  }
};

// Equal element for element, bit for bit (NaN nowhere).
void expect_same_bits(const Tensor& a_in, const Tensor& b_in) {
  const Tensor a = a_in.to(DType::F64).to(Device::CPU), b = b_in.to(DType::F64).to(Device::CPU);
  ASSERT_EQ(a.shape(), b.shape());
  int64_t differ = 0;
  for (int64_t i = 0; i < a.numel(); ++i)
    if (std::memcmp(&a.data<double>()[i], &b.data<double>()[i], sizeof(double)) != 0 && differ++ < 3)
      ADD_FAILURE() << "element " << i << ": " << a.data<double>()[i] << " against " << b.data<double>()[i];
  EXPECT_EQ(differ, 0) << "elements that differ";
}

TEST(GatheredResidual, CpuIsTheSpatialMixThenTheChannelMix) {
  for (const auto& l : {Layer(2, 8, 301, 9, 11, 1), Layer(1, 5, 40, 3, 4, 2)}) {
    SCOPED_TRACE(::testing::Message() << "B " << l.B << " C " << l.C << " N " << l.N);
    expect_same_bits(l.run(Device::CPU, DType::F64, true), l.run(Device::CPU, DType::F64, false));
    expect_same_bits(l.run(Device::CPU, DType::F32, true), l.run(Device::CPU, DType::F32, false));
  }
}

TEST(GatheredResidual, ClearErrors) {
  NoGradGuard ng;
  const Layer l(1, 8, 50, 4, 5, 3);
  const ops::ScatterPlan plan = ops::scatter_plan(l.idx, l.H * l.W);
  const Tensor grid = ops::spatial_mix_grid(l.x, plan, l.weight, l.scale, l.shift, l.dw1, l.db1, l.dw2, l.db2, l.H, l.W);
  EXPECT_EQ(grid.shape(), (Shape{1, l.H * l.W, l.C}));
  auto message = [&](const ops::GatheredResidual& g) {
    try {
      ops::channel_mlp(l.x, l.w1, l.b1, l.w2, l.b2, kLast, &g);
    } catch (const Error& e) {
      return std::string(e.what());
    }
    return std::string("no error");
  };
  const ops::GatheredResidual narrow{grid.narrow(2, 0, 4).contiguous(), plan};
  EXPECT_NE(message(narrow).find("the gathered grid is"), std::string::npos) << message(narrow);
  const ops::GatheredResidual other_cells{grid, ops::scatter_plan(l.idx, l.H * l.W + 1)};
  EXPECT_NE(message(other_cells).find("plan must index"), std::string::npos) << message(other_cells);
  const ops::GatheredResidual ok{grid, plan};
  try {  // the products' shapes are checked before any kernel runs
    ops::channel_mlp(l.x, l.w1, l.b1.narrow(0, 0, 7).contiguous(), l.w2, l.b2, kLast, &ok);
    ADD_FAILURE() << "a 7-element b1 for 8 hidden channels was taken";
  } catch (const Error& e) {
    EXPECT_NE(std::string(e.what()).find("'b1'"), std::string::npos) << e.what();
  }
  EXPECT_THROW(ops::channel_mlp(l.x.transpose(1, 2).contiguous(), l.w1, l.b1, l.w2, l.b2,
                                ops::TokenLayout::ChannelsFirst, &ok),
               Error);
  EnableGradGuard on;
  Tensor x = l.x.clone();
  x.set_requires_grad(true);
  EXPECT_THROW(ops::channel_mlp(x, l.w1, l.b1, l.w2, l.b2, kLast, &ok), Error);
  EXPECT_THROW(ops::spatial_mix_grid(x, plan, l.weight, l.scale, l.shift, l.dw1, l.db1, l.dw2, l.db2, l.H, l.W), Error);
}

// CUDA in strict fp32 (the gather pass, then the channel mix) against the float64 CPU layer.
TEST(GatheredResidual, CudaF32WithinFp32RoundingOfTheCpu) {
  if (!test::have_cuda()) GTEST_SKIP() << "no CUDA device";
  for (const auto& l : {Layer(2, 16, 333, 17, 23, 4), Layer(1, 256, 4000, 64, 64, 5)}) {
    SCOPED_TRACE(::testing::Message() << "B " << l.B << " C " << l.C << " N " << l.N);
    const Tensor ref = l.run(Device::CPU, DType::F64, false);
    const double rel = test::rel_l2(l.run(Device::CUDA, DType::F32, true).to(Device::CPU).to(DType::F64), ref);
    EXPECT_LE(rel, 1e-5);
    std::printf("  gathered residual, CUDA f32 B %lld C %lld N %lld: relative L2 %.3g against float64\n",
                (long long)l.B, (long long)l.C, (long long)l.N, rel);
  }
}

#ifdef WAFFLE_WITH_CUDA
// The fp16 wgmma kernel with the gather in its tile loads against the gather pass then the same
// kernel: the same bits, in the kernel's forms (staggered or not; staggered with balanced
// tiles), at the model's shape (58,568 points, 458 tiles), a batch of two with a part tile (the
// batch's cell offsets), one point, and two tiles a block on a 132-SM card (the boxes loaded
// ahead for the next tile).
TEST(GatheredResidual, Fp16WgmmaKernelIsTheGatherPassBitForBit) {
  if (!test::have_cuda()) GTEST_SKIP() << "no CUDA device";
  if (!test::wgmma_expected()) GTEST_SKIP() << "not a compute capability 9.0 device with sm_90a code in the build";
  const kernels::cuda::ScopedWgmma on(kernels::cuda::WgmmaKernel::kChannelMix, true);
  const test::Fp16MixSettings restore;
  for (const auto& l : {Layer(1, 256, 58568, 250, 250, 6), Layer(2, 256, 333, 17, 23, 7), Layer(1, 256, 1, 3, 3, 8),
                        Layer(1, 256, 128 * 132 * 2, 64, 64, 11)}) {
    const Tensor ref = l.run(Device::CPU, DType::F64, false);
    kernels::cuda::set_channel_mlp_wgmma_gather(false);
    const Tensor passes = l.run(Device::CUDA, DType::F16, true);
    expect_same_bits(passes, l.run(Device::CUDA, DType::F16, false));
    kernels::cuda::set_channel_mlp_wgmma_gather(true);
    for (const int form : {0, 1, 2}) {  // staggered, not, staggered with balanced tiles
      const bool stagger = form != 1, balanced = form == 2;
      SCOPED_TRACE(::testing::Message() << "B " << l.B << " N " << l.N << (stagger ? ", staggered" : "")
                                        << (balanced ? ", balanced tiles" : ""));
      kernels::cuda::set_channel_mlp_wgmma_stagger(stagger);
      kernels::cuda::set_channel_mlp_wgmma_balanced(balanced);
      const Tensor fused = l.run(Device::CUDA, DType::F16, true);
      expect_same_bits(fused, passes);
      const double rel = test::rel_l2(fused.to(DType::F32).to(Device::CPU).to(DType::F64), ref);
      EXPECT_LE(rel, 4.0 / 2048);  // the fp16 trunk's bound (tests/test_fp16_trunk.cpp)
      std::printf("  gathered residual, fp16 wgmma%s%s, B %lld N %lld: relative L2 %.3g against float64\n",
                  stagger ? " (staggered)" : "", balanced ? " (balanced)" : "", (long long)l.B, (long long)l.N, rel);
    }
    kernels::cuda::set_channel_mlp_wgmma_balanced(false);
  }
  // The kernel takes the rows (the checks above would pass on the gather pass alone).
  // (TF32's kernel: GatheredResidual.Tf32WgmmaKernelIsTheGatherPassBitForBit.)
  NoGradGuard ng;
  kernels::cuda::set_channel_mlp_wgmma_gather(true);
  const Layer l(1, 256, 1000, 8, 8, 9);
  auto half = [](const Tensor& t) { return t.to(Device::CUDA).to(DType::F16); };
  const Tensor x = half(l.x), w1 = half(l.w1), b1 = half(l.b1), w2 = half(l.w2), b2 = half(l.b2);
  Generator g(10);
  const Tensor grid = half(randn({1, 64, 256}, g)), idx = l.idx.to(Device::CUDA);
  Tensor y = Tensor::empty({1, 1000, 256}, DType::F16, Device::CUDA);
  kernels::MlpShape s;
  s.B = 1, s.N = 1000, s.F = s.H = 256;
  const kernels::cuda::GatheredRows rows{grid.data_ptr(), idx.data<int32_t>(), 64};
  EXPECT_TRUE(kernels::cuda::channel_mlp_last_f16_wgmma_fwd(x.data_ptr(), w1.data_ptr(), b1.data_ptr(), w2.data_ptr(),
                                                            b2.data_ptr(), y.data_ptr(), s,
                                                            kernels::cuda::current_stream(), &rows));
}

// The TF32 wgmma kernel with the gather in its tile loads against the spatial mix's gather pass
// then the same kernel with its tiles in turn: the same bits (fp32 sums of x and the grid row
// either way), with either reload and with balanced tiles, at the model's shape, a batch of two
// and one point.
TEST(GatheredResidual, Tf32WgmmaKernelIsTheGatherPassBitForBit) {
  if (!test::have_cuda()) GTEST_SKIP() << "no CUDA device";
  if (!test::wgmma_expected()) GTEST_SKIP() << "not a compute capability 9.0 device with sm_90a code in the build";
  const kernels::cuda::ScopedWgmma on(kernels::cuda::WgmmaKernel::kChannelMixTf32, true);
  MatmulPrecisionGuard pg(MatmulPrecision::TF32);
  const test::Tf32MixSettings restore;
  for (const auto& l : {Layer(1, 256, 58568, 250, 250, 12), Layer(2, 256, 333, 17, 23, 13), Layer(1, 256, 1, 3, 3, 14)}) {
    const Tensor ref = l.run(Device::CPU, DType::F64, false);
    kernels::cuda::set_channel_mlp_tf32_wgmma_balanced(false);
    const Tensor in_turn = l.run(Device::CUDA, DType::F32, false);  // the gather pass, then tiles in turn
    for (const bool split : {true, false}) {
      for (const bool balanced : {false, true}) {  // (balanced tiles: each row's bits as the tiles' in turn)
        SCOPED_TRACE(::testing::Message() << "B " << l.B << " N " << l.N << (split ? ", split reload" : "")
                                          << (balanced ? ", balanced tiles" : ""));
        kernels::cuda::set_channel_mlp_tf32_wgmma_split(split);
        kernels::cuda::set_channel_mlp_tf32_wgmma_balanced(balanced);
        const Tensor fused = l.run(Device::CUDA, DType::F32, true);
        expect_same_bits(fused, in_turn);
        const double rel = test::rel_l2(fused.to(Device::CPU).to(DType::F64), ref);
        EXPECT_LE(rel, 4.0 / 2048);  // the TF32 bound's relative L2 (tests/test_channel_mlp_tf32.cpp)
        std::printf("  gathered residual, TF32 wgmma%s%s, B %lld N %lld: relative L2 %.3g against float64\n",
                    split ? " (split reload)" : "", balanced ? " (balanced)" : "", (long long)l.B, (long long)l.N,
                    rel);
      }
    }
  }
}
#endif

}  // namespace
}  // namespace waffle
