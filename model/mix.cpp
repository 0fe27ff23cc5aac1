// PolarMix and instance CutMix of one labelled scan (see model/mix.h), following valeoai/
// WaffleIron datasets/semantic_kitti.py (commit 1790897f): PolarMix.__call__ and
// InstanceCutMix.mix, with their random draws in their order. Rotations are computed in double
// and rounded once to float32 (as model/augment.cpp); a rotation by theta maps a row [x y] to
// [x y] @ [[cos, sin], [-sin, cos]], the authors' tr.Rotation.
#include "model/mix.h"

#include <algorithm>
#include <cmath>

#include "engine/error.h"
#include "engine/random.h"
#include "model/preprocess.h"

namespace waffle::model {
namespace {

constexpr double kPi = 3.14159265358979323846;

// U{0..k-1}, a portable draw (the distribution objects of the standard library are not).
int64_t randint(Generator& gen, int64_t k) { return int64_t(gen.next_u64() % uint64_t(k)); }

// The authors' test: ((atan2(y, x) - s) mod 2 pi) in the open interval (0, pi).
bool in_sector(float x, float y, double s) {
  double t = std::fmod(std::atan2(double(y), double(x)) - s, 2 * kPi);
  if (t < 0) t += 2 * kPi;
  return t > 0 && t < kPi;
}

void rotate_z(float* p, int64_t n, double theta) {  // rows of 4
  const double c = std::cos(theta), s = std::sin(theta);
  for (int64_t i = 0; i < n; ++i) {
    const double x = p[4 * i], y = p[4 * i + 1];
    p[4 * i] = float(x * c - y * s);
    p[4 * i + 1] = float(x * s + y * c);
  }
}

void append_rows(LabeledScan& dst, const LabeledScan& src, int64_t i) {
  dst.points.insert(dst.points.end(), src.points.begin() + 4 * i, src.points.begin() + 4 * i + 4);
  dst.labels.push_back(src.labels[size_t(i)]);
}

void check_scan(const LabeledScan& s, const char* op, const char* which) {
  WAFFLE_CHECK(s.points.size() == 4 * s.labels.size(), op, ": the ", which, " scan has ", s.points.size(),
               " point values for ", s.labels.size(), " labels (expected 4 per point: x, y, z, intensity)");
}

bool contains(const std::vector<int>& v, int x) { return std::find(v.begin(), v.end(), x) != v.end(); }

}  // namespace

std::string MixConfig::mode() const {
  if (cutmix && polarmix) return "cutmix+polarmix";
  return cutmix ? "cutmix" : polarmix ? "polarmix" : "none";
}

void MixConfig::set_mode(const std::string& m) {
  if (m == "none") cutmix = polarmix = false;
  else if (m == "cutmix") cutmix = true, polarmix = false;
  else if (m == "polarmix") cutmix = false, polarmix = true;
  else if (m == "both" || m == "cutmix+polarmix") cutmix = polarmix = true;
  else
    throw Error(str("mix mode '", m, "' unknown: none, cutmix, polarmix or both (instance CutMix and PolarMix, "
                    "what the authors' instance_cutmix: True does)"));
}

int64_t InstanceBank::instances() const {
  int64_t n = 0;
  for (const auto& c : by_class) n += int64_t(c.size());
  return n;
}

void polarmix(LabeledScan& scan, const LabeledScan& other, const MixConfig& cfg, Generator& gen,
              PolarMixInfo* info) {
  check_scan(scan, "polarmix", "current");
  check_scan(other, "polarmix", "other");
  PolarMixInfo inf;
  LabeledScan out;
  if (gen.uniform() < cfg.swap_probability) {  // scene level
    inf.swapped = true;
    inf.sector = gen.uniform(-kPi, kPi);
    out.points.reserve(scan.points.size());
    out.labels.reserve(scan.labels.size());
    for (int64_t i = 0; i < scan.size(); ++i)
      if (!in_sector(scan.points[size_t(4 * i)], scan.points[size_t(4 * i + 1)], inf.sector)) append_rows(out, scan, i);
    inf.kept = out.size();
    for (int64_t i = 0; i < other.size(); ++i)
      if (in_sector(other.points[size_t(4 * i)], other.points[size_t(4 * i + 1)], inf.sector)) append_rows(out, other, i);
    inf.swapped_in = out.size() - inf.kept;
  } else {
    out = std::move(scan);
    inf.kept = out.size();
  }
  // Instance level: the other scan's points of the mixed classes (from the whole scan, as the
  // authors', also those already swapped in), then rotated copies.
  LabeledScan sel;
  for (int64_t i = 0; i < other.size(); ++i)
    if (contains(cfg.classes, other.labels[size_t(i)])) append_rows(sel, other, i);
  inf.instance_points = sel.size();
  if (sel.size() > 0) {
    const size_t base = out.points.size();
    out.points.resize(base + sel.points.size() * size_t(1 + cfg.rotated_copies));
    for (int c = 0; c <= cfg.rotated_copies; ++c) {
      float* dst = out.points.data() + base + size_t(c) * sel.points.size();
      std::copy(sel.points.begin(), sel.points.end(), dst);
      if (c > 0) {
        inf.angles.push_back(gen.uniform(-kPi, kPi));
        rotate_z(dst, sel.size(), inf.angles.back());
      }
      out.labels.insert(out.labels.end(), sel.labels.begin(), sel.labels.end());
    }
  }
  scan = std::move(out);
  if (info) *info = std::move(inf);
}

void instance_cutmix(LabeledScan& scan, const InstanceBank& bank, const MixConfig& cfg, Generator& gen,
                     std::vector<PastedInstance>* info) {
  check_scan(scan, "instance_cutmix", "current");
  WAFFLE_CHECK(bank.classes == cfg.classes && bank.by_class.size() == cfg.classes.size(), "instance_cutmix: the "
               "bank holds other classes than the mix config names (build the bank with the same MixConfig)");
  WAFFLE_CHECK(cfg.max_per_class >= 1, "instance_cutmix: max_per_class ", cfg.max_per_class, " must be >= 1");
  if (info) info->clear();
  const int64_t n = scan.size();
  // Candidate places: one random point per occupied 1 m voxel, on a surface class, shuffled.
  std::vector<int64_t> where;
  if (n > 0) {
    for (int64_t v : voxelize_random(scan.points.data(), n, 4, cfg.placement_voxel, gen))
      if (contains(cfg.surface, scan.labels[size_t(v)])) where.push_back(v);
  }
  for (int64_t i = int64_t(where.size()) - 1; i > 0; --i) std::swap(where[size_t(i)], where[size_t(randint(gen, i + 1))]);
  int64_t used = 0;
  for (size_t slot = 0; slot < cfg.classes.size(); ++slot) {
    const int cls = cfg.classes[slot];
    const auto& insts = bank.by_class[slot];
    const int64_t nb = std::min<int64_t>(randint(gen, cfg.max_per_class), int64_t(where.size()) - used);
    if (insts.empty() || nb <= 0) continue;  // a class the bank has no instance of: nothing to paste
    std::vector<int64_t> which(static_cast<size_t>(nb));
    for (int64_t& w : which) w = randint(gen, int64_t(insts.size()));
    for (int64_t w : which) {
      const InstanceBank::Instance& in = insts[size_t(w)];
      const float* at = scan.points.data() + 4 * where[size_t(used++)];
      const float ax = at[0], ay = at[1], az = at[2];
      PastedInstance p;
      p.cls = cls;
      p.bank_index = w;
      p.at = {ax, ay, az};
      p.begin = scan.size();
      const size_t base = scan.points.size();
      scan.points.insert(scan.points.end(), bank.instance_points(in), bank.instance_points(in) + 4 * in.size);
      float* obj = scan.points.data() + base;  // (re-read: `at` may dangle after the insert)
      p.flip_axis = int(randint(gen, 2));
      for (int64_t i = 0; i < in.size; ++i) obj[4 * i + p.flip_axis] = -obj[4 * i + p.flip_axis];
      p.angle = gen.uniform(-kPi, kPi);
      rotate_z(obj, in.size, p.angle);
      const float f = float(1.0 + gen.uniform(-0.1, 0.1));
      p.scale = f;
      for (int64_t i = 0; i < in.size; ++i) {
        obj[4 * i] = obj[4 * i] * f + ax;
        obj[4 * i + 1] = obj[4 * i + 1] * f + ay;
        obj[4 * i + 2] = obj[4 * i + 2] * f + az;
      }
      scan.labels.insert(scan.labels.end(), size_t(in.size), uint8_t(cls));
      p.end = scan.size();
      if (info) info->push_back(p);
    }
  }
}

void mix_scan(LabeledScan& scan, const Dataset& ds, const InstanceBank* bank, const MixConfig& cfg,
              Generator& gen) {
  if (!cfg.any()) return;
  WAFFLE_CHECK(ds.kind() == DatasetKind::SemanticKitti, "instance CutMix / PolarMix are implemented for "
               "SemanticKITTI only (instances come from its label files; the authors' nuScenes code refuses them "
               "too): set augmentations.instance_cutmix: False or pass --mix none");
  if (cfg.polarmix) {
    WAFFLE_CHECK(!ds.empty(), "polarmix: the dataset has no scan to mix with");
    const LabeledScan other = ds.load(randint(gen, ds.size()));
    polarmix(scan, other, cfg, gen);
  }
  if (cfg.cutmix) {
    WAFFLE_CHECK(bank != nullptr, "instance CutMix: no instance bank was given (build_instance_bank)");
    instance_cutmix(scan, *bank, cfg, gen);
  }
}

}  // namespace waffle::model
