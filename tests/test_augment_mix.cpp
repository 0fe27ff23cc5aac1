// Instance CutMix and PolarMix (model/mix.h) on the real labelled SemanticKITTI scans of
// ../shared/data (sequences 00 and 07): the instance bank against an independent count of the
// label files' raw values, its point budget against a brute-force selection, the pasted
// instances' labels and geometry, PolarMix's swapped sector against a brute-force selection by
// azimuth (a cross-product test, not the implementation's atan2), the loader's determinism
// with the mixing on, and a tiny CPU training run that mixes and resumes bit for bit.
// These scans hold no instance of the authors' classes (bicycle, motorcycle, other-vehicle,
// person, bicyclist), so most tests mix car (0), truck (3) and motorcyclist (7) instead.
#include <gtest/gtest.h>

#include <algorithm>
#include <cmath>
#include <filesystem>
#include <fstream>
#include <map>
#include <set>
#include <tuple>

#include <unistd.h>

#include "io/label_io.h"
#include "io/point_cloud.h"
#include "io/safetensors.h"
#include "model/augment.h"
#include "model/loader.h"
#include "model/mix.h"
#include "model/trainer.h"

namespace waffle::model {
namespace {
namespace fs = std::filesystem;

constexpr double kPi = 3.14159265358979323846;

const io::LabelMap& label_map() {
  static io::LabelMap m = io::load_label_map(std::string(WAFFLE_SOURCE_DIR) + "/configs/semantic-kitti.yaml");
  return m;
}
std::string kitti_root() { return std::string(WAFFLE_SHARED_DATA) + "/semantickitti"; }
Dataset kitti(const std::vector<std::string>& seqs) { return open_semantickitti(kitti_root(), seqs, label_map()); }

MixConfig present_classes() {
  MixConfig m;
  m.cutmix = m.polarmix = true;
  m.classes = {0, 3, 7};
  return m;
}

// (class, scan, raw value) -> point count, counted directly from the label files.
std::map<std::tuple<int, int64_t, uint32_t>, int64_t> count_instances(const Dataset& ds, const std::vector<int>& cls,
                                                                    int64_t min_points) {
  std::map<std::tuple<int, int64_t, uint32_t>, int64_t> out;
  for (int64_t s = 0; s < ds.size(); ++s) {
    std::map<uint32_t, int64_t> per_value;
    for (uint32_t v : io::read_kitti_labels(ds.entry(s).label)) ++per_value[v];
    for (auto [v, n] : per_value) {
      const int learn = label_map().learning_map[v & 0xFFFF];
      const int train = learn - 1;  // 0 (unlabeled) -> -1
      if (n >= min_points && std::find(cls.begin(), cls.end(), train) != cls.end()) out[{train, s, v}] = n;
    }
  }
  return out;
}

// ---------------------------------------------------------------------------- bank
TEST(MixBank, FindsTheInstancesOfTheLabelFiles) {
  const Dataset ds = kitti({"00", "07"});
  const MixConfig cfg = present_classes();
  const InstanceBank bank = build_instance_bank(ds, cfg, 2);
  const auto expect = count_instances(ds, cfg.classes, 6);
  EXPECT_EQ(bank.scans_read, 4);
  EXPECT_EQ(bank.dropped, 0);
  ASSERT_EQ(bank.instances(), int64_t(expect.size()));
  EXPECT_GT(bank.instances(), 40);  // 12-13 cars and a motorcyclist per scan of 00, 14 cars and a truck in 07
  std::map<std::tuple<int, int64_t, uint32_t>, int64_t> got;
  for (size_t slot = 0; slot < bank.classes.size(); ++slot)
    for (const auto& in : bank.by_class[slot]) got[{bank.classes[slot], in.scan, in.raw}] = in.size;
  EXPECT_EQ(got, expect);
  // The motorcyclist of 00 (raw 255 = moving-motorcyclist, instance 1) and the truck of 07.
  EXPECT_EQ(bank.by_class[2].size(), 3u);
  EXPECT_EQ(bank.by_class[1].size(), 1u);
  // Each instance is its scan's points of that raw value, moved: x, y by their mean, z by the minimum.
  for (size_t slot = 0; slot < bank.classes.size(); ++slot)
    for (const auto& in : bank.by_class[slot]) {
      const io::PointCloud pc = io::read_kitti_bin(ds.entry(in.scan).scan);
      const auto raw = io::read_kitti_labels(ds.entry(in.scan).label);
      std::vector<int64_t> idx;
      for (size_t i = 0; i < raw.size(); ++i)
        if (raw[i] == in.raw) idx.push_back(int64_t(i));
      ASSERT_EQ(int64_t(idx.size()), in.size);
      double mx = 0, my = 0;
      float zmin = 1e9f;
      for (int64_t i : idx) {
        mx += pc.data[size_t(4 * i)] / double(idx.size());
        my += pc.data[size_t(4 * i + 1)] / double(idx.size());
        zmin = std::min(zmin, pc.data[size_t(4 * i + 2)]);
      }
      const float* b = bank.instance_points(in);
      float bz = 1e9f;
      for (size_t k = 0; k < idx.size(); ++k) {
        const float* p = &pc.data[size_t(4 * idx[k])];
        ASSERT_NEAR(p[0] - b[4 * k], mx, 1e-5 * (1 + std::abs(mx)));
        ASSERT_NEAR(p[1] - b[4 * k + 1], my, 1e-5 * (1 + std::abs(my)));
        ASSERT_NEAR(p[2] - b[4 * k + 2], zmin, 1e-6 * (1 + std::abs(zmin)));
        ASSERT_EQ(p[3], b[4 * k + 3]);
        bz = std::min(bz, b[4 * k + 2]);
      }
      EXPECT_EQ(bz, 0.0f);
    }
  // The same bank whatever the threads.
  const InstanceBank one = build_instance_bank(ds, cfg, 1);
  EXPECT_EQ(one.points, bank.points);
  // The authors' classes: none in these scans, by the direct count too.
  MixConfig authors;
  EXPECT_EQ(count_instances(ds, authors.classes, 6).size(), 0u);
  EXPECT_EQ(build_instance_bank(ds, authors, 2).instances(), 0);
  // nuScenes has no instance ids.
  Dataset nusc(DatasetKind::Nuscenes, {}, io::LabelMap{});
  EXPECT_THROW(build_instance_bank(nusc, cfg, 1), Error);
}

TEST(MixBank, PointBudgetKeepsTheSmallestKeysThatFit) {
  const Dataset ds = kitti({"00", "07"});
  MixConfig cfg = present_classes();
  const InstanceBank full = build_instance_bank(ds, cfg, 1);
  cfg.bank_max_points = full.total_points() / 3;
  // Brute force: every instance by key; the longest prefix within the budget.
  std::vector<std::tuple<uint64_t, int64_t, uint32_t, int64_t>> all;
  for (const auto& c : full.by_class)
    for (const auto& in : c) all.emplace_back(instance_key(ds.entry(in.scan).name, in.raw), in.scan, in.raw, in.size);
  std::sort(all.begin(), all.end());
  std::set<std::pair<int64_t, uint32_t>> expect;
  int64_t sum = 0;
  for (const auto& [key, scan, raw, size] : all) {
    if (sum + size > cfg.bank_max_points) break;
    sum += size;
    expect.insert({scan, raw});
  }
  ASSERT_GT(expect.size(), 0u);
  ASSERT_LT(expect.size(), all.size());
  for (int threads : {1, 3}) {
    const InstanceBank b = build_instance_bank(ds, cfg, threads);
    std::set<std::pair<int64_t, uint32_t>> got;
    for (const auto& c : b.by_class)
      for (const auto& in : c) got.insert({in.scan, in.raw});
    EXPECT_EQ(got, expect) << threads << " threads";
    EXPECT_EQ(b.total_points(), sum);
    EXPECT_EQ(b.dropped, int64_t(all.size() - expect.size()));
  }
}

// ---------------------------------------------------------------------------- CutMix
TEST(MixCutMix, PastedInstancesKeepTheirLabelsAndShape) {
  const Dataset ds = kitti({"00", "07"});
  MixConfig cfg = present_classes();
  cfg.polarmix = false;
  const InstanceBank bank = build_instance_bank(ds, cfg, 2);
  const LabeledScan orig = ds.load(0);
  std::set<std::tuple<float, float, float>> surface;  // the scan's road, parking, sidewalk points
  for (int64_t i = 0; i < orig.size(); ++i)
    if (orig.labels[size_t(i)] >= 8 && orig.labels[size_t(i)] <= 10)
      surface.insert({orig.points[size_t(4 * i)], orig.points[size_t(4 * i + 1)], orig.points[size_t(4 * i + 2)]});
  int64_t pasted_total = 0;
  for (uint64_t seed : {1u, 2u, 3u}) {
    LabeledScan s = orig;
    Generator g(seed);
    std::vector<PastedInstance> info;
    instance_cutmix(s, bank, cfg, g, &info);
    ASSERT_TRUE(std::equal(orig.points.begin(), orig.points.end(), s.points.begin()));  // the scan is kept
    ASSERT_TRUE(std::equal(orig.labels.begin(), orig.labels.end(), s.labels.begin()));
    ASSERT_FALSE(info.empty());
    int64_t row = orig.size();
    std::map<int, int> per_class;
    std::set<std::tuple<float, float, float>> places;
    for (const PastedInstance& p : info) {
      ++per_class[p.cls];
      ASSERT_EQ(p.begin, row);
      row = p.end;
      const size_t slot = size_t(std::find(cfg.classes.begin(), cfg.classes.end(), p.cls) - cfg.classes.begin());
      const auto& in = bank.by_class[slot][size_t(p.bank_index)];
      ASSERT_EQ(p.end - p.begin, in.size);
      EXPECT_TRUE(surface.count({p.at[0], p.at[1], p.at[2]})) << "set down on a surface point";
      EXPECT_TRUE(places.insert({p.at[0], p.at[1], p.at[2]}).second) << "one instance per place";
      for (int64_t r = p.begin; r < p.end; ++r) ASSERT_EQ(s.labels[size_t(r)], p.cls);
      // Relative to its place, the instance is the bank's scaled by one factor and moved by a
      // rotation about z composed with a reflection (the flip): z scales, and for every pair of
      // points the dot product scales by f^2 and the cross product by -f^2.
      const float* b = bank.instance_points(in);
      auto d = [&](int64_t k, int a) { return double(s.points[size_t(4 * (p.begin + k) + a)]) - p.at[size_t(a)]; };
      auto bnorm = [&](int64_t k) { return std::hypot(b[4 * k], b[4 * k + 1], b[4 * k + 2]); };
      int64_t top = 0;
      for (int64_t k = 0; k < in.size; ++k)
        if (bnorm(k) > bnorm(top)) top = k;
      ASSERT_GT(bnorm(top), 0.05);
      // The factor, from the norms (a rotation and a reflection keep them).
      const double f_est = std::hypot(d(top, 0), d(top, 1), d(top, 2)) / bnorm(top);
      EXPECT_NEAR(f_est, p.scale, 1e-4 / bnorm(top));
      const double f = p.scale;
      EXPECT_GE(f, 0.9 - 1e-6);
      EXPECT_LE(f, 1.1 + 1e-6);
      for (int64_t k = 0; k < in.size; ++k) {
        ASSERT_NEAR(d(k, 2), f * b[4 * k + 2], 1e-4);
        ASSERT_EQ(s.points[size_t(4 * (p.begin + k) + 3)], b[4 * k + 3]);  // intensity
        const double dot = d(k, 0) * d(top, 0) + d(k, 1) * d(top, 1);
        const double crs = d(top, 0) * d(k, 1) - d(top, 1) * d(k, 0);
        const double bdot = double(b[4 * k]) * b[4 * top] + double(b[4 * k + 1]) * b[4 * top + 1];
        const double bcrs = double(b[4 * top]) * b[4 * k + 1] - double(b[4 * top + 1]) * b[4 * k];
        ASSERT_NEAR(dot, f * f * bdot, 2e-4 * (1 + std::abs(bdot)));
        ASSERT_NEAR(crs, -f * f * bcrs, 2e-4 * (1 + std::abs(bcrs)));
      }
      pasted_total += in.size;
    }
    EXPECT_EQ(row, s.size());
    for (auto [c, n] : per_class) EXPECT_LE(n, cfg.max_per_class - 1) << "class " << c;
  }
  EXPECT_GT(pasted_total, 1000);
}

TEST(MixCutMix, PastedPointsReachTheSampleInsideTheFovWithTheirLabels) {
  const Dataset ds = kitti({"00", "07"});
  LoaderOptions o;
  o.max_points = 0;  // no crop: the pasted points stay
  o.augment = AugmentConfig::recipe();
  o.augment.mix = present_classes();
  o.augment.mix.polarmix = false;
  o.bank = std::make_shared<InstanceBank>(build_instance_bank(ds, o.augment.mix, 2));
  PreprocessConfig prep = PreprocessConfig::semantickitti();
  prep.box_lo = {-30, -30, -3};  // smaller than the scan: the crop has work to do
  prep.box_hi = {30, 30, 2};
  const uint64_t seed = 5;
  const Sample smp = make_sample(ds, 0, prep, o, seed);
  // The same mixing again, with its record.
  LabeledScan mixed = ds.load(0);
  const int64_t n0 = mixed.size();
  Generator mg(mix_seed(seed));
  std::vector<PastedInstance> info;
  instance_cutmix(mixed, *o.bank, o.augment.mix, mg, &info);
  int64_t pasted = 0;
  for (size_t i = 0; i < smp.scan.kept.size(); ++i) {
    const int64_t k = smp.scan.kept[i];
    ASSERT_LT(k, mixed.size());
    for (int a = 0; a < 3; ++a) {
      const float v = smp.scan.xyz[3 * i + size_t(a)];
      ASSERT_GT(v, prep.box_lo[size_t(a)]);
      ASSERT_LT(v, prep.box_hi[size_t(a)]);
    }
    ASSERT_EQ(smp.labels[i], mixed.labels[size_t(k)]);
    if (k < n0) continue;
    auto it = std::find_if(info.begin(), info.end(), [&](const PastedInstance& p) { return k >= p.begin && k < p.end; });
    ASSERT_NE(it, info.end());
    ASSERT_EQ(smp.labels[i], it->cls);
    ++pasted;
  }
  EXPECT_GT(pasted, 200);
}

// ---------------------------------------------------------------------------- PolarMix
// In the half-turn (s, s + pi) iff sin(phi - s) > 0, i.e. cross((cos s, sin s), (x, y)) > 0.
int side(float x, float y, double s) {
  const long double c = std::cos((long double)s), sn = std::sin((long double)s);
  const long double cross = c * y - sn * x, r = std::hypot((long double)x, (long double)y);
  if (std::abs(cross) <= 1e-9L * r) return 0;  // too close to an edge to call
  return cross > 0 ? 1 : -1;
}

TEST(MixPolarMix, SwappedSectorIsExactlyTheOtherScansSector) {
  const Dataset ds = kitti({"00", "07"});
  const LabeledScan a = ds.load(0), b = ds.load(3);
  MixConfig cfg = present_classes();
  cfg.swap_probability = 1.0;
  for (uint64_t seed : {10u, 11u, 12u, 13u}) {
    LabeledScan s = a;
    Generator g(seed);
    PolarMixInfo info;
    polarmix(s, b, cfg, g, &info);
    ASSERT_TRUE(info.swapped);
    std::vector<int64_t> keep_a, take_b, cls_b;
    for (int64_t i = 0; i < a.size(); ++i) {
      const int sd = side(a.points[size_t(4 * i)], a.points[size_t(4 * i + 1)], info.sector);
      ASSERT_NE(sd, 0) << "point on a sector edge: pick another seed";
      if (sd < 0) keep_a.push_back(i);
    }
    for (int64_t i = 0; i < b.size(); ++i) {
      const int sd = side(b.points[size_t(4 * i)], b.points[size_t(4 * i + 1)], info.sector);
      ASSERT_NE(sd, 0) << "point on a sector edge: pick another seed";
      if (sd > 0) take_b.push_back(i);
      const int l = b.labels[size_t(i)];
      if (l == 0 || l == 3 || l == 7) cls_b.push_back(i);
    }
    ASSERT_EQ(info.kept, int64_t(keep_a.size()));
    ASSERT_EQ(info.swapped_in, int64_t(take_b.size()));
    ASSERT_GT(keep_a.size(), 30000u);
    ASSERT_GT(take_b.size(), 30000u);
    auto row_is = [&](int64_t r, const LabeledScan& src, int64_t i) {
      return std::equal(src.points.begin() + 4 * i, src.points.begin() + 4 * i + 4, s.points.begin() + 4 * r) &&
             s.labels[size_t(r)] == src.labels[size_t(i)];
    };
    int64_t r = 0;
    for (int64_t i : keep_a) ASSERT_TRUE(row_is(r++, a, i));
    for (int64_t i : take_b) ASSERT_TRUE(row_is(r++, b, i));
    // Then the other scan's points of the mixed classes: as they are, and two copies rotated
    // about z by the recorded angles (checked through atan2 and the radius).
    ASSERT_EQ(info.instance_points, int64_t(cls_b.size()));
    ASSERT_EQ(info.angles.size(), 2u);
    ASSERT_EQ(s.size(), r + 3 * int64_t(cls_b.size()));
    for (int64_t i : cls_b) ASSERT_TRUE(row_is(r++, b, i));
    for (double ang : info.angles) {
      EXPECT_GE(ang, -kPi);
      EXPECT_LT(ang, kPi);
      for (int64_t i : cls_b) {
        const float* p = &b.points[size_t(4 * i)];
        const float* q = &s.points[size_t(4 * r)];
        const double r0 = std::hypot(p[0], p[1]);
        ASSERT_NEAR(std::hypot(q[0], q[1]), r0, 1e-5 * (1 + r0));
        ASSERT_EQ(q[2], p[2]);
        ASSERT_EQ(q[3], p[3]);
        ASSERT_EQ(s.labels[size_t(r)], b.labels[size_t(i)]);
        if (r0 > 1) {
          ASSERT_NEAR(std::remainder(std::atan2(q[1], q[0]) - std::atan2(p[1], p[0]) - ang, 2 * kPi), 0, 1e-5);
        }
        ++r;
      }
    }
  }
}

TEST(MixPolarMix, SwapsHalfOfTheTimeAndPastesOnlyWhatExists) {
  const Dataset ds = kitti({"00", "07"});
  const LabeledScan a = ds.load(0), b = ds.load(3);
  MixConfig cfg = present_classes();
  cfg.classes = {1};  // no bicycle in b: no instance level, no draws for it
  int swapped = 0;
  double sum = 0;
  const int trials = 200;
  for (int t = 0; t < trials; ++t) {
    LabeledScan s = a;
    Generator g(100 + t);
    PolarMixInfo info;
    polarmix(s, b, cfg, g, &info);
    EXPECT_EQ(info.instance_points, 0);
    EXPECT_TRUE(info.angles.empty());
    EXPECT_EQ(s.size(), info.kept + info.swapped_in);
    if (info.swapped) {
      ++swapped;
      sum += info.sector;
    } else {
      EXPECT_EQ(s.points, a.points);
    }
  }
  // p = 1/2: sd of the count 7.1; the sector U(-pi, pi): sd of the mean 1.81 / sqrt(100) = 0.18.
  EXPECT_NEAR(swapped, trials / 2, 30);
  EXPECT_NEAR(sum / swapped, 0.0, 0.75);
}

// ---------------------------------------------------------------------------- determinism
TEST(MixLoader, SameSeedSameBitsOtherSeedOtherSample) {
  const Dataset ds = kitti({"00", "07"});
  LoaderOptions o;
  o.max_points = 5000;
  o.augment = AugmentConfig::recipe();
  o.augment.mix = present_classes();
  o.bank = std::make_shared<InstanceBank>(build_instance_bank(ds, o.augment.mix, 2));
  const PreprocessConfig prep = PreprocessConfig::semantickitti();
  const Sample a = make_sample(ds, 1, prep, o, 77), b = make_sample(ds, 1, prep, o, 77),
               c = make_sample(ds, 1, prep, o, 78);
  EXPECT_EQ(a.scan.xyz, b.scan.xyz);
  EXPECT_EQ(a.scan.features, b.scan.features);
  EXPECT_EQ(a.scan.kept, b.scan.kept);
  EXPECT_EQ(a.labels, b.labels);
  EXPECT_NE(a.scan.xyz, c.scan.xyz);
  // The mixing draws from its own generator: without it, the same seed gives another sample
  // (other points), and the one the loader made before mixing existed.
  LoaderOptions plain = o;
  plain.augment.mix.cutmix = plain.augment.mix.polarmix = false;
  const Sample p = make_sample(ds, 1, prep, plain, 77);
  EXPECT_NE(p.scan.xyz, a.scan.xyz);
  // The stream of a loader does not depend on its threads.
  std::vector<ReadyBatch> one, three;
  for (int workers : {1, 3}) {
    o.workers = workers;
    Loader l(ds, prep, o, 0, 0, 5);
    ReadyBatch rb;
    while (l.next(rb)) (workers == 1 ? one : three).push_back(rb);
  }
  ASSERT_EQ(one.size(), 5u);
  ASSERT_EQ(three.size(), 5u);
  for (size_t i = 0; i < 5; ++i) {
    EXPECT_EQ(one[i].batch.features, three[i].batch.features);
    EXPECT_EQ(one[i].labels, three[i].labels);
  }
}

// ---------------------------------------------------------------------------- config, trainer
TEST(MixConfigText, FlagsAsTheAuthorsMeanThem) {
  auto aug = [](const std::string& s) { return AugmentConfig::from_yaml("augmentations:\n" + s, "test").mix; };
  MixConfig m = aug("  instance_cutmix: True\n");
  EXPECT_TRUE(m.cutmix && m.polarmix);  // "Will apply Cutmix *and* Polarmix"
  EXPECT_EQ(m.classes, (std::vector<int>{1, 2, 4, 5, 6}));
  m = aug("  instance_cutmix: True\n  polarmix: False\n");
  EXPECT_TRUE(m.cutmix && !m.polarmix);
  m = aug("  polarmix: True\n  instance_classes: [0, 7]\n");
  EXPECT_TRUE(!m.cutmix && m.polarmix);
  EXPECT_EQ(m.classes, (std::vector<int>{0, 7}));
  EXPECT_FALSE(aug("  instance_cutmix: False\n").any());
  EXPECT_THROW(aug("  instance_classes: 3\n"), Error);
  EXPECT_THROW(aug("  instance_classes: [300]\n"), Error);
  MixConfig c;
  c.set_mode("both");
  EXPECT_EQ(c.mode(), "cutmix+polarmix");
  c.set_mode("polarmix");
  EXPECT_EQ(c.mode(), "polarmix");
  EXPECT_THROW(c.set_mode("mixup"), Error);
}

std::string mix_yaml(int classes, const std::string& mix) {
  return str("waffleiron:\n  nb_channels: 16\n  depth: 2\n  fov_xyz:\n    - [-50, -50, -3, 100000]\n"
             "    - [50, 50, 2, 1000000]\n  dim_proj: [3, 2, 1, 0]\n"
             "  grids_size: [[250, 250], [250, 12], [250, 12], [64, 1024]]\n  drop: 0.2\n"
             "classif:\n  nb_class: ", classes, "\n"
             "embedding:\n  input_feat: [intensity, xyz, radius]\n  size_input: 5\n  neighbors: 16\n"
             "  voxel_size: 0.1\n"
             "dataloader:\n  batch_size: 1\n  num_workers: 2\n  max_points: 3000\n"
             "augmentations:\n  rotation:\n    - [2, 6]\n  flip_xy: null\n  scale:\n    - [4, 5, 6, 7]\n    - 0.1\n",
             mix,
             "loss:\n  lovasz: 1.0\n"
             "optim:\n  lr: 0.005\n  weight_decay: 0.003\n"
             "scheduler:\n  min_lr: 0.00001\n  max_epoch: 2\n  epoch_warmup: 1\n");
}

std::string fresh_dir(const std::string& name) {
  fs::path p = fs::temp_directory_path() / ("waffle_test_mix_" + name + "_" + std::to_string(::getpid()));
  fs::remove_all(p);
  return p.string();
}

TrainOptions quiet(const std::string& dir) {
  TrainOptions o;
  o.out_dir = dir;
  o.progress = false;
  o.quiet = true;
  o.workers = 2;
  o.seed = 3;
  o.val_every = 0;
  return o;
}

std::string checkpoint_mix(const std::string& dir) {
  io::SafetensorsFile f = io::load_safetensors(dir + "/last.safetensors");
  std::map<std::string, std::string> meta(f.metadata.begin(), f.metadata.end());
  return meta["mix"];
}

TEST(MixTrainer, TrainsWithTheMixingAndResumesBitIdentical) {
  const Dataset train = kitti({"00"});
  const ModelConfig cfg =
      parse_model_config(mix_yaml(19, "  instance_cutmix: True\n  instance_classes: [0, 7]\n"), "mix");
  const std::string a = fresh_dir("a"), b = fresh_dir("b");
  TrainOptions oa = quiet(a);
  oa.max_steps = 4;
  Trainer ta(cfg, oa, train, nullptr);
  EXPECT_EQ(ta.run().step, 4);
  EXPECT_EQ(checkpoint_mix(a), "cutmix+polarmix");
  TrainOptions ob = quiet(b);
  ob.max_steps = 2;
  {
    Trainer tb(cfg, ob, train, nullptr);
    tb.run();
  }
  ob.max_steps = 4;
  ob.resume = true;
  Trainer tc(cfg, ob, train, nullptr);
  tc.run();
  StateDict sa = ta.optimizer_state(), sc = tc.optimizer_state();
  ASSERT_EQ(sa.size(), sc.size());
  for (size_t i = 0; i < sa.size(); ++i)
    EXPECT_EQ(sa[i].second.to_vector<float>(), sc[i].second.to_vector<float>()) << sa[i].first;
  // The mixing changes the data: the same run without it ends elsewhere.
  const std::string d = fresh_dir("d");
  TrainOptions od = quiet(d);
  od.max_steps = 4;
  od.mix = "none";
  Trainer td(cfg, od, train, nullptr);
  td.run();
  EXPECT_EQ(checkpoint_mix(d), "none");
  EXPECT_NE(sa.front().second.to_vector<float>(), td.optimizer_state().front().second.to_vector<float>());
  for (const auto& p : {a, b, d}) fs::remove_all(p);
}

TEST(MixTrainer, NuscenesRefusesTheMixing) {
  const std::string dir = fresh_dir("nusc");
  fs::create_directories(dir);
  {
    std::ofstream f(dir + "/train.txt");
    f << "data/data0/points.bin data/data0/ground.bin\n";
  }
  const Dataset train = open_nuscenes_list(std::string(WAFFLE_SHARED_DATA) + "/nuscenes_lidarseg", dir + "/train.txt");
  const ModelConfig cfg = parse_model_config(mix_yaml(16, "  instance_cutmix: True\n"), "mix");
  TrainOptions o = quiet(dir + "/run");
  try {
    Trainer t(cfg, o, train, nullptr);
    FAIL() << "nuScenes with instance_cutmix must be refused";
  } catch (const Error& e) {
    EXPECT_NE(std::string(e.what()).find("SemanticKITTI only"), std::string::npos) << e.what();
  }
  o.mix = "none";  // the override lets it train
  o.max_steps = 1;
  Trainer t(cfg, o, train, nullptr);
  EXPECT_EQ(t.run().step, 1);
  fs::remove_all(dir);
}

}  // namespace
}  // namespace waffle::model
