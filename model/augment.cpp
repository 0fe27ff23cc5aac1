// Training augmentations (see model/augment.h). Rotations are computed in double and rounded
// once to float32, as numpy does for the authors' float32 array times a float64 matrix.
#include "model/augment.h"

#include <yaml-cpp/yaml.h>

#include <cmath>

#include "engine/error.h"

namespace waffle::model {
namespace {

constexpr double kPi = 3.14159265358979323846;

AugmentOp rotation(int dim, const std::string& src) {
  AugmentOp op;
  op.kind = AugmentOp::Rotate;
  op.range = kPi;
  switch (dim) {  // the authors' Rotation(dim): 2 about z, 1 about y, 0 about x, 6 = features x, y
    case 2: op.col_a = 0, op.col_b = 1; break;
    case 1: op.col_a = 0, op.col_b = 2; break;
    case 0: op.col_a = 1, op.col_b = 2; break;
    case 6: op.col_a = 4, op.col_b = 5; break;
    default:
      throw Error(str(src, ": augmentations.rotation dimension ", dim,
                      " unknown (2 / 1 / 0: coordinates about z / y / x; 6: the x, y feature channels)"));
  }
  return op;
}

// Column c of the 8-column view of point i.
float& column(std::vector<float>& xyz, std::vector<float>& feats, int64_t n, int c, int64_t i) {
  return c < 3 ? xyz[size_t(3 * i + c)] : feats[size_t((c - 3) * n + i)];
}

}  // namespace

AugmentConfig AugmentConfig::recipe() {
  AugmentConfig c;
  c.ops.push_back(rotation(2, "recipe"));
  c.ops.push_back(rotation(6, "recipe"));
  AugmentOp flip;
  flip.kind = AugmentOp::Flip;
  c.ops.push_back(flip);
  AugmentOp scale;
  scale.kind = AugmentOp::Scale;
  scale.cols = {4, 5, 6, 7};
  scale.range = 0.1;
  c.ops.push_back(scale);
  return c;
}

AugmentConfig AugmentConfig::from_yaml(const std::string& text, const std::string& src) {
  AugmentConfig c;
  YAML::Node root;
  try {
    root = YAML::Load(text);
  } catch (const YAML::Exception& e) {
    throw Error(str(src, ": not valid YAML (", e.what(), ")"));
  }
  YAML::Node aug = root.IsMap() ? root["augmentations"] : YAML::Node();
  c.from_config = bool(aug);
  if (!aug || aug.IsNull()) return c;
  WAFFLE_CHECK(aug.IsMap(), src, ": 'augmentations' must be a mapping (rotation, flip_xy, scale, ...)");
  bool polarmix_key = false;
  try {
    for (const auto& kv : aug) {  // yaml-cpp keeps the file's key order
      const std::string key = kv.first.as<std::string>();
      const YAML::Node v = kv.second;
      if (key == "rotation") {
        WAFFLE_CHECK(v.IsSequence() && v.size() >= 1 && v[0].IsSequence(), src,
                     ": augmentations.rotation must be [[dims...]], e.g. [[2, 6]]");
        for (const auto& d : v[0]) c.ops.push_back(rotation(d.as<int>(), src));
      } else if (key == "flip_xy") {
        AugmentOp op;
        op.kind = AugmentOp::Flip;
        c.ops.push_back(op);
      } else if (key == "scale") {
        WAFFLE_CHECK(v.IsSequence() && v.size() == 2 && v[0].IsSequence(), src,
                     ": augmentations.scale must be [[columns...], range], e.g. [[4, 5, 6, 7], 0.1]");
        AugmentOp op;
        op.kind = AugmentOp::Scale;
        for (const auto& d : v[0]) {
          int col = d.as<int>();
          WAFFLE_CHECK(col >= 0 && col < 8, src, ": augmentations.scale column ", col,
                       " outside 0..7 (0-2 coordinates, 3 intensity, 4-6 xyz features, 7 radius)");
          op.cols.push_back(col);
        }
        op.range = v[1].as<double>();
        WAFFLE_CHECK(op.range >= 0 && op.range < 1, src, ": augmentations.scale range ", op.range,
                     " must be in [0, 1)");
        c.ops.push_back(op);
      } else if (key == "instance_cutmix") {
        c.mix.cutmix = !v.IsNull() && v.as<bool>();
      } else if (key == "polarmix") {
        polarmix_key = true;
        c.mix.polarmix = !v.IsNull() && v.as<bool>();
      } else if (key == "instance_classes") {
        WAFFLE_CHECK(v.IsSequence() && v.size() >= 1, src, ": augmentations.instance_classes must be a list of "
                     "training ids, e.g. [1, 2, 4, 5, 6]");
        c.mix.classes.clear();
        for (const auto& d : v) {
          const int cls = d.as<int>();
          WAFFLE_CHECK(cls >= 0 && cls < 255, src, ": augmentations.instance_classes entry ", cls,
                       " is not a training id (0..254)");
          c.mix.classes.push_back(cls);
        }
      } else {
        throw Error(str(src, ": augmentations.", key, " unknown (rotation, flip_xy, scale, instance_cutmix, "
                        "polarmix, instance_classes)"));
      }
    }
    // The authors' instance_cutmix: True means CutMix and PolarMix; `polarmix` overrides.
    if (c.mix.cutmix && !polarmix_key) c.mix.polarmix = true;
  } catch (const YAML::Exception& e) {
    throw Error(str(src, ": malformed 'augmentations' section (", e.what(), ")"));
  }
  return c;
}

void augment_scan(std::vector<float>& xyz, std::vector<float>& feats, int64_t n, const AugmentConfig& cfg,
                  Generator& gen) {
  WAFFLE_CHECK(int64_t(xyz.size()) == 3 * n && int64_t(feats.size()) == 5 * n, "augment: ", n,
               " points need xyz of ", 3 * n, " and features of ", 5 * n, " values, got ", xyz.size(), " and ",
               feats.size());
  for (const AugmentOp& op : cfg.ops) {
    switch (op.kind) {
      case AugmentOp::Rotate: {
        // [a b] @ [[cos, sin], [-sin, cos]], the authors' convention.
        const double theta = gen.uniform(-op.range, op.range), c = std::cos(theta), s = std::sin(theta);
        for (int64_t i = 0; i < n; ++i) {
          float& a = column(xyz, feats, n, op.col_a, i);
          float& b = column(xyz, feats, n, op.col_b, i);
          const double x = a, y = b;
          a = float(x * c - y * s);
          b = float(x * s + y * c);
        }
        break;
      }
      case AugmentOp::Flip: {
        const bool apply = gen.uniform() < 2.0 / 3.0;
        const int axis = gen.uniform() < 0.5 ? 0 : 1;  // drawn either way: a fixed count of draws
        if (apply)
          for (int64_t i = 0; i < n; ++i) xyz[size_t(3 * i + axis)] = -xyz[size_t(3 * i + axis)];
        break;
      }
      case AugmentOp::Scale: {
        const float f = float(1.0 + gen.uniform(-op.range, op.range));
        for (int col : op.cols)
          for (int64_t i = 0; i < n; ++i) column(xyz, feats, n, col, i) *= f;
        break;
      }
    }
  }
}

}  // namespace waffle::model
