// The model configuration, read from the authors' YAML files (SPEC section 4):
// waffleiron.{nb_channels, depth, fov_xyz, dim_proj, grids_size, drop}, classif.nb_class,
// embedding.{input_feat, size_input, neighbors, voxel_size}, and the training keys.
// dim_proj: 3 / 2 / 1 = project along z / y / x, 0 = the range image. fov_xyz rows may carry
// a 4th value, ignored. Our optional extensions (never in the authors' files):
//   waffleiron.range_image: {height, width, fov_up, fov_down}  (degrees; defaults 32, 1024,
//       +10, -30 -- the released WaffleAndRange code's values, which its checkpoints used)
//   waffleiron.layer_norm: true   (LayerNorm over channels instead of BatchNorm)
//   arch: waffleandrange | waffleiron  (default: waffleandrange iff a range projection exists)
#pragma once
#include <array>
#include <cstdint>
#include <string>
#include <vector>

namespace waffle {

enum class Arch { WaffleAndRange, WaffleIron };
const char* arch_name(Arch a);

struct Projection {
  enum Kind { AlongZ, AlongY, AlongX, Range } kind = AlongZ;
  int64_t grid_h = 1, grid_w = 1;  // the grid the spatial mix convolves
  int64_t cells() const { return grid_h * grid_w; }
};
const char* projection_name(Projection::Kind k);

struct RangeImage {  // how range cells are computed (separate from the range grid's shape)
  int64_t height = 32, width = 1024;
  double fov_up_deg = 10.0, fov_down_deg = -30.0;
};

struct TrainConfig {  // SPEC section 5; read from the YAML, defaults as the authors'
  int64_t batch_size = 1, max_points = 20000, num_workers = 4;
  double lr = 2e-3, weight_decay = 3e-3, min_lr = 1e-5, lovasz = 1.0;
  int64_t max_epoch = 45, epoch_warmup = 4;
  bool instance_cutmix = false;
};

struct ModelConfig {
  Arch arch = Arch::WaffleAndRange;
  int64_t channels = 256, depth = 48, classes = 19, size_input = 5, neighbors = 16;
  double voxel_size = 0.1;
  std::array<double, 3> fov_lo{-50, -50, -3}, fov_hi{50, 50, 2};
  std::vector<Projection> projections;
  RangeImage range_image;
  double drop = 0.0;
  bool layer_norm = false;
  TrainConfig train;
  std::string yaml;  // the text it was read from (stored in our weight files)

  bool has_range() const;
};

// Throws waffle::Error naming `source` and the offending key on anything malformed.
ModelConfig parse_model_config(const std::string& yaml_text, const std::string& source);
ModelConfig load_model_config(const std::string& path);

}  // namespace waffle
