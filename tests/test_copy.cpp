// The CPU strided copy (kernels/cpu/copy.cpp) against the index formula, on the layouts the
// network makes: a concat along channels (one long contiguous block per input, split between
// threads), a transpose (inner stride not 1) and a narrowed view.
#include <gtest/gtest.h>

#include "engine/ops.h"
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

}  // namespace
}  // namespace waffle
