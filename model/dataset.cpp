// Labeled scan lists: SemanticKITTI sequences and nuScenes-lidarseg file lists (see
// model/dataset.h).
#include "model/dataset.h"

#include <yaml-cpp/yaml.h>

#include <algorithm>
#include <filesystem>
#include <fstream>
#include <sstream>

#include "engine/error.h"
#include "io/point_cloud.h"

namespace waffle::model {
namespace fs = std::filesystem;

DatasetKind parse_dataset_kind(const std::string& name) {
  if (name == "semantickitti" || name == "kitti" || name == "semantic-kitti") return DatasetKind::SemanticKitti;
  if (name == "nuscenes" || name == "nuscenes-lidarseg") return DatasetKind::Nuscenes;
  throw Error(str("--dataset '", name, "' unknown; use semantickitti or nuscenes"));
}

const char* dataset_kind_name(DatasetKind k) {
  return k == DatasetKind::SemanticKitti ? "semantickitti" : "nuscenes";
}

Dataset::Dataset(DatasetKind kind, std::vector<ScanEntry> entries, io::LabelMap label_map)
    : kind_(kind), entries_(std::move(entries)), map_(std::move(label_map)) {}

const ScanEntry& Dataset::entry(int64_t i) const {
  WAFFLE_CHECK(i >= 0 && i < size(), "dataset: scan ", i, " outside 0..", size() - 1);
  return entries_[size_t(i)];
}

int Dataset::classes() const {
  return kind_ == DatasetKind::Nuscenes ? 16 : map_.num_classes();
}

std::string Dataset::class_name(int c) const {
  if (kind_ == DatasetKind::Nuscenes) return c >= 0 && c < 16 ? io::nuscenes_class_names()[size_t(c)] : "?";
  return map_.class_name(c);
}

LabeledScan Dataset::load(int64_t i) const {
  const ScanEntry& e = entry(i);
  LabeledScan s;
  if (kind_ == DatasetKind::SemanticKitti) {
    io::PointCloud pc = io::read_kitti_bin(e.scan);
    s.labels = io::kitti_labels_to_train(io::read_kitti_labels(e.label, pc.size()), map_);
    s.points = std::move(pc.data);
  } else {
    io::PointCloud pc = io::read_nuscenes_bin(e.scan);
    s.labels = io::nuscenes_labels_to_train(io::read_nuscenes_lidarseg(e.label, pc.size()));
    s.points = std::move(pc.data);
  }
  WAFFLE_CHECK(int64_t(s.points.size()) == 4 * s.size(), "dataset: scan '", e.scan, "' has ",
               s.points.size() / 4, " points but ", s.size(), " labels");
  return s;
}

std::vector<std::string> parse_sequence_list(const std::string& text) {
  std::vector<std::string> out;
  std::stringstream ss(text);
  std::string tok;
  auto num = [&](const std::string& t) {
    WAFFLE_CHECK(!t.empty() && t.find_first_not_of("0123456789") == std::string::npos, "sequence list '", text,
                 "': '", t, "' is not a sequence number (e.g. --train-seqs 00-07,09,10)");
    return std::stoi(t);
  };
  auto name = [](int n) {
    char b[16];
    std::snprintf(b, sizeof b, "%02d", n);
    return std::string(b);
  };
  while (std::getline(ss, tok, ',')) {
    tok.erase(std::remove_if(tok.begin(), tok.end(), ::isspace), tok.end());
    if (tok.empty()) continue;
    if (auto dash = tok.find('-'); dash != std::string::npos) {
      int a = num(tok.substr(0, dash)), b = num(tok.substr(dash + 1));
      WAFFLE_CHECK(a <= b, "sequence list '", text, "': range ", tok, " is empty");
      for (int n = a; n <= b; ++n) out.push_back(name(n));
    } else {
      out.push_back(name(num(tok)));
    }
  }
  WAFFLE_CHECK(!out.empty(), "sequence list '", text, "' names no sequence");
  return out;
}

std::vector<std::string> semantickitti_split(const std::string& path, const std::string& which) {
  YAML::Node root;
  try {
    root = YAML::LoadFile(path);
  } catch (const YAML::Exception& e) {
    throw Error(str("label config '", path, "': cannot read it as YAML (", e.what(), ")"));
  }
  YAML::Node split = root["split"];
  WAFFLE_CHECK(split && split.IsMap() && split[which] && split[which].IsSequence(), "label config '", path,
               "' has no split.", which, " list; pass the sequences explicitly (--train-seqs / --val-seqs)");
  std::vector<std::string> out;
  for (const auto& n : split[which]) {
    int v = 0;
    try {
      v = n.as<int>();
    } catch (const YAML::Exception&) {
      throw Error(str("label config '", path, "': split.", which, " entry '", n.Scalar(), "' is not a number"));
    }
    char b[16];
    std::snprintf(b, sizeof b, "%02d", v);
    out.emplace_back(b);
  }
  return out;
}

Dataset open_semantickitti(const std::string& root, const std::vector<std::string>& sequences,
                           const io::LabelMap& label_map, OpenReport* report) {
  fs::path base = fs::path(root) / "sequences";
  if (!fs::is_directory(base) && fs::is_directory(fs::path(root) / "dataset" / "sequences"))
    base = fs::path(root) / "dataset" / "sequences";
  WAFFLE_CHECK(fs::is_directory(base), "SemanticKITTI root '", root, "' has no sequences/ folder (expected ROOT/"
               "sequences/NN/velodyne/*.bin and ROOT/sequences/NN/labels/*.label)");
  OpenReport rep;
  std::vector<ScanEntry> entries;
  for (const std::string& seq : sequences) {
    const fs::path velo = base / seq / "velodyne", lab = base / seq / "labels";
    WAFFLE_CHECK(fs::is_directory(velo), "SemanticKITTI: sequence ", seq, " has no folder ", velo.string());
    std::vector<fs::path> scans;
    for (const auto& f : fs::directory_iterator(velo))
      if (f.is_regular_file() && f.path().extension() == ".bin") scans.push_back(f.path());
    std::sort(scans.begin(), scans.end());
    for (const fs::path& s : scans) {
      fs::path l = lab / (s.stem().string() + ".label");
      if (!fs::exists(l)) {
        ++rep.skipped_unlabeled;
        continue;
      }
      entries.push_back({s.string(), l.string(), seq + "/" + s.stem().string()});
    }
  }
  rep.scans = int64_t(entries.size());
  if (report) *report = rep;
  WAFFLE_CHECK(!entries.empty(), "SemanticKITTI: no labeled scan in sequence(s) ",
               [&] {
                 std::string s;
                 for (auto& q : sequences) s += (s.empty() ? "" : ",") + q;
                 return s;
               }(),
               " under ", base.string(), " (", rep.skipped_unlabeled, " scans without labels)");
  return Dataset(DatasetKind::SemanticKitti, std::move(entries), label_map);
}

Dataset open_nuscenes_list(const std::string& root, const std::string& list_path) {
  std::ifstream f(list_path);
  WAFFLE_CHECK(f.good(), "nuScenes list '", list_path, "' cannot be opened (one 'scan label' pair per line, "
               "paths relative to the data root)");
  std::vector<ScanEntry> entries;
  std::string line;
  int lineno = 0;
  auto resolve = [&](const std::string& p) {
    fs::path q(p);
    return q.is_absolute() ? q : fs::path(root) / q;
  };
  while (std::getline(f, line)) {
    ++lineno;
    if (auto h = line.find('#'); h != std::string::npos) line.resize(h);
    std::replace(line.begin(), line.end(), ',', ' ');
    std::istringstream ls(line);
    std::string scan, label, extra;
    if (!(ls >> scan)) continue;
    WAFFLE_CHECK(bool(ls >> label) && !(ls >> extra), "nuScenes list '", list_path, "' line ", lineno,
                 ": expected two paths (scan label), got '", line, "'");
    fs::path s = resolve(scan), l = resolve(label);
    WAFFLE_CHECK(fs::exists(s), "nuScenes list '", list_path, "' line ", lineno, ": scan ", s.string(), " not found");
    WAFFLE_CHECK(fs::exists(l), "nuScenes list '", list_path, "' line ", lineno, ": labels ", l.string(),
                 " not found");
    entries.push_back({s.string(), l.string(), scan});
  }
  WAFFLE_CHECK(!entries.empty(), "nuScenes list '", list_path, "' names no scan");
  return Dataset(DatasetKind::Nuscenes, std::move(entries), io::LabelMap{});
}

}  // namespace waffle::model
