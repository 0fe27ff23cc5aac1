// Label-map lookup and prediction writing (see tools/label_files.h).
#include "tools/label_files.h"

#include <unistd.h>

#include <cstdlib>
#include <filesystem>

#include "engine/error.h"
#include "io/point_cloud.h"

namespace waffle {
namespace fs = std::filesystem;

std::string find_label_map(const std::string& given, const char*) {
  if (!given.empty()) return given;
  if (const char* e = std::getenv("WAFFLE_LABEL_MAP"); e && *e) return e;
  std::vector<fs::path> candidates{"configs/semantic-kitti.yaml"};
  char buf[4096];
  ssize_t n = readlink("/proc/self/exe", buf, sizeof buf - 1);
  if (n > 0) {
    fs::path exe = fs::path(std::string(buf, n)).parent_path();
    candidates.push_back(exe / "../../configs/semantic-kitti.yaml");
    candidates.push_back(exe / "../configs/semantic-kitti.yaml");
    candidates.push_back(exe / "../share/waffle/semantic-kitti.yaml");
  }
  for (auto& c : candidates)
    if (fs::exists(c)) return c.string();
  throw Error("no label map found: pass --label-map semantic-kitti.yaml (the benchmark's label config) "
              "or set WAFFLE_LABEL_MAP");
}

void write_predictions(const std::string& path, const std::vector<int32_t>& labels, int classes,
                       const io::LabelMap* map) {
  if (map && classes == map->num_classes()) {
    io::write_labels(path, io::train_to_kitti_labels(labels, *map));
    return;
  }
  if (classes == 16) {
    std::vector<uint8_t> out(labels.size());
    for (size_t i = 0; i < labels.size(); ++i) out[i] = static_cast<uint8_t>(labels[i] + 1);
    io::write_file_atomic(path, out.data(), out.size(), "predictions");
    return;
  }
  std::vector<uint32_t> out(labels.begin(), labels.end());
  io::write_labels(path, out);
}

}  // namespace waffle
