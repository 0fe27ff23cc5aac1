// Training augmentations of one voxelized scan (SPEC section 5), as the authors' YAML
// `augmentations` section lists them, in its order.
// A scan is seen in the authors' 8-column layout: columns 0-2 are the coordinates (xyz [N, 3]
// rows: what voxels, crops, cells and neighbours use), columns 3-7 the network features
// (features [5, N] channel-major: intensity, x, y, z, radius). Coordinates and features start
// equal but are augmented separately, as in the authors' code:
//   rotation [[2, 6]]       rotation of the coordinates about z by U(-pi, pi) (2; 1 / 0: about
//                           y / x), and a separate rotation of the (x, y) feature channels (6)
//   flip_xy                 with probability 2/3, negate coordinate x or y (one, at random)
//   scale [[4,5,6,7], 0.1]  multiply those columns (x, y, z, radius features) by 1 + U(-0.1, 0.1)
// Every operation takes its own draws from the generator, so a sample's augmentation is a
// function of its generator's seed only.
// Scene mixing (model/mix.h; SemanticKITTI only), applied by the loader to the raw scan before
// all of the above:
//   instance_cutmix: True   instance CutMix and PolarMix, as the authors' flag ("Will apply
//                           Cutmix *and* Polarmix")
//   polarmix: False / True  (our extension) drop PolarMix from the above / PolarMix alone
//   instance_classes: [...] (our extension) the training ids mixed; default the authors'
//                           [1, 2, 4, 5, 6] (bicycle, motorcycle, other-vehicle, person, bicyclist)
#pragma once
#include <cstdint>
#include <string>
#include <vector>

#include "engine/random.h"
#include "model/mix.h"

namespace waffle::model {

struct AugmentOp {
  enum Kind { Rotate, Flip, Scale } kind = Rotate;
  int col_a = 0, col_b = 1;  // Rotate: the two columns rotated
  std::vector<int> cols;     // Scale: the columns scaled
  double range = 0.0;        // Rotate: angle in U(-range, range); Scale: 1 + U(-range, range)
};

struct AugmentConfig {
  std::vector<AugmentOp> ops;
  MixConfig mix;  // off unless the YAML asks for it
  bool empty() const { return ops.empty() && !mix.any(); }
  // SPEC section 5: rotation [2, 6], flip_xy, scale [4, 5, 6, 7] by 0.1.
  static AugmentConfig recipe();
  // The `augmentations` section of an authors' YAML (none / null: no augmentation);
  // instance_cutmix, polarmix and instance_classes are read into `mix`, not into ops.
  static AugmentConfig from_yaml(const std::string& yaml_text, const std::string& source);
  bool from_config = false;  // the YAML had an `augmentations` key (even if empty)
};

// The ops (not the mixing): xyz [n, 3] rows and features [5, n] channel-major, in place.
void augment_scan(std::vector<float>& xyz, std::vector<float>& features, int64_t n,
                  const AugmentConfig& cfg, Generator& gen);

}  // namespace waffle::model
