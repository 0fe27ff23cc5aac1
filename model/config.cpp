// YAML -> ModelConfig with validation (see model/config.h). Mirrors
// tools/reference/waffle_config.py, which the fixtures were made with.
#include "model/config.h"

#include <yaml-cpp/yaml.h>

#include <fstream>
#include <sstream>

#include "engine/error.h"

namespace waffle {

const char* arch_name(Arch a) { return a == Arch::WaffleAndRange ? "WaffleAndRange" : "WaffleIron"; }
const char* projection_name(Projection::Kind k) {
  switch (k) {
    case Projection::AlongZ: return "along z";
    case Projection::AlongY: return "along y";
    case Projection::AlongX: return "along x";
    case Projection::Range: return "range image";
  }
  return "?";
}
bool ModelConfig::has_range() const {
  for (auto& p : projections)
    if (p.kind == Projection::Range) return true;
  return false;
}

namespace {

YAML::Node need(const YAML::Node& n, const char* key, const std::string& where, const std::string& src) {
  WAFFLE_CHECK(n.IsMap() && n[key], src, ": config key '", where, key, "' is missing");
  return n[key];
}

template <class T>
T as(const YAML::Node& n, const std::string& key, const std::string& src) {
  try {
    return n.as<T>();
  } catch (const YAML::Exception&) {
    throw Error(str(src, ": config key '", key, "' has value '", YAML::Dump(n), "', not a valid ",
                    std::is_same_v<T, bool> ? "boolean" : std::is_integral_v<T> ? "integer" : "number"));
  }
}

template <class T>
void optional(const YAML::Node& n, const char* key, const std::string& where, const std::string& src, T& out) {
  if (n.IsMap() && n[key] && !n[key].IsNull()) out = as<T>(n[key], where + key, src);
}

}  // namespace

ModelConfig parse_model_config(const std::string& text, const std::string& src) {
  YAML::Node root;
  try {
    root = YAML::Load(text);
  } catch (const YAML::Exception& e) {
    throw Error(str(src, ": not valid YAML (", e.what(), ")"));
  }
  WAFFLE_CHECK(root.IsMap(), src, ": a model config is a YAML mapping with 'waffleiron', 'classif' "
                                  "and 'embedding' sections");
  ModelConfig c;
  c.yaml = text;
  auto wi = need(root, "waffleiron", "", src), cls = need(root, "classif", "", src),
       emb = need(root, "embedding", "", src);
  c.channels = as<int64_t>(need(wi, "nb_channels", "waffleiron.", src), "waffleiron.nb_channels", src);
  c.depth = as<int64_t>(need(wi, "depth", "waffleiron.", src), "waffleiron.depth", src);
  c.classes = as<int64_t>(need(cls, "nb_class", "classif.", src), "classif.nb_class", src);
  c.size_input = as<int64_t>(need(emb, "size_input", "embedding.", src), "embedding.size_input", src);
  c.neighbors = as<int64_t>(need(emb, "neighbors", "embedding.", src), "embedding.neighbors", src);
  c.voxel_size = as<double>(need(emb, "voxel_size", "embedding.", src), "embedding.voxel_size", src);
  WAFFLE_CHECK(c.channels > 0 && c.depth > 0 && c.classes > 0 && c.neighbors > 0 && c.voxel_size > 0,
               src, ": nb_channels, depth, nb_class, neighbors and voxel_size must be positive");
  WAFFLE_CHECK(c.size_input == 5, src, ": embedding.size_input is ", c.size_input,
               "; waffle computes the 5 features intensity, x, y, z, radius");

  auto fov = need(wi, "fov_xyz", "waffleiron.", src);
  WAFFLE_CHECK(fov.IsSequence() && fov.size() == 2 && fov[0].IsSequence() && fov[1].IsSequence() &&
                   fov[0].size() >= 3 && fov[1].size() >= 3,
               src, ": waffleiron.fov_xyz must be two rows [min x, y, z], [max x, y, z]");
  for (int a = 0; a < 3; ++a) {
    c.fov_lo[a] = as<double>(fov[0][a], "waffleiron.fov_xyz", src);
    c.fov_hi[a] = as<double>(fov[1][a], "waffleiron.fov_xyz", src);
    WAFFLE_CHECK(c.fov_lo[a] < c.fov_hi[a], src, ": waffleiron.fov_xyz min ", c.fov_lo[a],
                 " must be below max ", c.fov_hi[a], " on axis ", "xyz"[a]);
  }

  auto dims = need(wi, "dim_proj", "waffleiron.", src), grids = need(wi, "grids_size", "waffleiron.", src);
  WAFFLE_CHECK(dims.IsSequence() && grids.IsSequence() && dims.size() == grids.size() && dims.size() > 0,
               src, ": waffleiron.dim_proj and grids_size must be lists of the same length");
  bool any3 = false;
  for (size_t i = 0; i < dims.size(); ++i) {
    int d = as<int>(dims[i], "waffleiron.dim_proj", src);
    any3 = any3 || d == 3;
    WAFFLE_CHECK(d >= 0 && d <= 3, src, ": waffleiron.dim_proj value ", d,
                 " unknown (3/2/1 = project along z/y/x, 0 = range image)");
    Projection p;
    p.kind = d == 3 ? Projection::AlongZ : d == 2 ? Projection::AlongY : d == 1 ? Projection::AlongX : Projection::Range;
    WAFFLE_CHECK(grids[i].IsSequence() && grids[i].size() == 2, src, ": waffleiron.grids_size[", i,
                 "] must be [rows, cols]");
    p.grid_h = as<int64_t>(grids[i][0], "waffleiron.grids_size", src);
    p.grid_w = as<int64_t>(grids[i][1], "waffleiron.grids_size", src);
    WAFFLE_CHECK(p.grid_h > 0 && p.grid_w > 0, src, ": grid sizes must be positive");
    c.projections.push_back(p);
  }
  if (wi["range_image"]) {
    auto r = wi["range_image"];
    optional(r, "height", "waffleiron.range_image.", src, c.range_image.height);
    optional(r, "width", "waffleiron.range_image.", src, c.range_image.width);
    optional(r, "fov_up", "waffleiron.range_image.", src, c.range_image.fov_up_deg);
    optional(r, "fov_down", "waffleiron.range_image.", src, c.range_image.fov_down_deg);
  }
  WAFFLE_CHECK(c.range_image.height > 0 && c.range_image.width > 0 &&
                   c.range_image.fov_up_deg > c.range_image.fov_down_deg,
               src, ": waffleiron.range_image needs positive height/width and fov_up > fov_down");
  for (auto& p : c.projections)
    WAFFLE_CHECK(p.kind != Projection::Range || c.range_image.height * c.range_image.width <= p.cells(),
                 src, ": the range image ", c.range_image.height, "x", c.range_image.width,
                 " does not fit the range grid ", p.grid_h, "x", p.grid_w,
                 any3 ? "" : "; dim_proj has no 3: a valeoai WaffleIron file writes 2/1/0 for along z/y/x, "
                             "waffle reads 3/2/1 (add 1 to each)");
  optional(wi, "drop", "waffleiron.", src, c.drop);
  optional(wi, "layer_norm", "waffleiron.", src, c.layer_norm);
  WAFFLE_CHECK(c.drop >= 0 && c.drop < 1, src, ": waffleiron.drop must be in [0, 1)");
  c.arch = c.has_range() ? Arch::WaffleAndRange : Arch::WaffleIron;
  if (root["arch"]) {
    std::string a = as<std::string>(root["arch"], "arch", src);
    WAFFLE_CHECK(a == "waffleandrange" || a == "waffleiron", src, ": arch '", a,
                 "' unknown (waffleandrange or waffleiron)");
    c.arch = a == "waffleandrange" ? Arch::WaffleAndRange : Arch::WaffleIron;
  }
  auto& t = c.train;
  if (auto dl = root["dataloader"]) {
    optional(dl, "batch_size", "dataloader.", src, t.batch_size);
    optional(dl, "max_points", "dataloader.", src, t.max_points);
    optional(dl, "num_workers", "dataloader.", src, t.num_workers);
  }
  if (auto o = root["optim"]) {
    optional(o, "lr", "optim.", src, t.lr);
    optional(o, "weight_decay", "optim.", src, t.weight_decay);
  }
  if (auto s = root["scheduler"]) {
    optional(s, "min_lr", "scheduler.", src, t.min_lr);
    optional(s, "max_epoch", "scheduler.", src, t.max_epoch);
    optional(s, "epoch_warmup", "scheduler.", src, t.epoch_warmup);
  }
  if (auto l = root["loss"]) optional(l, "lovasz", "loss.", src, t.lovasz);
  if (auto a = root["augmentations"]) optional(a, "instance_cutmix", "augmentations.", src, t.instance_cutmix);
  return c;
}

ModelConfig load_model_config(const std::string& path) {
  std::ifstream f(path);
  WAFFLE_CHECK(f.good(), "cannot open config '", path, "' (give the YAML file of the model, e.g. configs/"
                         "WaffleAndRange-48-256__kitti.yaml)");
  std::stringstream ss;
  ss << f.rdbuf();
  return parse_model_config(ss.str(), path);
}

}  // namespace waffle
