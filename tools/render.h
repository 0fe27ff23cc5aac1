// A picture of a segmented scan: bird's-eye view (x right, y up, 0.1 m per pixel over the
// model's field of view) above the range image (the model's range-image geometry, every row
// drawn 4 pixels tall), each point coloured with the dataset's palette.
#pragma once
#include <array>
#include <string>
#include <vector>

#include "model/config.h"

namespace waffle {

// points [n, 4]; labels [n] class indices; palette[c] = RGB of class c.
void render_segmentation_png(const std::string& path, const float* points, int64_t n,
                             const std::vector<int32_t>& labels, const ModelConfig& cfg,
                             const std::vector<std::array<uint8_t, 3>>& palette);

}  // namespace waffle
