// The fp16 storage mode of the CUDA channels-last trunk (Precision::FP16): channel_mlp and
// spatial_mix on f16 tokens against float64 CPU references computed from the same f16-rounded
// inputs, so only the kernels' own roundings count. fp16 has unit roundoff u = 2^-11.
// channel_mlp, y = x + w2 h + b2, h = relu(w1 x + b1): the products are exact on fp16 operands
// with fp32 sums; h is rounded to fp16 (|dh| <= u |h|, reaching y through |w2|) and y is rounded
// (u |y|); fp32 sums over <= 256 terms add <= 2^-15 of the same absolute sums. Bound, with a
// factor 2 for second-order terms and the fp32 epilogue:
//   |y - ref| <= 2u (|w2| h + |y_ref|) + 2^-14 (|w2| (|w1| |x|) + |w2| h + |b2|).
// spatial_mix rounds four times (grid, hidden, filtered, y), each <= u relative to its value,
// and the depth-wise sums mix them with the taps' signs: the relative L2 error is of order u,
// and must stay below 4u; the elementwise check is max |error| <= 8u max |y|.
// edge_conv_max with an f16 w2 (the fp16 embedding): per column, h = relu(b1 + w1 (x[m] - x[n]))
// in fp32 (error e32 <= 8 * 2^-24 (|b1| + |w1| (|x[m]| + |x[n]|)), the ReLU 1-Lipschitz), rounded
// once to fp16 (u |h|), then w2 h with fp32 sums over F terms (gamma = F 2^-24 of |w2| |h|); the
// max over k moves no error beyond the largest column's:
//   |y - ref| <= max_k sum_f |w2| ((u + 2 gamma) |h| + 2 e32).
#include <gtest/gtest.h>

#include <array>
#include <cmath>
#include <cstdio>
#include <string>

#include "engine/autograd.h"
#include "engine/ops.h"
#include "engine/random.h"
#include "kernels/device.h"
#include "kernels/fused.h"
#include "kernels/fused_last.h"
#include "tests/op_registry.h"
#include "tests/mix_kernel_settings.h"
#include "tests/test_util.h"

namespace waffle {
namespace {

constexpr double kU = 1.0 / 2048;  // fp16 unit roundoff, 2^-11
constexpr auto kLast = ops::TokenLayout::ChannelsLast;

// t rounded to f16 and back (a CPU f32 tensor whose values f16 holds exactly).
Tensor f16_rounded(const Tensor& t) { return t.to(DType::F16).to(DType::F32); }

void check_channel_mlp(int64_t B, int64_t F, int64_t H, int64_t N, uint64_t seed) {
  SCOPED_TRACE(::testing::Message() << "B " << B << " F " << F << " H " << H << " N " << N);
  NoGradGuard ng;
  Generator g(seed);
  Tensor x = f16_rounded(randn({B, N, F}, g)), w1 = f16_rounded(ops::scale(randn({H, F}, g), 1 / std::sqrt(double(F)))),
         b1 = f16_rounded(ops::scale(randn({H}, g), 0.1)),
         w2 = f16_rounded(ops::scale(randn({F, H}, g), 1 / std::sqrt(double(H)))),
         b2 = f16_rounded(ops::scale(randn({F}, g), 0.1));
  auto half = [](const Tensor& t) { return t.to(Device::CUDA).to(DType::F16); };
  Tensor got = ops::channel_mlp(half(x), half(w1), half(b1), half(w2), half(b2), kLast)
                   .to(DType::F32).to(Device::CPU).to(DType::F64);
  Tensor x64 = x.to(DType::F64), w164 = w1.to(DType::F64), b164 = b1.to(DType::F64), w264 = w2.to(DType::F64),
         b264 = b2.to(DType::F64);
  Tensor ref = ops::channel_mlp(x64, w164, b164, w264, b264, kLast);
  // The absolute sums, channels-first through conv1x1 and back: [B, N, F].
  Tensor xf = test::abs_f64(x64).transpose(1, 2).contiguous();
  Tensor h = ops::relu(ops::conv1x1(x64.transpose(1, 2).contiguous(), w164, b164));
  Tensor s2 = ops::conv1x1(h, test::abs_f64(w264)).transpose(1, 2).contiguous();
  Tensor s12 = ops::conv1x1(ops::conv1x1(xf, test::abs_f64(w164)), test::abs_f64(w264)).transpose(1, 2).contiguous();
  const double *y = got.data<double>(), *r = ref.data<double>(), *a2 = s2.data<double>(), *a12 = s12.data<double>(),
               *bias = b264.data<double>();
  int64_t bad = 0;
  double worst = 0;
  for (int64_t i = 0; i < got.numel(); ++i) {
    const double bound = 2 * kU * (a2[i] + std::fabs(r[i])) + std::ldexp(1.0, -14) * (a12[i] + a2[i] + std::fabs(bias[i % F]));
    const double err = std::fabs(y[i] - r[i]);
    worst = std::max(worst, err / bound);
    if (!(err <= bound) && bad++ < 5)
      ADD_FAILURE() << "y[" << i << "] = " << y[i] << ", float64 " << r[i] << ", error " << err << " > bound " << bound;
  }
  EXPECT_EQ(bad, 0) << "elements outside the fp16 bound";
  const double rel = test::rel_l2(got, ref);
  EXPECT_LE(rel, 4 * kU);
  std::printf("  channel_mlp fp16 B %lld F %lld H %lld N %lld: worst error / bound %.3g, relative L2 %.3g\n",
              (long long)B, (long long)F, (long long)H, (long long)N, worst, rel);
}

// Whether the one-kernel wgmma form serves F = H = 256 here (then check_channel_mlp at that
// width tests it; switched off, the two cuBLASLt products).
bool wgmma_serves() {
#ifdef WAFFLE_WITH_CUDA
  kernels::MlpShape s;
  s.F = s.H = 256;
  return kernels::cuda::channel_mlp_last_f16_wgmma(s);
#else
  return false;
#endif
}

TEST(Fp16Trunk, ChannelMlpWithinTheFp16Bound) {
  if (!test::have_cuda()) GTEST_SKIP() << "no CUDA device";
#ifdef WAFFLE_WITH_CUDA
  const kernels::cuda::ScopedWgmma on(kernels::cuda::WgmmaKernel::kChannelMix, true);
#endif
  std::printf("  (F = H = 256 through %s)\n", wgmma_serves() ? "the wgmma kernel" : "the cuBLASLt products");
  check_channel_mlp(2, 48, 48, 333, 1);  // C not a multiple of the kernels' tiles, B > 1
  check_channel_mlp(1, 256, 256, 58568, 2);  // the model's shape: 458 tiles of 128 points over the SMs
  check_channel_mlp(2, 256, 256, 333, 3);  // a batch of two, the last tile part empty
  check_channel_mlp(1, 256, 256, 1, 4);  // one point
}

#ifdef WAFFLE_WITH_CUDA
// The model's shapes through the cuBLASLt products with the wgmma kernel switched off, so that
// both forms stay tested on Hopper (each against the float64 bound).
TEST(Fp16Trunk, ChannelMlpProductsAndWgmmaKernel) {
  if (!test::have_cuda()) GTEST_SKIP() << "no CUDA device";
  const kernels::cuda::ScopedWgmma off(kernels::cuda::WgmmaKernel::kChannelMix, false);
  EXPECT_FALSE(wgmma_serves());
  check_channel_mlp(1, 256, 256, 58568, 2);
  check_channel_mlp(2, 256, 256, 333, 3);
}

// On Hopper, a build with sm_90a code must take the wgmma kernel at the model's shape (else
// the speed figures would be the products'); it is deterministic, and misaligned tokens go to
// the products instead (the kernel's copies need 16-byte rows).
TEST(Fp16Trunk, ChannelMlpWgmmaServesOnHopper) {
  if (!test::have_cuda()) GTEST_SKIP() << "no CUDA device";
  const std::string dev = kernels::cuda::device_description();
  if (!test::wgmma_expected()) GTEST_SKIP() << "not a compute capability 9.0 device with sm_90a code in the build: " << dev;
  const kernels::cuda::ScopedWgmma on(kernels::cuda::WgmmaKernel::kChannelMix, true);
  ASSERT_TRUE(wgmma_serves()) << "the wgmma channel mix does not serve F = H = 256 on " << dev;
  NoGradGuard ng;
  Generator g(9);
  auto half = [](const Tensor& t) { return t.to(Device::CUDA).to(DType::F16); };
  Tensor x = half(randn({1, 4097, 256}, g)), w1 = half(ops::scale(randn({256, 256}, g), 1.0 / 16)),
         b1 = half(randn({256}, g)), w2 = half(ops::scale(randn({256, 256}, g), 1.0 / 16)), b2 = half(randn({256}, g));
  const Tensor a = ops::channel_mlp(x, w1, b1, w2, b2, kLast), b = ops::channel_mlp(x, w1, b1, w2, b2, kLast);
  EXPECT_TRUE(test::bitwise_equal(a.to(DType::F32).to(Device::CPU), b.to(DType::F32).to(Device::CPU)));
  // Tokens starting 4 halves (8 bytes) into an allocation are not 16-byte aligned.
  Tensor flat = half(randn({1, 4097 * 256 + 4}, g));
  Tensor off = flat.narrow(1, 4, 4096 * 256).reshape({1, 4096, 256});
  kernels::MlpShape s;
  s.F = s.H = 256, s.N = 4096;
  EXPECT_FALSE(kernels::cuda::channel_mlp_last_f16_wgmma_fwd(off.data_ptr(), w1.data_ptr(), b1.data_ptr(),
                                                             w2.data_ptr(), b2.data_ptr(), flat.data_ptr(), s,
                                                             kernels::cuda::current_stream()))
      << "the kernel took operands that are not 16-byte aligned";
  // The op then runs the products (with their own hidden scratch): the same values as the kernel
  // on an aligned copy, within twice the fp16 bound's order.
  const Tensor from_products = ops::channel_mlp(off, w1, b1, w2, b2, kLast).to(DType::F32).to(Device::CPU);
  const Tensor from_kernel =
      ops::channel_mlp(off.contiguous().clone(), w1, b1, w2, b2, kLast).to(DType::F32).to(Device::CPU);
  EXPECT_LE(test::rel_l2(from_products.to(DType::F64), from_kernel.to(DType::F64)), 8 * kU);
}

// One form of the wgmma kernel (staggered or not) in clusters of 1 and 2 (each block loads its
// part of every weight slice for the cluster): within the bound at the model's shape, with
// tiles left over for part of the last round (458 tiles), at a part tile in a batch of two, at
// one point (one tile, the cluster's other block on an empty tile), at two tiles a block
// on a 132-SM card (the x buffers change hands between rounds), and at six rounds and a part
// (each x buffer's barrier past its second reuse, the first tile's on barriers of its own).
void check_wgmma_form(bool stagger, uint64_t seed) {
  const kernels::cuda::ScopedWgmma on(kernels::cuda::WgmmaKernel::kChannelMix, true);
  const test::Fp16MixSettings restore;
  kernels::cuda::set_channel_mlp_wgmma_stagger(stagger);
  for (const int blocks : {1, 2}) {
    SCOPED_TRACE(std::string(stagger ? "staggered, " : "") + "clusters of " + std::to_string(blocks));
    std::printf("  %sclusters of %d blocks\n", stagger ? "staggered, " : "", blocks);
    kernels::cuda::set_channel_mlp_wgmma_cluster(blocks);
    check_channel_mlp(1, 256, 256, 58568, seed);
    check_channel_mlp(2, 256, 256, 333, seed + 1);
    check_channel_mlp(1, 256, 256, 1, seed + 2);
    check_channel_mlp(1, 256, 256, 128 * 132 * 2, seed + 3);
    check_channel_mlp(1, 256, 256, 128 * 132 * 6 + 77, seed + 4);
  }
}

TEST(Fp16Trunk, ChannelMlpWgmmaClusters) {
  if (!test::have_cuda()) GTEST_SKIP() << "no CUDA device";
  if (!test::wgmma_expected()) GTEST_SKIP() << "not a compute capability 9.0 device with sm_90a code in the build";
  check_wgmma_form(false, 2);
}

// The staggered form: the second warpgroup two slices behind, each storing its own rows.
TEST(Fp16Trunk, ChannelMlpWgmmaStaggered) {
  if (!test::have_cuda()) GTEST_SKIP() << "no CUDA device";
  if (!test::wgmma_expected()) GTEST_SKIP() << "not a compute capability 9.0 device with sm_90a code in the build";
  check_wgmma_form(true, 10);
}

// A setting of the fp16 wgmma kernel that keeps every row's bits, under each value of another,
// in the staggered form (test::expect_setting_keeps_the_bits's shapes).
void expect_fp16_setting_keeps_the_bits(bool (*changed)(bool), bool (*under)(bool), const char* what,
                                        uint64_t seed) {
  const kernels::cuda::ScopedWgmma on(kernels::cuda::WgmmaKernel::kChannelMix, true);
  const test::Fp16MixSettings restore;
  NoGradGuard ng;
  Generator g(seed);
  auto half = [](const Tensor& t) { return t.to(Device::CUDA).to(DType::F16); };
  const Tensor w1 = half(ops::scale(randn({256, 256}, g), 1.0 / 16)), b1 = half(randn({256}, g)),
               w2 = half(ops::scale(randn({256, 256}, g), 1.0 / 16)), b2 = half(randn({256}, g));
  test::expect_setting_keeps_the_bits(
      changed, under, what, [&](int64_t B, int64_t N) { return half(randn({B, N, 256}, g)); },
      [&](const Tensor& x) { return ops::channel_mlp(x, w1, b1, w2, b2, kLast); });
}

// Balanced tiles in the staggered form (each block a run of 64-row halves, its second
// warpgroup idle where the count is odd) compute each row as the tiles in turn do.
TEST(Fp16Trunk, ChannelMlpWgmmaBalancedTilesAreTheTilesInTurnBitForBit) {
  if (!test::have_cuda()) GTEST_SKIP() << "no CUDA device";
  if (!test::wgmma_expected()) GTEST_SKIP() << "not a compute capability 9.0 device with sm_90a code in the build";
  expect_fp16_setting_keeps_the_bits(kernels::cuda::set_channel_mlp_wgmma_balanced,
                                     kernels::cuda::set_channel_mlp_first_tile_by_box, "balanced tiles", 23);
}

// The first tile box by box (its first products waiting for one box, not the whole tile)
// loads the same tile: the same bits, balanced or tiles in turn.
TEST(Fp16Trunk, ChannelMlpWgmmaFirstTileByBoxIsTheWholeTileBitForBit) {
  if (!test::have_cuda()) GTEST_SKIP() << "no CUDA device";
  if (!test::wgmma_expected()) GTEST_SKIP() << "not a compute capability 9.0 device with sm_90a code in the build";
  expect_fp16_setting_keeps_the_bits(kernels::cuda::set_channel_mlp_first_tile_by_box,
                                     kernels::cuda::set_channel_mlp_wgmma_balanced, "the first tile box by box", 29);
}
#endif

void check_spatial_mix(int64_t B, int64_t C, int64_t N, int64_t H, int64_t W, uint64_t seed) {
  SCOPED_TRACE(::testing::Message() << "B " << B << " C " << C << " N " << N << " grid " << H << " x " << W);
  NoGradGuard ng;
  Generator g(seed);
  Tensor x = f16_rounded(randn({B, N, C}, g));
  std::vector<int32_t> cells(B * N);
  for (auto& c : cells) c = static_cast<int32_t>(g.next_u64() % (H * W));
  Tensor idx = Tensor::from_vector(cells, {B, N});
  Tensor weight = rand_uniform({B, N}, 0.0, 1.0, g), scale = randn({C}, g), shift = randn({C}, g);
  Tensor w1 = ops::scale(randn({C, 1, 3, 3}, g), 1.0 / 3), b1 = randn({C}, g);
  Tensor w2 = ops::scale(randn({C, 1, 3, 3}, g), 1.0 / 3), b2 = randn({C}, g);
  auto cu = [](const Tensor& t) { return t.to(Device::CUDA); };
  Tensor got = ops::spatial_mix(cu(x).to(DType::F16), ops::scatter_plan(cu(idx), H * W), cu(weight), cu(scale),
                                cu(shift), cu(w1), cu(b1), cu(w2), cu(b2), H, W, kLast)
                   .to(DType::F32).to(Device::CPU).to(DType::F64);
  auto f64 = [](const Tensor& t) { return t.to(DType::F64); };
  Tensor ref = ops::spatial_mix(f64(x), ops::scatter_plan(idx, H * W), f64(weight), f64(scale), f64(shift), f64(w1),
                                f64(b1), f64(w2), f64(b2), H, W, kLast);
  double worst = 0, peak = 0;
  for (int64_t i = 0; i < got.numel(); ++i) {
    worst = std::max(worst, std::fabs(got.data<double>()[i] - ref.data<double>()[i]));
    peak = std::max(peak, std::fabs(ref.data<double>()[i]));
  }
  const double rel = test::rel_l2(got, ref);
  EXPECT_LE(rel, 4 * kU);
  EXPECT_LE(worst, 8 * kU * peak);
  std::printf("  spatial_mix fp16 B %lld C %lld N %lld grid %lld x %lld: relative L2 %.3g, max error %.3g of max |y| %.3g\n",
              (long long)B, (long long)C, (long long)N, (long long)H, (long long)W, rel, worst, peak);
}

TEST(Fp16Trunk, SpatialMixWithinTheFp16Bound) {
  if (!test::have_cuda()) GTEST_SKIP() << "no CUDA device";
#ifdef WAFFLE_WITH_CUDA
  struct FloatTaps {  // the pair's fp32 arithmetic (its half2 form: the test below)
    bool before = kernels::cuda::set_spatial_mix_pair_half_math(false);
    ~FloatTaps() { kernels::cuda::set_spatial_mix_pair_half_math(before); }
  } float_taps;
#endif
  check_spatial_mix(2, 12, 900, 17, 23, 3);       // the 8-half vectors
  check_spatial_mix(1, 5, 300, 9, 11, 4);         // C = 5: the scalar path
  check_spatial_mix(1, 256, 20000, 3, 40, 6);     // ~170 points a cell, as the scans' crowded cells
  check_spatial_mix(1, 256, 58568, 250, 250, 5);  // the XY plane's real shape
}

#ifdef WAFFLE_WITH_CUDA
// The convolution pair in half2 arithmetic (on by default): within the same fp16 bounds.
TEST(Fp16Trunk, SpatialMixHalfMathPairWithinTheFp16Bound) {
  if (!test::have_cuda()) GTEST_SKIP() << "no CUDA device";
  struct HalfMath {
    bool before = kernels::cuda::set_spatial_mix_pair_half_math(true);
    ~HalfMath() { kernels::cuda::set_spatial_mix_pair_half_math(before); }
  } half_math;
  std::printf("  (the pair in half2 arithmetic)\n");
  check_spatial_mix(2, 12, 900, 17, 23, 3);
  check_spatial_mix(1, 256, 20000, 3, 40, 6);
  check_spatial_mix(1, 256, 58568, 250, 250, 5);
}
#endif

// Whether the fp16 kernel takes these shapes here (else the op widens w2: a test would then
// pass on the f32 products, so the fp16 tests assert it).
bool edge_f16_kernel(int64_t B, int64_t C, int64_t N, int64_t K, int64_t F, int64_t G) {
#ifdef WAFFLE_WITH_CUDA
  kernels::EdgeConvShape s;
  s.B = B, s.C = C, s.N = N, s.K = K, s.F = F, s.G = G;
  return kernels::cuda::edge_conv_f16_supported(s);
#else
  (void)B, (void)C, (void)N, (void)K, (void)F, (void)G;
  return false;
#endif
}

// scaled: features of different scales (channel 0 x 1e4 with its weights x 1e-4, as a folded
// input norm evens out; channel 2 x 1e-3) and tiny weights (hidden rows 0-7 x 1e-6).
void check_edge_conv(int64_t B, int64_t C, int64_t F, int64_t N, uint64_t seed, bool scaled = false) {
  SCOPED_TRACE(::testing::Message() << "B " << B << " C " << C << " F " << F << " N " << N
                                    << (scaled ? ", scaled" : ""));
  NoGradGuard ng;
  Generator g(seed);
  constexpr int64_t K = 16, G = 256;
  ASSERT_TRUE(edge_f16_kernel(B, C, N, K, F, G)) << "the fp16 kernel must take the model's shapes";
  Tensor x = randn({B, C, N}, g), w1 = ops::scale(randn({F, C}, g), 0.5), b1 = ops::scale(randn({F}, g), 0.1);
  if (scaled) {
    ASSERT_GE(C, 3);
    std::vector<double> xs(C, 1.0), ws(C, 1.0), rows(F, 1.0);
    xs[0] = 1e4, ws[0] = 1e-4, xs[2] = 1e-3;
    for (int64_t f = 0; f < 8; ++f) rows[f] = 1e-6;
    auto xv = x.to_vector<float>(), wv = w1.to_vector<float>();
    for (int64_t i = 0; i < B * C * N; ++i) xv[i] = static_cast<float>(xv[i] * xs[(i / N) % C]);
    for (int64_t i = 0; i < F * C; ++i) wv[i] = static_cast<float>(wv[i] * ws[i % C] * rows[i / C]);
    x = Tensor::from_vector(xv, {B, C, N});
    w1 = Tensor::from_vector(wv, {F, C});
  }
  Tensor w2 = f16_rounded(ops::scale(randn({G, F}, g), 1 / std::sqrt(double(F))));
  std::vector<int32_t> nbr(B * N * K);
  for (auto& m : nbr) m = static_cast<int32_t>(g.next_u64() % N);
  Tensor idx = Tensor::from_vector(nbr, {B, N * K});
  auto cu = [](const Tensor& t) { return t.to(Device::CUDA); };
  Tensor got = ops::edge_conv_max(cu(x), cu(idx), cu(w1), cu(b1), cu(w2).to(DType::F16)).to(Device::CPU).to(DType::F64);
  auto f64 = [](const Tensor& t) { return t.to(DType::F64); };
  Tensor ref = ops::edge_conv_max(f64(x), idx, f64(w1), f64(b1), f64(w2));
  // The bound, from the hidden layer in float64: sum_f |w2[o, f]| ((u + 2 gamma) |h| + 2 e32 + 2^-25)
  // per column (2^-25: the absolute rounding of an h below fp16's normal range).
  const auto xv = f64(x).to_vector<double>(), w1v = f64(w1).to_vector<double>(), b1v = f64(b1).to_vector<double>(),
             w2v = f64(w2).to_vector<double>();
  const double gamma = F * std::ldexp(1.0, -24), e_unit = 8 * std::ldexp(1.0, -24), sub = std::ldexp(1.0, -25);
  std::vector<double> bound(B * G * N, 0.0), h(F), e(F);
  for (int64_t b = 0; b < B; ++b)
    for (int64_t n = 0; n < N; ++n)
      for (int64_t k = 0; k < K; ++k) {
        const int64_t m = nbr[(b * N + n) * K + k];
        const double* xb = xv.data() + b * C * N;
        for (int64_t f = 0; f < F; ++f) {
          double z = b1v[f], mag = std::fabs(b1v[f]);
          for (int64_t c = 0; c < C; ++c) {
            z += w1v[f * C + c] * (xb[c * N + m] - xb[c * N + n]);
            mag += std::fabs(w1v[f * C + c]) * (std::fabs(xb[c * N + m]) + std::fabs(xb[c * N + n]));
          }
          h[f] = std::max(z, 0.0);
          e[f] = e_unit * mag;
        }
        for (int64_t o = 0; o < G; ++o) {
          double acc = 0;
          for (int64_t f = 0; f < F; ++f)
            acc += std::fabs(w2v[o * F + f]) * ((kU + 2 * gamma) * h[f] + 2 * e[f] + sub);
          double& bo = bound[(b * G + o) * N + n];
          bo = std::max(bo, acc);
        }
      }
  // And not the f32 products: fp16's rounding of h shows (about 1e-4 relative; f32 is near 1e-7).
  Tensor full = ops::edge_conv_max(cu(x), cu(idx), cu(w1), cu(b1), cu(w2)).to(Device::CPU).to(DType::F64);
  EXPECT_GT(test::rel_l2(got, full), 1e-5) << "the fp16 kernel's result equals the f32 products'";
  const double *y = got.data<double>(), *r = ref.data<double>();
  int64_t bad = 0;
  double worst = 0;
  for (int64_t i = 0; i < B * G * N; ++i) {
    const double err = std::fabs(y[i] - r[i]);
    worst = std::max(worst, err / bound[i]);
    if (!(err <= bound[i]) && ++bad <= 5)
      ADD_FAILURE() << "y[" << i << "] = " << y[i] << ", float64 " << r[i] << ", error " << err << " > bound " << bound[i];
  }
  EXPECT_EQ(bad, 0) << "elements outside the fp16 bound";
  std::printf("  edge_conv_max fp16 B %lld C %lld F %lld N %lld: worst error / bound %.3g, relative L2 %.3g\n",
              (long long)B, (long long)C, (long long)F, (long long)N, worst, test::rel_l2(got, ref));
}

TEST(Fp16Trunk, EdgeConvWithinTheFp16Bound) {
  if (!test::have_cuda()) GTEST_SKIP() << "no CUDA device";
  check_edge_conv(1, 5, 256, 1001, 7);  // the model's channels; not a whole number of 4-point tiles
  check_edge_conv(2, 8, 64, 999, 8);    // a batch of two, C = 8, F = 64: the max scratch outgrows the hidden layer
  check_edge_conv(1, 3, 80, 3000, 9);
}

TEST(Fp16Trunk, EdgeConvF16OutsideItsShapesIsTheF32Product) {
  if (!test::have_cuda()) GTEST_SKIP() << "no CUDA device";
  NoGradGuard ng;
  Generator g(9);
  const int64_t N = 300, K = 7;  // K != 16: no fp16 kernel; w2 widened, the f32 products run
  Tensor x = randn({1, 5, N}, g).to(Device::CUDA), w1 = randn({32, 5}, g).to(Device::CUDA),
         b1 = randn({32}, g).to(Device::CUDA), w2 = f16_rounded(randn({24, 32}, g)).to(Device::CUDA);
  std::vector<int32_t> nbr(N * K);
  for (auto& m : nbr) m = static_cast<int32_t>(g.next_u64() % N);
  Tensor idx = Tensor::from_vector(nbr, {1, N * K}, Device::CUDA);
  const auto half = ops::edge_conv_max(x, idx, w1, b1, w2.to(DType::F16)).to_vector<float>();
  const auto full = ops::edge_conv_max(x, idx, w1, b1, w2).to_vector<float>();
  EXPECT_EQ(half, full);
}

#ifdef WAFFLE_WITH_CUDA
// At F = 256 on Hopper the wgmma form serves (edge_conv_wgmma.cu); switched off, the wmma
// kernel. Both within the bound; the wgmma form deterministic and served at the model's shape.
TEST(Fp16Trunk, EdgeConvWgmmaAndWmmaKernels) {
  if (!test::have_cuda()) GTEST_SKIP() << "no CUDA device";
  const kernels::cuda::ScopedWgmma on(kernels::cuda::WgmmaKernel::kEmbedding, true);
  kernels::EdgeConvShape model;
  model.C = 5, model.K = 16, model.F = model.G = 256, model.N = 58568;
  if (test::wgmma_expected()) {
    EXPECT_TRUE(kernels::cuda::edge_conv_wgmma(model))
        << "the wgmma embedding does not serve the model on " << kernels::cuda::device_description();
  }
  std::printf("  (F = 256 through %s)\n",
              kernels::cuda::edge_conv_wgmma(model) ? "the wgmma kernel" : "the wmma kernel");
  check_edge_conv(2, 5, 256, 515, 11);        // a batch of two, a part tile
  check_edge_conv(1, 5, 256, 700, 13, true);  // the split hidden products at other scales
  check_edge_conv(1, 3, 256, 300, 14);        // C < 5: the empty slots
  {  // its form with y in quarters (two accumulator sets), off by default
    struct Quarters {
      bool before = kernels::cuda::set_edge_conv_wgmma_overlap(true);
      ~Quarters() { kernels::cuda::set_edge_conv_wgmma_overlap(before); }
    } quarters;
    std::printf("  (the wgmma kernel's quarters form)\n");
    check_edge_conv(2, 5, 256, 515, 11);
    check_edge_conv(1, 5, 256, 700, 13, true);
  }
  {
    const kernels::cuda::ScopedWgmma off(kernels::cuda::WgmmaKernel::kEmbedding, false);
    EXPECT_FALSE(kernels::cuda::edge_conv_wgmma(model));
    check_edge_conv(2, 5, 256, 515, 11);
    check_edge_conv(1, 5, 256, 700, 13, true);
  }
  NoGradGuard ng;
  Generator g(12);
  const int64_t N = 2000;
  std::vector<int32_t> nbr(N * 16);
  for (auto& m : nbr) m = static_cast<int32_t>(g.next_u64() % N);
  const Tensor x = randn({1, 5, N}, g).to(Device::CUDA), idx = Tensor::from_vector(nbr, {1, N * 16}, Device::CUDA),
               w1 = randn({256, 5}, g).to(Device::CUDA), b1 = randn({256}, g).to(Device::CUDA),
               w2 = ops::scale(randn({256, 256}, g), 1.0 / 16).to(Device::CUDA).to(DType::F16);
  EXPECT_TRUE(test::bitwise_equal(ops::edge_conv_max(x, idx, w1, b1, w2).to(Device::CPU),
                                  ops::edge_conv_max(x, idx, w1, b1, w2).to(Device::CPU)));
  // A NaN feature: every difference of its point is NaN, so is each of its outputs (the ReLU
  // and the max keep a NaN), and those of the points that have it among their neighbours: in
  // both kernels where the CPU op has them.
  auto xv = x.to_vector<float>();
  xv[1 * N + 5] = std::nanf("");
  const Tensor xn = Tensor::from_vector(xv, {1, 5, N});
  const auto cpu = ops::edge_conv_max(xn, idx.to(Device::CPU), w1.to(Device::CPU), b1.to(Device::CPU),
                                      w2.to(Device::CPU).to(DType::F32)).to_vector<float>();
  int64_t nans = 0;
  for (int64_t i = 0; i < 256 * N; ++i) nans += std::isnan(cpu[i]);
  EXPECT_GT(nans, 256);  // the point's and its neighbours'
  for (const bool wgmma : {true, false}) {
    SCOPED_TRACE(wgmma ? "wgmma on" : "wgmma off");
    const kernels::cuda::ScopedWgmma setting(kernels::cuda::WgmmaKernel::kEmbedding, wgmma);
    const auto got = ops::edge_conv_max(xn.to(Device::CUDA), idx, w1, b1, w2).to_vector<float>();
    int64_t differ = 0;
    for (int64_t i = 0; i < 256 * N; ++i) differ += std::isnan(got[i]) != std::isnan(cpu[i]);
    EXPECT_EQ(differ, 0) << "outputs NaN in one of the CUDA kernel and the CPU op only";
  }
}
#endif

TEST(Fp16Trunk, EdgeConvF16ReportsABadNeighbour) {
  if (!test::have_cuda()) GTEST_SKIP() << "no CUDA device";
  NoGradGuard ng;
  Generator g(10);
  const int64_t N = 64, K = 16;
  ASSERT_TRUE(edge_f16_kernel(1, 5, N, K, 256, 256));
  std::vector<int32_t> nbr(N * K, 3);
  nbr[37] = static_cast<int32_t>(N);  // one past the last point
  for (const bool wgmma : {false, true}) {  // the wmma kernel and (where it serves) the wgmma one
#ifdef WAFFLE_WITH_CUDA
    const kernels::cuda::ScopedWgmma setting(kernels::cuda::WgmmaKernel::kEmbedding, wgmma);
#endif
    SCOPED_TRACE(wgmma ? "wgmma on" : "wgmma off");
    try {
      ops::edge_conv_max(randn({1, 5, N}, g).to(Device::CUDA), Tensor::from_vector(nbr, {1, N * K}, Device::CUDA),
                         randn({256, 5}, g).to(Device::CUDA), randn({256}, g).to(Device::CUDA),
                         randn({256, 256}, g).to(Device::CUDA).to(DType::F16));
      FAIL() << "an out-of-range neighbour must be refused";
    } catch (const Error& e) {
      EXPECT_NE(std::string(e.what()).find("idx[0, 37] = 64 is outside [0, 64)"), std::string::npos) << e.what();
    }
  }
}

TEST(Fp16Trunk, F16TokensElsewhereAreRefused) {
  NoGradGuard ng;
  Generator g(6);
  Tensor w = randn({4, 4}, g), b = randn({4}, g);
  // channels-first f16 tokens (and any f16 on the CPU) are not a mode
  const Tensor x = randn({1, 4, 5}, g).to(DType::F16);
  try {
    ops::channel_mlp(x, w, b, w, b, kLast);
    FAIL() << "f16 tokens on the CPU must be refused";
  } catch (const Error& e) {
    EXPECT_NE(std::string(e.what()).find("f16 tokens are for the CUDA channels-last trunk"), std::string::npos) << e.what();
  }
  try {  // nor is an f16 w2 for edge_conv_max on the CPU
    ops::edge_conv_max(randn({1, 5, 20}, g), Tensor::from_vector(std::vector<int32_t>(20 * 16, 0), {1, 20 * 16}),
                       randn({8, 5}, g), randn({8}, g), randn({8, 8}, g).to(DType::F16));
    FAIL() << "an f16 w2 on the CPU must be refused";
  } catch (const Error& e) {
    EXPECT_NE(std::string(e.what()).find("an f16 w2 (fp16 products) is for f32 x on CUDA"), std::string::npos) << e.what();
  }
}

}  // namespace
}  // namespace waffle
