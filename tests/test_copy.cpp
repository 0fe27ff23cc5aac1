// The CPU strided copy (kernels/cpu/copy.cpp) against the index formula, on the layouts the
// network makes: a concat along channels (one long contiguous block per input, split between
// threads), a transpose (inner stride not 1) and a narrowed view. Then the plane turns that
// the GPU moves by tiles (kernels/copy.h: as_plane_turn), copies and casts (turned, contiguous
// four a thread, offset), against the host.
#include <gtest/gtest.h>

#include <cstring>
#include <vector>

#include "engine/ops.h"
#include "engine/tensor_impl.h"
#include "kernels/copy.h"
#include "kernels/device.h"
#include "tests/test_util.h"

namespace waffle {
namespace {

TEST(Copy, ConcatAlongChannelsMatchesTheIndexFormula) {
  const int64_t N = 70001;
  Tensor a = test::randn_cpu({2, 3, N}, 1), b = test::randn_cpu({2, 5, N}, 2);
  const auto av = a.to_vector<float>(), bv = b.to_vector<float>(), y = ops::concat({a, b}, 1).to_vector<float>();
  for (int64_t i = 0; i < 2; ++i)
    for (int64_t c = 0; c < 8; ++c)
      for (int64_t n = 0; n < N; n += 7) {
        const float want = c < 3 ? av[size_t((i * 3 + c) * N + n)] : bv[size_t((i * 5 + c - 3) * N + n)];
        ASSERT_EQ(y[size_t((i * 8 + c) * N + n)], want) << i << " " << c << " " << n;
      }
}

TEST(Copy, TransposedAndNarrowedViewsMatchTheIndexFormula) {
  const int64_t A = 3, M = 50000, C = 2;
  Tensor x = test::randn_cpu({A, M, C}, 3);
  const auto xv = x.to_vector<float>();
  const auto t = x.transpose(0, 2).contiguous().to_vector<float>();  // [C, M, A]
  for (int64_t c = 0; c < C; ++c)
    for (int64_t m = 0; m < M; ++m)
      for (int64_t a = 0; a < A; ++a) ASSERT_EQ(t[size_t((c * M + m) * A + a)], xv[size_t((a * M + m) * C + c)]);
  const auto v = x.narrow(1, 100, 40000).contiguous().to_vector<float>();  // [A, 40000, C]
  for (int64_t a = 0; a < A; ++a)
    for (int64_t m = 0; m < 40000; ++m)
      for (int64_t c = 0; c < C; ++c)
        ASSERT_EQ(v[size_t((a * 40000 + m) * C + c)], xv[size_t((a * M + m + 100) * C + c)]);
}

kernels::TurnShape turn_of(const Tensor& view, bool* is_turn) {
  const Tensor dst = Tensor::empty(view.shape(), view.dtype(), view.device());
  kernels::TurnShape t;
  *is_turn = kernels::as_plane_turn(copy_params(view, dst), t);
  return t;
}

TEST(Copy, PlaneTurnsAreTheTransposedPlanes) {
  bool turn = false;
  const Tensor x = test::randn_cpu({2, 256, 1000}, 4);
  kernels::TurnShape t = turn_of(x.transpose(1, 2), &turn);  // [2, 1000, 256] over [2, 256, 1000]
  ASSERT_TRUE(turn);
  EXPECT_EQ(t.B, 2);
  EXPECT_EQ(t.R, 1000);
  EXPECT_EQ(t.C, 256);
  EXPECT_EQ(t.sb, 256000);
  EXPECT_EQ(t.sc, 1000);
  t = turn_of(test::randn_cpu({1, 256, 777}, 5).transpose(1, 2), &turn);  // the network's [1, F, N]
  ASSERT_TRUE(turn);
  EXPECT_EQ(t.B, 1);
  EXPECT_EQ(t.R, 777);
  EXPECT_EQ(t.C, 256);
  t = turn_of(test::randn_cpu({4, 3, 5, 6}, 6).transpose(1, 3), &turn);  // [4, 6, 5, 3]
  EXPECT_FALSE(turn);  // src strides (90, 1, 6, 30): four dims that no merge joins
  turn_of(test::randn_cpu({4, 3, 5}, 7).transpose(0, 1), &turn);  // rows swapped, inner stride 1
  EXPECT_FALSE(turn);
  turn_of(test::randn_cpu({3, 50, 2}, 8).narrow(1, 10, 20), &turn);
  EXPECT_FALSE(turn);
  turn_of(test::randn_cpu({3, 50}, 9), &turn);  // contiguous
  EXPECT_FALSE(turn);
}

// The GPU's tiled turns, bit for bit the host's copy and cast, on shapes that are not tiles'
// multiples, with a batch, for every element size and cast the tiles take.
TEST(Copy, CudaPlaneTurnsAreTheHostsBitForBit) {
  if (kernels::cuda::device_count() == 0) GTEST_SKIP() << "no CUDA device";
  auto same_bits = [](const Tensor& a, const Tensor& b, const std::string& what) {
    ASSERT_EQ(a.shape(), b.shape()) << what;
    ASSERT_EQ(a.dtype(), b.dtype()) << what;
    const Tensor ha = a.to(Device::CPU).contiguous(), hb = b.to(Device::CPU).contiguous();
    ASSERT_EQ(std::memcmp(ha.data_ptr(), hb.data_ptr(), size_t(ha.numel()) * dtype_size(ha.dtype())), 0) << what;
  };
  for (const Shape& shape : {Shape{2, 37, 1000}, Shape{1, 256, 333}, Shape{3, 1, 65}, Shape{1, 33, 31}}) {
    const Tensor host = test::randn_cpu(shape, 10);
    const std::string at = shape_str(shape);
    for (DType d : {DType::F32, DType::F16, DType::F64, DType::BF16}) {
      const Tensor h = host.to(d), g = h.to(Device::CUDA);
      same_bits(g.transpose(1, 2).contiguous(), h.transpose(1, 2).contiguous(), "copy " + at + dtype_name(d));
    }
    std::vector<uint8_t> bytes(size_t(host.numel()));
    for (size_t i = 0; i < bytes.size(); ++i) bytes[i] = uint8_t(i * 2654435761u >> 13);
    const Tensor h8 = Tensor::from_host(bytes.data(), shape, DType::U8, Device::CPU);
    same_bits(h8.to(Device::CUDA).transpose(1, 2).contiguous(), h8.transpose(1, 2).contiguous(), "copy u8 " + at);
    for (auto [from, to] : {std::pair{DType::F32, DType::F16}, {DType::F16, DType::F32}, {DType::F32, DType::BF16},
                            {DType::BF16, DType::F32}}) {
      const Tensor h = host.to(from), g = h.to(Device::CUDA);
      same_bits(g.transpose(1, 2).to(to), h.transpose(1, 2).contiguous().to(to),
                "cast " + at + dtype_name(from) + " -> " + dtype_name(to));
      // contiguous casts: four a thread (this shape's element count is a multiple of 4, or
      // not), and from a view one element in (not 16-byte aligned: the per-element kernel)
      same_bits(g.to(to), h.to(to), "contiguous cast " + at + dtype_name(from) + " -> " + dtype_name(to));
      const Tensor gv = g.reshape({g.numel()}).narrow(0, 1, g.numel() - 4), hv = h.reshape({h.numel()}).narrow(0, 1, h.numel() - 4);
      same_bits(gv.to(to), hv.to(to), "offset cast " + at + dtype_name(from) + " -> " + dtype_name(to));
    }
  }
}

}  // namespace
}  // namespace waffle
