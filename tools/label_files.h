// Where the label map comes from, and how predictions are written for each dataset.
#pragma once
#include <string>
#include <vector>

#include "io/label_io.h"

namespace waffle {

// --label-map, else $WAFFLE_LABEL_MAP, else configs/semantic-kitti.yaml next to the working
// directory, the executable's repository or its install prefix.
std::string find_label_map(const std::string& given, const char* argv0_hint = nullptr);

// SemanticKITTI-style models (the label map's class count): uint32 raw ids (learning_map_inv),
// what the official evaluator and the benchmark read. nuScenes models (16 classes): uint8
// challenge ids 1..16 (the lidarseg submission format). Written atomically.
void write_predictions(const std::string& path, const std::vector<int32_t>& labels, int classes,
                       const io::LabelMap* map);

}  // namespace waffle
