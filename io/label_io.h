// Per-point labels and label maps.
//   SemanticKITTI .label: uint32 per point, semantic id = low 16 bits (instance in the high 16);
//     training ids via learning_map of semantic-kitti.yaml, then minus 1, with -1 -> 255
//     (ignored): classes 0..18. Predictions go back to raw ids with learning_map_inv.
//   nuScenes lidarseg .bin: uint8 per point, the 32 general classes; training ids are the 16
//     challenge classes 0..15 (SPEC section 5), everything else 255.
//   .npy labels (int arrays [N] or [N, 1]), e.g. Open3D-ML's, already in learning ids 0..C.
// Readers check the label count against the cloud's point count when given one.
#pragma once
#include <array>
#include <cstdint>
#include <string>
#include <vector>

namespace waffle::io {

inline constexpr uint8_t kIgnoreLabel = 255;

// A dataset's label configuration (the semantic-kitti-api YAML layout: labels, color_map,
// learning_map, learning_map_inv).
struct LabelMap {
  std::vector<int32_t> learning_map;       // raw id -> learning id (0 = ignored); -1: unknown id
  std::vector<uint32_t> learning_map_inv;  // learning id -> raw id
  std::vector<std::array<uint8_t, 3>> color_bgr;  // by raw id (the YAML stores BGR)
  std::vector<std::string> raw_names;             // by raw id ("" where none)

  int num_classes() const { return int(learning_map_inv.size()) - 1; }  // 19 for SemanticKITTI
  // Training id (0..num_classes-1) -> raw id / name / RGB colour.
  uint32_t raw_id(int train_id) const;
  std::string class_name(int train_id) const;
  std::array<uint8_t, 3> class_rgb(int train_id) const;
};

LabelMap load_label_map(const std::string& yaml_path);

// SemanticKITTI.
std::vector<uint32_t> read_kitti_labels(const std::string& path, int64_t expected_points = -1);
std::vector<uint8_t> kitti_labels_to_train(const std::vector<uint32_t>& raw, const LabelMap& map);
// Predicted training ids (0..C-1; 255 -> raw 0 "unlabeled") -> raw ids for the .label files.
std::vector<uint32_t> train_to_kitti_labels(const std::vector<int32_t>& pred, const LabelMap& map);

// nuScenes lidarseg.
std::vector<uint8_t> read_nuscenes_lidarseg(const std::string& path,
                                            int64_t expected_points = -1);
std::vector<uint8_t> nuscenes_labels_to_train(const std::vector<uint8_t>& raw);
const std::array<const char*, 16>& nuscenes_class_names();

// .npy integer labels [N] or [N, 1], returned as int32.
std::vector<int32_t> read_npy_labels(const std::string& path, int64_t expected_points = -1);
// Learning ids (0 = ignored, 1..C) -> training ids (0..C-1, 255 ignored).
std::vector<uint8_t> learning_to_train(const std::vector<int32_t>& learning, int num_classes);

// One uint32 per point, written atomically (temporary file + rename). Creates the folder.
void write_labels(const std::string& path, const std::vector<uint32_t>& labels);

}  // namespace waffle::io
