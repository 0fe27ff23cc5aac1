// The network's real sizes, for the model-shape case of every op (SPEC section 3 and
// BASELINES.md: scan 00/000000 has 58,568 points after voxels and crop).
#pragma once
#include <cstdint>

namespace waffle::test {
constexpr int64_t kF = 256;       // feature width
constexpr int64_t kN = 58568;     // points
constexpr int64_t kK = 16;        // neighbours
constexpr int64_t kClasses = 19;  // SemanticKITTI
constexpr int64_t kGridXY = 250;  // the XY plane grid is 250 x 250
constexpr int64_t kRangeH = 64, kRangeW = 1024;
constexpr int64_t kTrainBatch = 4, kTrainPoints = 20000;  // SPEC section 5: crops of 20,000 points
}  // namespace waffle::test
