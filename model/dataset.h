// Labeled scans for training and validation: a list of (scan, label) file pairs and how to
// read them. A loaded scan is points [n, 4] rows (x, y, z, intensity) and labels [n] training
// ids (0..classes-1, 255 ignored), SPEC section 5.
//   SemanticKITTI: ROOT/sequences/NN/velodyne/XXXXXX.bin + ROOT/sequences/NN/labels/XXXXXX.label
//     (ROOT/dataset/sequences/... is accepted too). Sequences come from the `split` section of
//     semantic-kitti.yaml (train / valid) or are given explicitly ("04", "0-7,9,10").
//     Scans without a label file are skipped (SemanticKITTI's test sequences have none).
//   nuScenes-lidarseg: a list file, one "scan label" pair per line (space, tab or comma
//     separated; paths relative to ROOT or absolute; '#' starts a comment). Scans are
//     points.bin / .pcd.bin (5 x float32, intensity 0..255 kept as stored, ring dropped),
//     labels lidarseg .bin (uint8 general classes -> the 16 challenge classes).
// load() is const and thread-safe (the loader's worker threads call it concurrently).
#pragma once
#include <cstdint>
#include <string>
#include <vector>

#include "io/label_io.h"

namespace waffle::model {

enum class DatasetKind { SemanticKitti, Nuscenes };
DatasetKind parse_dataset_kind(const std::string& name);  // "semantickitti" | "nuscenes"
const char* dataset_kind_name(DatasetKind k);

struct ScanEntry {
  std::string scan, label;
  std::string name;  // short id for messages: "08/000123", or the scan path
};

struct LabeledScan {
  std::vector<float> points;    // [n, 4]: x, y, z, intensity
  std::vector<uint8_t> labels;  // [n]: training ids, 255 = ignored
  int64_t size() const { return int64_t(labels.size()); }
};

class Dataset {
 public:
  Dataset() = default;
  // label_map: SemanticKITTI's (learning_map); unused for nuScenes.
  Dataset(DatasetKind kind, std::vector<ScanEntry> entries, io::LabelMap label_map);

  int64_t size() const { return int64_t(entries_.size()); }
  bool empty() const { return entries_.empty(); }
  const ScanEntry& entry(int64_t i) const;
  DatasetKind kind() const { return kind_; }
  int classes() const;                       // 19 (SemanticKITTI map) or 16 (nuScenes)
  std::string class_name(int train_id) const;
  LabeledScan load(int64_t i) const;         // throws waffle::Error naming the file
  const io::LabelMap& label_map() const { return map_; }

 private:
  DatasetKind kind_ = DatasetKind::SemanticKitti;
  std::vector<ScanEntry> entries_;
  io::LabelMap map_;
};

// "04" -> {"04"}; "0-3,5" -> {"00", "01", "02", "03", "05"}; names are two-digit.
std::vector<std::string> parse_sequence_list(const std::string& text);
// The `split` section of semantic-kitti.yaml: which = "train", "valid" or "test".
std::vector<std::string> semantickitti_split(const std::string& label_yaml_path, const std::string& which);

struct OpenReport {
  int64_t scans = 0, skipped_unlabeled = 0;
};
// Every labeled scan of the given sequences, in sequence then file-name order. Throws when a
// sequence folder is missing or nothing is labeled.
Dataset open_semantickitti(const std::string& root, const std::vector<std::string>& sequences,
                           const io::LabelMap& label_map, OpenReport* report = nullptr);
// The pairs of a list file (see above). Missing files are reported with their line.
Dataset open_nuscenes_list(const std::string& root, const std::string& list_path);

}  // namespace waffle::model
