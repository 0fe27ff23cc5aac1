// kernels::cuda::RingPosition, the wgmma channel mixes' place in their ring of weight slices:
// after i advances it names the buffer and mbarrier parity that the kernels computed from a
// 64-bit slice index before (i % kStages, (i / kStages) % 2), and the producer's wait on a
// buffer's empty barrier (the parity of the use before: ((i / kStages) - 1) % 2) is its
// parity flipped. The kernels rely on exactly these, so the CPU checks them.
#include <gtest/gtest.h>

#include <cstdint>

#include "kernels/cuda/ring_position.h"

namespace waffle {
namespace {

template <int kStages>
void expect_the_index_formulas() {
  kernels::cuda::RingPosition<kStages> pos;
  for (int64_t i = 0; i < 100000; ++i) {
    ASSERT_EQ(pos.stage, static_cast<uint32_t>(i % kStages)) << "slice " << i << ", " << kStages << " stages";
    ASSERT_EQ(pos.parity, static_cast<uint32_t>((i / kStages) & 1)) << "slice " << i << ", " << kStages << " stages";
    if (i >= kStages) {  // the producer waits for the use before this one to be released
      ASSERT_EQ(pos.parity ^ 1u, static_cast<uint32_t>((i / kStages - 1) & 1)) << "slice " << i;
    }
    pos.advance();
  }
}

TEST(RingPosition, IsTheSliceIndexModuloTheStagesAndItsUseParity) {
  expect_the_index_formulas<6>();  // both channel mixes' rings
  expect_the_index_formulas<4>();
  expect_the_index_formulas<7>();
  expect_the_index_formulas<1>();
}

}  // namespace
}  // namespace waffle
