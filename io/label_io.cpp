// Per-point labels (SemanticKITTI .label, nuScenes lidarseg .bin, .npy) and label maps read
// from the semantic-kitti-api YAML with yaml-cpp. Training ids are 0..C-1, 255 = ignored.
#include "io/label_io.h"

#include <yaml-cpp/yaml.h>

#include <algorithm>
#include <cstring>

#include "engine/error.h"
#include "io/point_cloud.h"
#include "io/point_cloud_detail.h"

namespace waffle::io {
namespace {

void check_count(const std::string& path, const char* what, int64_t got, int64_t expected) {
  if (expected < 0 || got == expected) return;
  throw Error(str(what, " '", path, "': ", got, " labels but the scan has ", expected,
                  " points; the label file does not belong to this scan (or is truncated)"));
}

// Reads an int -> T map node; throws naming the file and key on bad content.
template <class F>
void for_each_int_key(const YAML::Node& node, const std::string& path, const char* key, F f) {
  if (!node || !node.IsMap())
    throw Error(str("label map '", path, "': missing or malformed '", key, "' (a map of ids)"));
  for (const auto& kv : node) {
    int id = 0;
    try {
      id = kv.first.as<int>();
    } catch (const YAML::Exception&) {
      throw Error(str("label map '", path, "': key '", kv.first.Scalar(), "' of '", key,
                      "' is not an integer id"));
    }
    if (id < 0 || id > 65535)
      throw Error(str("label map '", path, "': id ", id, " of '", key, "' is outside 0..65535"));
    try {
      f(id, kv.second);
    } catch (const YAML::Exception& e) {
      throw Error(str("label map '", path, "': bad value for id ", id, " in '", key,
                      "': ", e.what()));
    }
  }
}

}  // namespace

uint32_t LabelMap::raw_id(int train_id) const {
  WAFFLE_CHECK(train_id >= 0 && train_id < num_classes(), "label map: class ", train_id,
               " outside 0..", num_classes() - 1);
  return learning_map_inv[size_t(train_id + 1)];
}

std::string LabelMap::class_name(int train_id) const {
  const uint32_t raw = raw_id(train_id);
  return raw < raw_names.size() ? raw_names[raw] : std::string();
}

std::array<uint8_t, 3> LabelMap::class_rgb(int train_id) const {
  const uint32_t raw = raw_id(train_id);
  if (raw >= color_bgr.size()) return {0, 0, 0};
  const auto& c = color_bgr[raw];
  return {c[2], c[1], c[0]};
}

LabelMap load_label_map(const std::string& yaml_path) {
  YAML::Node root;
  try {
    root = YAML::LoadFile(yaml_path);
  } catch (const YAML::BadFile&) {
    throw Error(str("label map: cannot open '", yaml_path, "'; check the path"));
  } catch (const YAML::Exception& e) {
    throw Error(str("label map '", yaml_path, "': not valid YAML: ", e.what()));
  }
  LabelMap m;
  std::vector<std::pair<int, int>> lm, inv;
  for_each_int_key(root["learning_map"], yaml_path, "learning_map",
                   [&](int id, const YAML::Node& v) { lm.push_back({id, v.as<int>()}); });
  for_each_int_key(root["learning_map_inv"], yaml_path, "learning_map_inv",
                   [&](int id, const YAML::Node& v) { inv.push_back({id, v.as<int>()}); });
  int max_raw = 0, max_learn = -1;
  for (auto [r, l] : lm) max_raw = std::max(max_raw, r);
  for (auto [l, r] : inv) max_learn = std::max(max_learn, l);
  if (max_learn < 1)
    throw Error(str("label map '", yaml_path, "': learning_map_inv needs ids 0..C with C >= 1"));
  m.learning_map.assign(size_t(max_raw + 1), -1);
  for (auto [r, l] : lm) {
    if (l < 0 || l > max_learn)
      throw Error(str("label map '", yaml_path, "': learning_map sends raw id ", r, " to ", l,
                      ", outside learning_map_inv's 0..", max_learn));
    m.learning_map[size_t(r)] = l;
  }
  m.learning_map_inv.assign(size_t(max_learn + 1), 0);
  std::vector<bool> seen(size_t(max_learn + 1), false);
  for (auto [l, r] : inv) {
    if (r < 0) throw Error(str("label map '", yaml_path, "': negative raw id ", r));
    m.learning_map_inv[size_t(l)] = uint32_t(r);
    seen[size_t(l)] = true;
  }
  for (int l = 0; l <= max_learn; ++l)
    if (!seen[size_t(l)])
      throw Error(str("label map '", yaml_path, "': learning_map_inv lacks id ", l,
                      " (ids must be 0..", max_learn, " without gaps)"));
  if (root["color_map"]) {
    for_each_int_key(root["color_map"], yaml_path, "color_map", [&](int id, const YAML::Node& v) {
      if (!v.IsSequence() || v.size() != 3)
        throw Error(str("label map '", yaml_path, "': color_map ", id, " is not [b, g, r]"));
      if (size_t(id) >= m.color_bgr.size()) m.color_bgr.resize(size_t(id + 1), {0, 0, 0});
      for (int c = 0; c < 3; ++c) m.color_bgr[size_t(id)][size_t(c)] = uint8_t(v[c].as<int>());
    });
  }
  if (root["labels"]) {
    for_each_int_key(root["labels"], yaml_path, "labels", [&](int id, const YAML::Node& v) {
      if (size_t(id) >= m.raw_names.size()) m.raw_names.resize(size_t(id + 1));
      m.raw_names[size_t(id)] = v.as<std::string>();
    });
  }
  return m;
}

std::vector<uint32_t> read_kitti_labels(const std::string& path, int64_t expected_points) {
  const std::string b = read_file_bytes(path, "kitti_label");
  if (b.size() % 4 != 0)
    throw Error(str("kitti_label '", path, "': ", b.size(),
                    " bytes is not a multiple of 4 (one uint32 per point); the file is "
                    "truncated or not a .label file"));
  std::vector<uint32_t> out(b.size() / 4);
  if (!out.empty()) std::memcpy(out.data(), b.data(), b.size());
  check_count(path, "kitti_label", int64_t(out.size()), expected_points);
  return out;
}

std::vector<uint8_t> learning_to_train(const std::vector<int32_t>& learning, int num_classes) {
  std::vector<uint8_t> out(learning.size());
  for (size_t i = 0; i < learning.size(); ++i) {
    const int32_t l = learning[i];
    out[i] = (l >= 1 && l <= num_classes) ? uint8_t(l - 1) : kIgnoreLabel;
  }
  return out;
}

std::vector<uint8_t> kitti_labels_to_train(const std::vector<uint32_t>& raw, const LabelMap& map) {
  std::vector<int32_t> learn(raw.size());
  for (size_t i = 0; i < raw.size(); ++i) {
    const uint32_t sem = raw[i] & 0xFFFFu;
    learn[i] = sem < map.learning_map.size() ? map.learning_map[sem] : -1;  // unknown: ignored
  }
  return learning_to_train(learn, map.num_classes());
}

std::vector<uint32_t> train_to_kitti_labels(const std::vector<int32_t>& pred, const LabelMap& map) {
  std::vector<uint32_t> out(pred.size());
  const int c = map.num_classes();
  for (size_t i = 0; i < pred.size(); ++i) {
    const int32_t p = pred[i];
    if (p == kIgnoreLabel) {
      out[i] = map.learning_map_inv[0];
      continue;
    }
    WAFFLE_CHECK(p >= 0 && p < c, "train_to_kitti_labels: prediction ", p, " at point ", i,
                 " is outside 0..", c - 1, " (and not 255)");
    out[i] = map.learning_map_inv[size_t(p + 1)];
  }
  return out;
}

std::vector<uint8_t> read_nuscenes_lidarseg(const std::string& path, int64_t expected_points) {
  const std::string b = read_file_bytes(path, "nuscenes_lidarseg");
  std::vector<uint8_t> out(b.begin(), b.end());
  check_count(path, "nuscenes_lidarseg", int64_t(out.size()), expected_points);
  for (size_t i = 0; i < out.size(); ++i)
    WAFFLE_CHECK(out[i] <= 31, "nuscenes_lidarseg '", path, "': label ", int(out[i]),
                 " at point ", i, " is not one of the 32 lidarseg classes 0..31; is this a "
                 "lidarseg .bin?");
  return out;
}

std::vector<uint8_t> nuscenes_labels_to_train(const std::vector<uint8_t>& raw) {
  // SPEC section 5: general class -> challenge class (0..15), others ignored.
  static const std::array<uint8_t, 32> kMap = [] {
    std::array<uint8_t, 32> m{};
    m.fill(kIgnoreLabel);
    m[9] = 0;                                    // barrier
    m[14] = 1;                                   // bicycle
    m[15] = m[16] = 2;                           // bus (bendy, rigid)
    m[17] = 3;                                   // car
    m[18] = 4;                                   // construction_vehicle
    m[21] = 5;                                   // motorcycle
    m[2] = m[3] = m[4] = m[6] = 6;               // pedestrian
    m[12] = 7;                                   // traffic_cone
    m[22] = 8;                                   // trailer
    m[23] = 9;                                   // truck
    m[24] = 10;                                  // driveable_surface
    m[25] = 11;                                  // other_flat
    m[26] = 12;                                  // sidewalk
    m[27] = 13;                                  // terrain
    m[28] = 14;                                  // manmade
    m[30] = 15;                                  // vegetation
    return m;
  }();
  std::vector<uint8_t> out(raw.size());
  for (size_t i = 0; i < raw.size(); ++i) out[i] = raw[i] < 32 ? kMap[raw[i]] : kIgnoreLabel;
  return out;
}

const std::array<const char*, 16>& nuscenes_class_names() {
  static const std::array<const char*, 16> kNames = {
      "barrier",    "bicycle",           "bus",        "car",      "construction_vehicle",
      "motorcycle", "pedestrian",        "traffic_cone", "trailer", "truck",
      "driveable_surface", "other_flat", "sidewalk",   "terrain",  "manmade",
      "vegetation"};
  return kNames;
}

std::vector<int32_t> read_npy_labels(const std::string& path, int64_t expected_points) {
  const NpyArray a = read_npy(path);
  WAFFLE_CHECK(a.shape.size() == 1 || (a.shape.size() == 2 && a.shape[1] == 1), "npy labels '",
               path, "': expected shape [N] or [N, 1], got ", a.shape.size(), " dims");
  WAFFLE_CHECK(a.descr.size() >= 3 && (a.descr[1] == 'i' || a.descr[1] == 'u') &&
                   a.descr[0] != '>',
               "npy labels '", path, "': dtype ", a.descr,
               " is not a little-endian integer type; save the labels as int32");
  detail::ScalarType t{a.descr[1], a.itemsize()};
  WAFFLE_CHECK(detail::valid_scalar(t), "npy labels '", path, "': unsupported dtype ", a.descr);
  const int64_t n = a.shape[0];
  std::vector<int32_t> out(static_cast<size_t>(n));
  const auto* p = reinterpret_cast<const unsigned char*>(a.bytes.data());
  for (int64_t i = 0; i < n; ++i) out[size_t(i)] = int32_t(detail::read_scalar(p + i * t.size, t));
  check_count(path, "npy labels", n, expected_points);
  return out;
}

void write_labels(const std::string& path, const std::vector<uint32_t>& labels) {
  write_file_atomic(path, labels.data(), labels.size() * sizeof(uint32_t), "write_labels");
}

}  // namespace waffle::io
