// Scene-mixing training augmentations of SemanticKITTI scans: instance CutMix and PolarMix, as
// the authors' WaffleIron code applies them when its config says `instance_cutmix: True`
// (valeoai/WaffleIron, datasets/semantic_kitti.py at commit 1790897f: classes InstanceCutMix
// and PolarMix, called from SemanticKITTI.load_pc). Both act on the raw labelled scan, before
// the features, voxels, crops and the other augmentations (the authors' order):
//   PolarMix (first)   another training scan, drawn uniformly (itself included):
//     scene level      with probability 1/2, the points of the current scan whose azimuth
//                      atan2(y, x) lies in the open half-turn (s, s + pi) (mod 2 pi),
//                      s ~ U(-pi, pi), are replaced by the other scan's points of that sector;
//     instance level   the other scan's points of the mixed classes are appended three times:
//                      as they are and rotated about z by two angles ~ U(-pi, pi).
//   CutMix (second)    from a bank of instances cut out of the training scans (all points of
//                      one raw label value -- semantic id and instance id, the upper 16 bits --
//                      of a mixed class, more than 5 points; centred: x, y mean 0, z min 0),
//                      for each class U{0..39} instances drawn with replacement are pasted, each
//                      flipped on x or y, rotated about z by U(-pi, pi), scaled by
//                      1 + U(-0.1, 0.1) and set down on a distinct surface point (road,
//                      parking, sidewalk): a random point of a random occupied 1 m voxel.
// Classes are training ids; the authors' list is 1 bicycle, 2 motorcycle, 4 other-vehicle,
// 5 person, 6 bicyclist, for both. Our deviations: the bank is built in memory from the
// training set when training starts (they save it to /tmp once), bounded by a point budget
// (see build_instance_bank); a class without any instance in the bank is skipped (their code
// would fail); the azimuth test runs in double (theirs in float32: points within ~1e-7 rad of
// a sector edge may fall the other way).
// Determinism: every draw comes from the Generator passed in, in a fixed order.
// Shapes: points [n, 4] rows (x, y, z, intensity), labels [n] training ids (255 ignored).
// SemanticKITTI only (instance ids come from its label files); the authors' nuScenes code
// refuses the option, and so does our trainer.
#pragma once
#include <array>
#include <cstdint>
#include <functional>
#include <string>
#include <vector>

#include "model/dataset.h"

namespace waffle {
class Generator;
}

namespace waffle::model {

struct MixConfig {
  bool cutmix = false, polarmix = false;
  std::vector<int> classes{1, 2, 4, 5, 6};  // mixed classes (both operations)
  std::vector<int> surface{8, 9, 10};       // CutMix: where instances are set down
  int max_per_class = 40;                   // CutMix: U{0..max_per_class-1} per class
  int64_t min_points = 6;                   // bank: instances with at least this many points
  double placement_voxel = 1.0;             // CutMix: one candidate per occupied voxel
  double swap_probability = 0.5;            // PolarMix scene level
  int rotated_copies = 2;                   // PolarMix instance level
  int64_t bank_max_points = int64_t(1) << 25;  // 32 Mi points = 512 MiB of float32 x 4

  bool any() const { return cutmix || polarmix; }
  // "none", "cutmix", "polarmix" or "cutmix+polarmix".
  std::string mode() const;
  void set_mode(const std::string& mode);  // the above or "both"; throws on anything else
};

// Instances of the mixed classes, points centred as above.
struct InstanceBank {
  struct Instance {
    int64_t offset = 0, size = 0;  // rows of `points`
    int64_t scan = 0;              // dataset index it was cut from
    uint32_t raw = 0;              // its raw label value (instance << 16 | semantic id)
  };
  std::vector<int> classes;                     // MixConfig::classes
  std::vector<std::vector<Instance>> by_class;  // [class slot]: by scan, then raw value
  std::vector<float> points;                    // [total, 4]
  int64_t scans_read = 0;
  int64_t dropped = 0;  // instances left out to stay within the point budget

  int64_t instances() const;
  int64_t total_points() const { return int64_t(points.size() / 4); }
  const float* instance_points(const Instance& in) const { return points.data() + 4 * in.offset; }
};

// The instances of one scan (the authors' cut()): for each mixed class, in class order, each
// distinct raw label value among its points, ascending, with at least min_points points.
struct CutInstance {
  int cls = 0;
  uint32_t raw = 0;
  std::vector<float> points;  // [m, 4] centred
};
std::vector<CutInstance> cut_instances(const float* points, const uint32_t* raw, const uint8_t* labels,
                                       int64_t n, const MixConfig& cfg);

// The bank of a SemanticKITTI training set, read with `threads` threads. Above the point
// budget, a deterministic subset is kept: in the order of a hash of (scan name, raw value),
// the first instances whose points fit (the same bank whatever the threads or reading order).
// `progress` (optional) is called with the number of scans read so far.
InstanceBank build_instance_bank(const Dataset& ds, const MixConfig& cfg, int threads = 1,
                                 const std::function<void(int64_t)>& progress = nullptr);
// The hash used for the budget (exposed for tests).
uint64_t instance_key(const std::string& scan_name, uint32_t raw);

// What a mix did (for tests and statistics).
struct PolarMixInfo {
  bool swapped = false;
  double sector = 0;         // s: the swapped sector is (s, s + pi)
  int64_t kept = 0;          // rows [0, kept): the current scan's points outside the sector, in order
  int64_t swapped_in = 0;    // rows [kept, kept + swapped_in): the other scan's points inside it
  int64_t instance_points = 0;  // points of the mixed classes in the other scan (per copy)
  std::vector<double> angles;   // the rotation of each extra copy
};
struct PastedInstance {
  int cls = 0;
  int64_t bank_index = 0;       // into bank.by_class[slot of cls]
  int64_t begin = 0, end = 0;   // rows of the mixed scan
  std::array<float, 3> at{};    // the surface point it was set down on
  int flip_axis = 0;            // 0: x negated, 1: y
  double angle = 0, scale = 1;
};

// In place on `scan`; `other` is the second scan (not modified).
void polarmix(LabeledScan& scan, const LabeledScan& other, const MixConfig& cfg, Generator& gen,
              PolarMixInfo* info = nullptr);
void instance_cutmix(LabeledScan& scan, const InstanceBank& bank, const MixConfig& cfg, Generator& gen,
                     std::vector<PastedInstance>* info = nullptr);
// The loader's entry: PolarMix with a scan of `ds` drawn from `gen`, then CutMix (each if on).
void mix_scan(LabeledScan& scan, const Dataset& ds, const InstanceBank* bank, const MixConfig& cfg,
              Generator& gen);

}  // namespace waffle::model
