// Training on the CPU with a tiny model (WaffleAndRange L2 F16) on the real labeled scans of
// SemanticKITTI sequence 00 (../shared/data): datasets and splits, augmentation properties,
// the loader's determinism, the schedule against its closed form, IoU against a brute-force
// count, the loss going down, bit-identical resume and recomputation, and the NaN stop keeping the last
// checkpoint.
#include <gtest/gtest.h>

#include <cmath>
#include <filesystem>
#include <fstream>
#include <map>
#include <random>
#include <sstream>

#include <unistd.h>

#include "io/point_cloud.h"
#include "io/safetensors.h"
#include "model/augment.h"
#include "model/dataset.h"
#include "model/loader.h"
#include "model/pipeline.h"
#include "model/trainer.h"

namespace waffle::model {
namespace {
namespace fs = std::filesystem;

constexpr double kPi = 3.14159265358979323846;

std::string tiny_yaml(double drop, double lr, int64_t max_epoch, int64_t warmup) {
  return str("waffleiron:\n  nb_channels: 16\n  depth: 2\n  fov_xyz:\n    - [-50, -50, -3, 100000]\n"
             "    - [50, 50, 2, 1000000]\n  dim_proj: [3, 2, 1, 0]\n"
             "  grids_size: [[250, 250], [250, 12], [250, 12], [64, 1024]]\n  drop: ", drop, "\n"
             "classif:\n  nb_class: 19\n"
             "embedding:\n  input_feat: [intensity, xyz, radius]\n  size_input: 5\n  neighbors: 16\n"
             "  voxel_size: 0.1\n"
             "dataloader:\n  batch_size: 1\n  num_workers: 2\n  max_points: 3000\n"
             "augmentations:\n  rotation:\n    - [2, 6]\n  flip_xy: null\n  scale:\n    - [4, 5, 6, 7]\n    - 0.1\n"
             "  instance_cutmix: False\n"
             "loss:\n  lovasz: 1.0\n"
             "optim:\n  lr: ", lr, "\n  weight_decay: 0.003\n"
             "scheduler:\n  min_lr: 0.00001\n  max_epoch: ", max_epoch, "\n  epoch_warmup: ", warmup, "\n");
}

const io::LabelMap& label_map() {
  static io::LabelMap m = io::load_label_map(std::string(WAFFLE_SOURCE_DIR) + "/configs/semantic-kitti.yaml");
  return m;
}
std::string kitti_root() { return std::string(WAFFLE_SHARED_DATA) + "/semantickitti"; }
Dataset seq00() { return open_semantickitti(kitti_root(), {"00"}, label_map()); }
Dataset seq07() { return open_semantickitti(kitti_root(), {"07"}, label_map()); }

std::string fresh_dir(const std::string& name) {
  fs::path p = fs::temp_directory_path() / ("waffle_test_trainer_" + name + "_" + std::to_string(::getpid()));
  fs::remove_all(p);
  return p.string();
}

TrainOptions quiet_options(const std::string& dir) {
  TrainOptions o;
  o.out_dir = dir;
  o.progress = false;
  o.quiet = true;
  o.workers = 2;
  o.seed = 7;
  return o;
}

// ---------------------------------------------------------------------------- datasets
TEST(TrainDataset, SemanticKittiSequencesAndSplit) {
  OpenReport rep;
  Dataset d = open_semantickitti(kitti_root(), {"00"}, label_map(), &rep);
  EXPECT_EQ(d.size(), 3);               // 000000-000002 have labels
  EXPECT_EQ(rep.skipped_unlabeled, 3);  // 000003-000005 do not
  EXPECT_EQ(d.entry(0).name, "00/000000");
  LabeledScan s = d.load(0);
  EXPECT_EQ(s.size(), 124668);
  EXPECT_EQ(int64_t(s.points.size()), 4 * s.size());
  // Independent check of the label mapping on this scan: raw 40 (road) and 60 (lane marking)
  // -> training id 8 (road); raw 0 (unlabeled) -> 255.
  auto raw = io::read_kitti_labels(d.entry(0).label);
  int64_t road_raw = 0, road = 0, unl_raw = 0, unl = 0;
  for (size_t i = 0; i < raw.size(); ++i) {
    road_raw += (raw[i] & 0xFFFF) == 40 || (raw[i] & 0xFFFF) == 60;
    unl_raw += (raw[i] & 0xFFFF) == 0;
    road += s.labels[i] == 8;
    unl += s.labels[i] == 255;
  }
  EXPECT_GT(road_raw, 1000);
  EXPECT_EQ(road, road_raw);
  EXPECT_GE(unl, unl_raw);
  EXPECT_EQ(d.class_name(8), "road");

  const std::string yaml = std::string(WAFFLE_SOURCE_DIR) + "/configs/semantic-kitti.yaml";
  EXPECT_EQ(semantickitti_split(yaml, "valid"), std::vector<std::string>{"08"});
  EXPECT_EQ(semantickitti_split(yaml, "train"),
            (std::vector<std::string>{"00", "01", "02", "03", "04", "05", "06", "07", "09", "10"}));
  EXPECT_EQ(parse_sequence_list("0-2, 4"), (std::vector<std::string>{"00", "01", "02", "04"}));
  EXPECT_THROW(parse_sequence_list("4-x"), Error);
  EXPECT_THROW(open_semantickitti(kitti_root(), {"08"}, label_map()), Error);  // not in the shared data
}

TEST(TrainDataset, NuscenesFileList) {
  const std::string dir = fresh_dir("nusc");
  fs::create_directories(dir);
  const std::string list = dir + "/train.txt";
  {
    std::ofstream f(list);
    f << "# scan label\n";
    for (int i = 0; i < 10; ++i) f << "data/data" << i << "/points.bin, data/data" << i << "/ground.bin\n";
  }
  Dataset d = open_nuscenes_list(std::string(WAFFLE_SHARED_DATA) + "/nuscenes_lidarseg", list);
  ASSERT_EQ(d.size(), 10);
  EXPECT_EQ(d.classes(), 16);
  LabeledScan s = d.load(3);
  std::ifstream raw(std::string(WAFFLE_SHARED_DATA) + "/nuscenes_lidarseg/data/data3/ground.bin", std::ios::binary);
  std::vector<char> bytes((std::istreambuf_iterator<char>(raw)), std::istreambuf_iterator<char>());
  ASSERT_EQ(int64_t(bytes.size()), s.size());
  int64_t car_raw = 0, car = 0;
  for (size_t i = 0; i < bytes.size(); ++i) {
    car_raw += uint8_t(bytes[i]) == 17;  // vehicle.car -> challenge class 3 (car)
    car += s.labels[i] == 3;
    EXPECT_TRUE(s.labels[i] < 16 || s.labels[i] == 255);
  }
  EXPECT_EQ(car, car_raw);
  {
    std::ofstream f(list, std::ios::app);
    f << "data/nope/points.bin data/nope/ground.bin\n";
  }
  EXPECT_THROW(open_nuscenes_list(std::string(WAFFLE_SHARED_DATA) + "/nuscenes_lidarseg", list), Error);
  fs::remove_all(dir);
}

// ---------------------------------------------------------------------------- augmentations
struct Cloud {
  std::vector<float> xyz, feats;
  int64_t n = 0;
};
Cloud real_cloud(int64_t n) {  // the first n points of a real scan, features as the network's
  io::PointCloud pc = io::read_kitti_bin(kitti_root() + "/sequences/00/velodyne/000000.bin");
  Cloud c;
  c.n = n;
  c.feats = point_features(pc.data.data(), n);
  for (int64_t i = 0; i < n; ++i)
    for (int a = 0; a < 3; ++a) c.xyz.push_back(pc.data[size_t(4 * i + a)]);
  return c;
}
AugmentConfig only(const std::string& section) {
  return AugmentConfig::from_yaml("augmentations:\n" + section, "test");
}

TEST(Augment, ConfigMatchesTheRecipe) {
  AugmentConfig a = AugmentConfig::from_yaml(tiny_yaml(0, 1e-3, 1, 0), "tiny"), r = AugmentConfig::recipe();
  ASSERT_EQ(a.ops.size(), r.ops.size());
  for (size_t i = 0; i < a.ops.size(); ++i) {
    EXPECT_EQ(a.ops[i].kind, r.ops[i].kind);
    EXPECT_EQ(a.ops[i].col_a, r.ops[i].col_a);
    EXPECT_EQ(a.ops[i].col_b, r.ops[i].col_b);
    EXPECT_EQ(a.ops[i].cols, r.ops[i].cols);
    EXPECT_DOUBLE_EQ(a.ops[i].range, r.ops[i].range);
  }
  EXPECT_THROW(only("  rotation:\n    - [5]\n"), Error);
  EXPECT_THROW(only("  mixup: 1\n"), Error);
}

TEST(Augment, RotationsPreserveNormsAndAreUniform) {
  const Cloud c0 = real_cloud(500);
  const AugmentConfig rot_xyz = only("  rotation:\n    - [2]\n"), rot_feat = only("  rotation:\n    - [6]\n");
  double sum = 0, sum_abs = 0;
  const int trials = 400;
  for (int t = 0; t < trials; ++t) {
    Cloud c = c0;
    Generator g(1000 + t);
    augment_scan(c.xyz, c.feats, c.n, rot_xyz, g);
    for (int64_t i = 0; i < c.n; ++i) {
      const double r0 = std::hypot(c0.xyz[3 * i], c0.xyz[3 * i + 1]), r1 = std::hypot(c.xyz[3 * i], c.xyz[3 * i + 1]);
      ASSERT_NEAR(r1, r0, 1e-5 * (1 + r0));
      ASSERT_EQ(c.xyz[3 * i + 2], c0.xyz[3 * i + 2]);
    }
    ASSERT_EQ(c.feats, c0.feats);  // features untouched by the coordinate rotation
    // The angle of point 0 (far from the axis), recovered independently.
    const double a = std::remainder(std::atan2(c.xyz[1], c.xyz[0]) - std::atan2(c0.xyz[1], c0.xyz[0]), 2 * kPi);
    sum += a;
    sum_abs += std::abs(a);
    Cloud f = c0;
    Generator g2(5000 + t);
    augment_scan(f.xyz, f.feats, f.n, rot_feat, g2);
    ASSERT_EQ(f.xyz, c0.xyz);
    for (int64_t i = 0; i < f.n; ++i) {
      const double r0 = std::hypot(c0.feats[1 * c.n + i], c0.feats[2 * c.n + i]);
      ASSERT_NEAR(std::hypot(f.feats[1 * c.n + i], f.feats[2 * c.n + i]), r0, 1e-5 * (1 + r0));
      ASSERT_EQ(f.feats[i], c0.feats[i]);                  // intensity
      ASSERT_EQ(f.feats[3 * c.n + i], c0.feats[3 * c.n + i]);  // z
      ASSERT_EQ(f.feats[4 * c.n + i], c0.feats[4 * c.n + i]);  // radius
    }
  }
  // U(-pi, pi): mean 0 (sd pi/sqrt(3)/sqrt(400) = 0.09), E|a| = pi/2 (sd 0.045).
  EXPECT_NEAR(sum / trials, 0.0, 0.35);
  EXPECT_NEAR(sum_abs / trials, kPi / 2, 0.18);
}

TEST(Augment, FlipHappensTwoThirdsOfTheTimeOnXOrY) {
  const Cloud c0 = real_cloud(50);
  const AugmentConfig flip = only("  flip_xy: null\n");
  int none = 0, fx = 0, fy = 0;
  const int trials = 3000;
  for (int t = 0; t < trials; ++t) {
    Cloud c = c0;
    Generator g(t);
    augment_scan(c.xyz, c.feats, c.n, flip, g);
    const bool x = c.xyz[0] == -c0.xyz[0], y = c.xyz[1] == -c0.xyz[1];
    ASSERT_EQ(c.xyz[2], c0.xyz[2]);
    ASSERT_FALSE(x && y);
    ASSERT_EQ(c.feats, c0.feats);  // a coordinate flip leaves the features
    none += !x && !y;
    fx += x;
    fy += y;
  }
  // p(flip) = 2/3 (sd 0.0086 over 3000); x vs y even among flips (sd 0.011).
  EXPECT_NEAR(double(fx + fy) / trials, 2.0 / 3.0, 0.04);
  EXPECT_NEAR(double(fx) / (fx + fy), 0.5, 0.05);
  EXPECT_EQ(none + fx + fy, trials);
}

TEST(Augment, ScaleIsOneFactorInRangeWithMeanOne) {
  const Cloud c0 = real_cloud(50);
  const AugmentConfig sc = only("  scale:\n    - [4, 5, 6, 7]\n    - 0.1\n");
  double sum = 0, lo = 2, hi = 0;
  const int trials = 2000;
  for (int t = 0; t < trials; ++t) {
    Cloud c = c0;
    Generator g(t);
    augment_scan(c.xyz, c.feats, c.n, sc, g);
    ASSERT_EQ(c.xyz, c0.xyz);
    const double f = double(c.feats[1 * c.n + 0]) / c0.feats[1 * c.n + 0];
    for (int ch = 1; ch < 5; ++ch)
      for (int64_t i = 0; i < c.n; ++i)
        ASSERT_NEAR(c.feats[ch * c.n + i], f * c0.feats[ch * c.n + i], 1e-5 * (1 + std::abs(c0.feats[ch * c.n + i])));
    for (int64_t i = 0; i < c.n; ++i) ASSERT_EQ(c.feats[i], c0.feats[i]);  // intensity not scaled
    sum += f;
    lo = std::min(lo, f);
    hi = std::max(hi, f);
  }
  EXPECT_GE(lo, 0.9 - 1e-6);
  EXPECT_LE(hi, 1.1 + 1e-6);
  EXPECT_LT(lo, 0.91);  // the whole range is used
  EXPECT_GT(hi, 1.09);
  EXPECT_NEAR(sum / trials, 1.0, 0.006);  // sd of the mean: 0.0577 / sqrt(2000) = 0.0013
}

TEST(Augment, SameSeedSameResult) {
  const Cloud c0 = real_cloud(200);
  Cloud a = c0, b = c0, c = c0;
  Generator ga(42), gb(42), gc(43);
  augment_scan(a.xyz, a.feats, a.n, AugmentConfig::recipe(), ga);
  augment_scan(b.xyz, b.feats, b.n, AugmentConfig::recipe(), gb);
  augment_scan(c.xyz, c.feats, c.n, AugmentConfig::recipe(), gc);
  EXPECT_EQ(a.xyz, b.xyz);
  EXPECT_EQ(a.feats, b.feats);
  EXPECT_NE(a.xyz, c.xyz);
}

// ---------------------------------------------------------------------------- loader
void expect_same_batch(const ReadyBatch& a, const ReadyBatch& b) {
  EXPECT_EQ(a.epoch, b.epoch);
  EXPECT_EQ(a.index, b.index);
  EXPECT_EQ(a.scans, b.scans);
  EXPECT_EQ(a.batch.features, b.batch.features);
  EXPECT_EQ(a.batch.cells, b.batch.cells);
  EXPECT_EQ(a.batch.neighbors, b.batch.neighbors);
  EXPECT_EQ(a.labels, b.labels);
}

TEST(TrainLoader, StreamIsIndependentOfThreadsAndStart) {
  Dataset ds = seq00();
  ModelConfig cfg = parse_model_config(tiny_yaml(0, 1e-3, 2, 0), "tiny");
  LoaderOptions o;
  o.max_points = 3000;
  o.augment = AugmentConfig::recipe();
  o.seed = 3;
  o.workers = 1;
  std::vector<ReadyBatch> one, three;
  {
    Loader l(ds, preprocess_config(cfg), o, 0, 0, 6);
    ReadyBatch b;
    while (l.next(b)) one.push_back(b);
  }
  o.workers = 3;
  {
    Loader l(ds, preprocess_config(cfg), o, 0, 0, 6);
    ReadyBatch b;
    while (l.next(b)) three.push_back(b);
  }
  ASSERT_EQ(one.size(), 6u);
  ASSERT_EQ(three.size(), 6u);
  for (size_t i = 0; i < 6; ++i) expect_same_batch(one[i], three[i]);
  {
    Loader l(ds, preprocess_config(cfg), o, 1, 1, 2);  // start inside epoch 1
    ReadyBatch b;
    ASSERT_TRUE(l.next(b));
    expect_same_batch(b, one[4]);
    ASSERT_TRUE(l.next(b));
    expect_same_batch(b, one[5]);
    EXPECT_FALSE(l.next(b));
  }
  for (const ReadyBatch& b : one) {
    EXPECT_LE(b.points(), 3000);
    EXPECT_GT(b.points(), 1500);  // 3000 kept by the crop, before the field-of-view crop
    EXPECT_EQ(int64_t(b.labels.size()), b.batch.n_max);
  }
  // Every epoch visits every scan once; samples of different epochs differ (new randomness).
  std::vector<int64_t> e0{one[0].scans[0], one[1].scans[0], one[2].scans[0]};
  std::sort(e0.begin(), e0.end());
  EXPECT_EQ(e0, (std::vector<int64_t>{0, 1, 2}));
  EXPECT_NE(one[0].batch.features, one[3].batch.features);
  auto order = epoch_order(50, 3, 0, true), order1 = epoch_order(50, 3, 1, true);
  EXPECT_NE(order, order1);
  std::sort(order.begin(), order.end());
  for (int64_t i = 0; i < 50; ++i) EXPECT_EQ(order[size_t(i)], i);
}

TEST(TrainLoader, CropNearestOriginMatchesBruteForce) {
  const Cloud c = real_cloud(2000);
  auto keep = crop_nearest_origin(c.xyz.data(), c.n, 300);
  ASSERT_EQ(keep.size(), 300u);
  std::vector<std::pair<double, int64_t>> d;
  for (int64_t i = 0; i < c.n; ++i) {
    const float x = c.xyz[3 * i], y = c.xyz[3 * i + 1], z = c.xyz[3 * i + 2];
    d.emplace_back(double((x * x + y * y) + z * z), i);
  }
  std::sort(d.begin(), d.end());
  for (size_t i = 0; i < keep.size(); ++i) EXPECT_EQ(keep[i], d[i].second);
}

// ---------------------------------------------------------------------------- schedule, IoU
TEST(TrainSchedule, ClosedForm) {
  TrainConfig t;
  t.lr = 2e-3;
  t.min_lr = 1e-5;
  t.max_epoch = 45;
  t.epoch_warmup = 4;
  const Schedule s = make_schedule(t, 6, 0);  // warm-up 24 iterations, end 270
  EXPECT_EQ(s.warmup, 24);
  EXPECT_EQ(s.total, 270);
  EXPECT_DOUBLE_EQ(s.lr(0), 0.0);
  EXPECT_NEAR(s.lr(12), 1e-3, 1e-15);
  EXPECT_NEAR(s.lr(6), 5e-4, 1e-15);
  EXPECT_NEAR(s.lr(24), 2e-3, 1e-15);
  EXPECT_NEAR(s.lr(24 + 123), 1e-5 + 0.5 * (2e-3 - 1e-5), 1e-15);   // half-way: cos = 0
  EXPECT_NEAR(s.lr(24 + 82), 1e-5 + 0.75 * (2e-3 - 1e-5), 1e-15);   // a third: cos(pi/3) = 1/2
  EXPECT_NEAR(s.lr(270), 1e-5, 1e-15);
  for (int64_t i = 25; i <= 270; ++i) EXPECT_LT(s.lr(i), s.lr(i - 1));
  const Schedule short_run = make_schedule(t, 10, 9);  // --epochs 9: warm-up 4 * 9 / 45 epochs
  EXPECT_EQ(short_run.total, 90);
  EXPECT_EQ(short_run.warmup, 8);
}

TEST(TrainIoU, MatchesDirectCount) {
  std::mt19937 rng(5);
  const int C = 4;
  std::vector<int> truth(500), pred(500);
  for (int i = 0; i < 500; ++i) {
    truth[i] = int(rng() % 3);  // class 3 never true
    pred[i] = (rng() % 4 == 0) ? int(rng() % 3) : truth[i];
  }
  std::vector<int64_t> conf(C * C, 0);
  for (int i = 0; i < 500; ++i) ++conf[size_t(truth[i] * C + pred[i])];
  IoU r = iou_from_confusion(conf, C);
  double sum = 0;
  for (int c = 0; c < 3; ++c) {
    int tp = 0, fp = 0, fn = 0;
    for (int i = 0; i < 500; ++i) {
      tp += truth[i] == c && pred[i] == c;
      fp += truth[i] != c && pred[i] == c;
      fn += truth[i] == c && pred[i] != c;
    }
    EXPECT_DOUBLE_EQ(r.per_class[size_t(c)], double(tp) / (tp + fp + fn));
    sum += double(tp) / (tp + fp + fn);
  }
  EXPECT_TRUE(std::isnan(r.per_class[3]));  // absent from both: left out
  EXPECT_DOUBLE_EQ(r.miou, sum / 3);
  EXPECT_EQ(r.points, 500);
}

// ---------------------------------------------------------------------------- training
std::vector<double> metric_losses(const std::string& dir) {
  std::ifstream f(dir + "/metrics.csv");
  std::string line;
  std::getline(f, line);
  std::vector<double> out;
  while (std::getline(f, line)) {
    std::vector<std::string> c;
    std::stringstream ss(line);
    std::string x;
    while (std::getline(ss, x, ',')) c.push_back(x);
    if (c.size() > 2 && !c[2].empty()) out.push_back(std::stod(c[2]));
  }
  return out;
}

TEST(Trainer, LossDecreasesOverThirtySteps) {
  Dataset train = seq00(), val = seq07();
  ModelConfig cfg = parse_model_config(tiny_yaml(0.0, 1e-2, 10, 0), "tiny");
  const std::string dir = fresh_dir("learn");
  TrainOptions o = quiet_options(dir);
  o.val_every = 10;
  Trainer tr(cfg, o, train, &val);
  TrainState s = tr.run();
  EXPECT_EQ(s.step, 30);
  EXPECT_EQ(s.epoch, 10);
  auto loss = metric_losses(dir);
  ASSERT_EQ(loss.size(), 30u);
  const double first = (loss[0] + loss[1] + loss[2]) / 3, last = (loss[27] + loss[28] + loss[29]) / 3;
  std::printf("  loss: first three steps %.4f, last three %.4f; val mIoU %.2f%%\n", first, last, 100 * s.last_miou);
  EXPECT_LT(last, 0.8 * first);
  EXPECT_GE(s.last_miou, 0.0);
  // The weights it wrote are what `waffle segment` loads.
  Pipeline p = Pipeline::load(dir + "/model.safetensors", "", Device::CPU);
  io::PointCloud pc = io::read_kitti_bin(kitti_root() + "/sequences/07/velodyne/000964.bin");
  SegmentResult r = p.segment(pc.data.data(), pc.size());
  EXPECT_EQ(int64_t(r.labels.size()), pc.size());
  EXPECT_TRUE(fs::exists(dir + "/best.safetensors"));
  fs::remove_all(dir);
}

// The optimizer's moments, every weight and BatchNorm statistic, and the model's generator.
void expect_same_state(Trainer& ta, Trainer& tc) {
  StateDict sa = ta.optimizer_state(), sc = tc.optimizer_state();
  ASSERT_EQ(sa.size(), sc.size());
  for (size_t i = 0; i < sa.size(); ++i) {
    ASSERT_EQ(sa[i].first, sc[i].first);
    EXPECT_EQ(sa[i].second.to_vector<float>(), sc[i].second.to_vector<float>()) << sa[i].first;
  }
  StateDict na = ta.model().state_dict(), nc = tc.model().state_dict();  // BatchNorm statistics too
  ASSERT_EQ(na.size(), nc.size());
  for (size_t i = 0; i < na.size(); ++i) {
    if (na[i].second.dtype() != DType::F32) {
      EXPECT_EQ(na[i].second.item(), nc[i].second.item()) << na[i].first;
      continue;
    }
    EXPECT_EQ(na[i].second.to(Device::CPU).to_vector<float>(), nc[i].second.to(Device::CPU).to_vector<float>())
        << na[i].first;
  }
  EXPECT_EQ(ta.model().rng().state(), tc.model().rng().state());
}

TEST(Trainer, ResumeIsBitIdentical) {
  Dataset train = seq00(), val = seq07();
  // DropPath on and augmentations on: the model's generator and the data stream must resume.
  ModelConfig cfg = parse_model_config(tiny_yaml(0.3, 5e-3, 3, 1), "tiny");
  const std::string a = fresh_dir("resume_a"), b = fresh_dir("resume_b");
  TrainOptions oa = quiet_options(a);
  oa.max_steps = 7;
  Trainer ta(cfg, oa, train, &val);
  ta.run();
  TrainOptions ob = quiet_options(b);
  ob.max_steps = 4;  // stops inside epoch 1
  {
    Trainer tb(cfg, ob, train, &val);
    EXPECT_EQ(tb.run().step, 4);
  }
  ob.max_steps = 7;
  ob.resume = true;
  ob.seed = 99;  // ignored on resume: the run's own seed is in the checkpoint
  Trainer tc(cfg, ob, train, &val);
  EXPECT_EQ(tc.state().step, 4);
  EXPECT_EQ(tc.state().epoch, 1);
  EXPECT_EQ(tc.state().batch, 1);
  tc.run();
  EXPECT_EQ(tc.state().step, 7);
  expect_same_state(ta, tc);
  EXPECT_EQ(ta.state().best_miou, tc.state().best_miou);
  EXPECT_EQ(metric_losses(a), metric_losses(b));  // the resumed run's log continues the same curve
  fs::remove_all(a);
  fs::remove_all(b);
}

// Activation recomputation changes what is kept, not what is computed: with DropPath (its
// draws replayed) and BatchNorm (statistics updated once per step), the same run bit for bit.
TEST(Trainer, RecomputeGivesTheSameRunBitForBit) {
  Dataset train = seq00();
  ModelConfig cfg = parse_model_config(tiny_yaml(0.3, 5e-3, 3, 1), "tiny");
  const std::string a = fresh_dir("recompute_a"), b = fresh_dir("recompute_b");
  TrainOptions oa = quiet_options(a), ob = quiet_options(b);
  oa.max_steps = ob.max_steps = 4;
  oa.val_every = ob.val_every = 0;
  ob.recompute = true;
  Trainer ta(cfg, oa, train, nullptr), tb(cfg, ob, train, nullptr);
  ta.run();
  tb.run();
  EXPECT_TRUE(tb.model().recompute());
  expect_same_state(ta, tb);
  EXPECT_EQ(metric_losses(a), metric_losses(b));
  fs::remove_all(a);
  fs::remove_all(b);
}

// The fused training blocks (--fusion on) are the separate ops' values on the CPU: the same run
// bit for bit, with DropPath drawing factors, the spatial mixes on grid_filter, and with the
// blocks recomputed in backward too (the BatchNorm statistics counted once).
TEST(Trainer, FusedBlocksGiveTheSameRunBitForBit) {
  Dataset train = seq00();
  ModelConfig cfg = parse_model_config(tiny_yaml(0.3, 5e-3, 3, 1), "tiny");
  const std::string a = fresh_dir("fusion_a"), b = fresh_dir("fusion_b"), c = fresh_dir("fusion_c");
  TrainOptions oa = quiet_options(a), ob = quiet_options(b), oc = quiet_options(c);
  for (TrainOptions* o : {&oa, &ob, &oc}) {
    o->max_steps = 4;
    o->val_every = 0;
    o->grid = "sparse";
  }
  oa.fusion = "off";
  ob.fusion = oc.fusion = "on";
  oc.recompute = true;
  Trainer ta(cfg, oa, train, nullptr), tb(cfg, ob, train, nullptr), tc(cfg, oc, train, nullptr);
  ta.run();
  tb.run();
  tc.run();
  expect_same_state(ta, tb);
  expect_same_state(ta, tc);
  EXPECT_EQ(metric_losses(a), metric_losses(b));
  EXPECT_EQ(metric_losses(a), metric_losses(c));
  for (const std::string& d : {a, b, c}) fs::remove_all(d);
}

TEST(Trainer, NanLossStopsAndKeepsTheLastCheckpoint) {
  Dataset train = seq00();
  ModelConfig cfg = parse_model_config(tiny_yaml(0.0, 1e-3, 3, 1), "tiny");
  const std::string dir = fresh_dir("nan");
  TrainOptions o = quiet_options(dir);
  o.before_step = [](int64_t step, Segmenter& net) {
    if (step != 4) return;
    for (auto& [name, p] : net.named_parameters())
      if (name == "classif.weight") p->fill_(std::nan(""));
  };
  Trainer tr(cfg, o, train, nullptr);
  try {
    tr.run();
    FAIL() << "a NaN loss must stop the run";
  } catch (const Error& e) {
    const std::string m = e.what();
    EXPECT_NE(m.find("at step 4"), std::string::npos) << m;
    EXPECT_NE(m.find("(step 3)"), std::string::npos) << m;  // the checkpoint kept
  }
  io::SafetensorsFile f = io::load_safetensors(dir + "/last.safetensors");
  std::map<std::string, std::string> meta(f.metadata.begin(), f.metadata.end());
  EXPECT_EQ(meta["step"], "3");
  EXPECT_EQ(meta["epoch"], "1");
  for (auto& [k, t] : f.tensors) {
    if (t.dtype() != DType::F32) continue;
    for (float v : t.to_vector<float>()) ASSERT_TRUE(std::isfinite(v)) << k;
  }
  // It resumes: the kept checkpoint is a valid starting point.
  o.before_step = nullptr;
  o.resume = true;
  o.max_steps = 5;
  Trainer again(cfg, o, train, nullptr);
  EXPECT_EQ(again.run().step, 5);
  fs::remove_all(dir);
}

}  // namespace
}  // namespace waffle::model
