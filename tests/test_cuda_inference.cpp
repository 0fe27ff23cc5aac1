// The CUDA inference path (issue 6): voxels sorted on the device and prepare_input built there
// give the host path's results bit for bit, and the fast (TF32) mode labels agree
// with strict fp32 on at least 99.9 % of the points of every real scan in the shared data.
#include <gtest/gtest.h>

#include <algorithm>
#include <cmath>
#include <cstdio>

#include "io/point_cloud.h"
#include "kernels/device.h"
#include "kernels/fused_last.h"
#include "kernels/knn_grid.h"
#include "model/network.h"
#include "model/pipeline.h"
#include "model/preprocess.h"
#include "tests/test_util.h"

namespace waffle {
namespace {

const std::string kData = std::string(WAFFLE_SHARED_DATA) + "/";
const std::string kTrained =
    std::string(WAFFLE_SOURCE_DIR) + "/configs/weights/WaffleAndRange-12-256__kitti-seq00.safetensors";

using test::real_scans;

bool have_cuda() { return kernels::cuda::device_count() > 0; }

// The list above is what the CUDA test reads: check here, without a GPU, that every entry is a
// readable scan of real size.
TEST(RealScans, EveryListedScanReads) {
  for (const std::string& rel : real_scans()) {
    const io::PointCloud c = io::read_point_cloud(kData + rel);
    EXPECT_GT(c.size(), 1000) << rel;
  }
}

NetworkInput scan_input(const std::string& rel, const ModelConfig& cfg) {
  const io::PointCloud c = io::read_point_cloud(kData + rel);
  const model::PreparedScan s = model::preprocess_scan(c.data.data(), c.size(), preprocess_config(cfg));
  const model::PreparedScan t = model::preprocess_scan(c.data.data(), c.size() / 2, preprocess_config(cfg));
  const model::BatchTensors b = model::batch_to_tensors(model::collate({&s, &t}));  // B = 2, one padded
  return NetworkInput{b.features, b.cells, b.occupied, b.neighbors};
}

template <class T>
void expect_same(const Tensor& host, const Tensor& device, const std::string& what) {
  ASSERT_EQ(host.shape(), device.shape()) << what;
  EXPECT_EQ(host.to_vector<T>(), device.to(Device::CPU).to_vector<T>()) << what;
}

TEST(CudaPrepare, DeviceInputsMatchTheHostPathBitwise) {
  if (!have_cuda()) GTEST_SKIP() << "no CUDA device";
  const ModelConfig cfg = load_model_config(std::string(WAFFLE_SOURCE_DIR) + "/configs/WaffleAndRange-12-256__kitti.yaml");
  const NetworkInput in = scan_input("semantickitti/sequences/00/velodyne/000000.bin", cfg);
  const NetworkInput dev{in.feats.to(Device::CUDA), in.cells.to(Device::CUDA), in.occupied.to(Device::CUDA),
                         in.neighbors.to(Device::CUDA)};
  const PreparedInput h = prepare_input(in, cfg), d = prepare_input(dev, cfg);
  ASSERT_EQ(d.plans.size(), h.plans.size());
  for (size_t j = 0; j < h.plans.size(); ++j) {
    const std::string what = "projection " + std::to_string(j);
    expect_same<int32_t>(h.cell_idx[j], d.cell_idx[j], what + " cells");
    expect_same<float>(h.cell_weight[j], d.cell_weight[j], what + " weights");
    expect_same<int32_t>(h.plans[j].order, d.plans[j].order, what + " plan order");
    expect_same<int32_t>(h.plans[j].offsets, d.plans[j].offsets, what + " plan offsets");
  }
  expect_same<int32_t>(h.nbr_idx, d.nbr_idx, "neighbours");
}

TEST(CudaPrepare, BadCellIndexNamesTheProjection) {
  if (!have_cuda()) GTEST_SKIP() << "no CUDA device";
  const ModelConfig cfg = load_model_config(std::string(WAFFLE_SOURCE_DIR) + "/configs/WaffleAndRange-12-256__kitti.yaml");
  NetworkInput in = scan_input("semantickitti/sequences/00/velodyne/000005.bin", cfg);
  std::vector<int32_t> cells = in.cells.to_vector<int32_t>();
  cells[cells.size() / 2] = 1 << 20;  // batch 1, inside its range-image projection's row
  in.cells = Tensor::from_vector(cells, in.cells.shape(), Device::CUDA);
  in.feats = in.feats.to(Device::CUDA);
  in.occupied = in.occupied.to(Device::CUDA);
  in.neighbors = in.neighbors.to(Device::CUDA);
  const std::string m = test::error_of([&] { prepare_input(in, cfg); });  // a cell index outside its grid
  EXPECT_NE(m.find("projection"), std::string::npos) << m;
  EXPECT_NE(m.find("1048576"), std::string::npos) << m;
}

TEST(CudaPrepare, InputsOnTwoDevicesAreRefused) {
  if (!have_cuda()) GTEST_SKIP() << "no CUDA device";
  const ModelConfig cfg = load_model_config(std::string(WAFFLE_SOURCE_DIR) + "/configs/WaffleAndRange-12-256__kitti.yaml");
  NetworkInput in = scan_input("semantickitti/sequences/00/velodyne/000005.bin", cfg);
  in.feats = in.feats.to(Device::CUDA);
  in.neighbors = in.neighbors.to(Device::CUDA);  // cells and occupied stay on the host
  const std::string m = test::error_of([&] { prepare_input(in, cfg); });  // cells on the host, feats on the GPU
  EXPECT_NE(m.find("one device"), std::string::npos) << m;
}

TEST(CudaVoxelize, MatchesTheHostOnEveryRealScan) {
  if (!have_cuda()) GTEST_SKIP() << "no CUDA device";
  for (const std::string& rel : real_scans()) {
    const io::PointCloud c = io::read_point_cloud(kData + rel);
    for (double voxel : {0.1, 0.05})
      EXPECT_EQ(model::voxelize_on(c.data.data(), c.size(), 4, voxel, Device::CUDA),
                model::voxelize(c.data.data(), c.size(), 4, voxel))
          << rel << ", voxel " << voxel;
  }
  // 1 um voxels over a 100 m scan need 27-bit keys: the host's general sort takes over.
  const io::PointCloud c = io::read_point_cloud(kData + real_scans()[0]);
  EXPECT_EQ(model::voxelize_on(c.data.data(), 5000, 4, 1e-6, Device::CUDA), model::voxelize(c.data.data(), 5000, 4, 1e-6));
}

// The up-sampling map the CUDA pipeline searches beside the network (AsyncNearest) is exact on
// every real scan: each original point's chosen kept point is as near (the kernels' own float
// distance) as the host's nearest_index's choice. Equidistant kept points are both exact, and the
// two searches may pick either (seen on 4 of the scans).
TEST(CudaUpsample, AsyncNearestMatchesTheHostOnEveryRealScan) {
  if (!have_cuda()) GTEST_SKIP() << "no CUDA device";
  const model::PreprocessConfig cfg = model::PreprocessConfig::semantickitti();
  model::PreprocessOptions po;
  po.upsample = false;
  po.neighbors = false;
  for (const std::string& rel : real_scans()) {
    const io::PointCloud c = io::read_point_cloud(kData + rel);
    const model::PreparedScan scan = model::preprocess_scan(c.data.data(), c.size(), cfg, po);
    const std::vector<float> orig = model::scan_xyz(c.data.data(), c.size());
    const std::vector<int32_t> want = model::nearest_index(scan.xyz.data(), scan.size(), orig.data(), c.size(), Device::CPU);
    model::AsyncNearest search(Tensor::from_vector(scan.xyz, {scan.size(), 3}, Device::CUDA),
                               Tensor::from_vector(orig, {c.size(), 3}, Device::CUDA));
    const std::vector<int32_t> got = search.wait();
    ASSERT_EQ(got.size(), want.size()) << rel;
    int64_t farther = 0, same = 0;
    auto d2 = [&](int64_t q, int32_t k) {
      const float* a = orig.data() + 3 * q;
      const float* b = scan.xyz.data() + 3 * int64_t(k);
      return kernels::knn_grid::dist2(a[0], a[1], a[2], b[0], b[1], b[2]);
    };
    for (size_t q = 0; q < got.size(); ++q) {
      ASSERT_TRUE(got[q] >= 0 && got[q] < scan.size()) << rel << " query " << q << ": " << got[q];
      farther += d2(int64_t(q), got[q]) != d2(int64_t(q), want[q]);
      same += got[q] == want[q];
    }
    EXPECT_EQ(farther, 0) << rel << ": queries whose kept point is not the nearest";
    EXPECT_GT(same, int64_t(0.99 * double(got.size()))) << rel;  // ties are rare
  }
}

// Without a GPU too: the search takes its kept points on the device, and says so otherwise.
TEST(CudaUpsample, AsyncNearestRefusesKeptPointsOnTheHost) {
  const Tensor host = Tensor::from_vector(std::vector<float>{0, 0, 0}, {1, 3});
  const std::string msg = test::error_of([&] { model::AsyncNearest search(host, host); });
  EXPECT_NE(msg.find("AsyncNearest: kept points must be contiguous CUDA f32 [N, 3]"), std::string::npos) << msg;
}

// The CUDA pipeline (the scan pre-processed on the GPU, the kNN graph and the up-sampling search
// queued there) against the CPU pipeline, both strict fp32: the same kept points, and labels
// that differ only at near-ties of the logits (the networks' logits each lie within 1e-5
// relative L2 of PyTorch's, tests/test_model_reference.cpp; the GPU's inputs are the host's,
// tests/test_cuda_preprocess.cpp).
TEST(CudaPipeline, StrictLabelsMatchTheCpuPipeline) {
  if (!have_cuda()) GTEST_SKIP() << "no CUDA device";
  const Pipeline gpu = Pipeline::load(kTrained, "", Device::CUDA, Precision::Strict);
  const Pipeline cpu = Pipeline::load(kTrained, "", Device::CPU, Precision::Strict);
  for (const char* rel : {"semantickitti/sequences/00/velodyne/000000.bin", "nuscenes_lidarseg/data/data0/points.bin"}) {
    const io::PointCloud c = io::read_point_cloud(kData + rel);
    const SegmentResult a = gpu.segment(c.data.data(), c.size(), {true}), b = cpu.segment(c.data.data(), c.size(), {true});
    EXPECT_EQ(a.kept_points, b.kept_points) << rel;
    ASSERT_EQ(a.labels.size(), b.labels.size()) << rel;
    ASSERT_EQ(a.probabilities.size(), b.probabilities.size()) << rel;
    int64_t same = 0;
    for (size_t i = 0; i < a.labels.size(); ++i) same += a.labels[i] == b.labels[i];
    double worst = 0;
    for (size_t i = 0; i < a.probabilities.size(); ++i)
      worst = std::max(worst, double(std::fabs(a.probabilities[i] - b.probabilities[i])));
    const double agree = double(same) / double(a.labels.size());
    std::printf("cuda vs cpu, strict, %s: %.4f %% of %zu labels agree, max |dp| %.3g\n", rel, 100 * agree,
                a.labels.size(), worst);
    EXPECT_GE(agree, 0.9999) << rel;
    EXPECT_LE(worst, 1e-3) << rel;
  }
}

// Timing the network alone (SegmentOptions::isolate_network: no overlap with the pre-processing
// or the up-sampling search) changes only when things run: the same labels and probabilities,
// bit for bit (the kernels are deterministic).
TEST(CudaPipeline, IsolatedNetworkGivesTheSameResult) {
  if (!have_cuda()) GTEST_SKIP() << "no CUDA device";
  const Pipeline gpu = Pipeline::load(kTrained, "", Device::CUDA, Precision::FP16);
  const io::PointCloud c = io::read_point_cloud(kData + "semantickitti/sequences/00/velodyne/000000.bin");
  SegmentOptions isolated;
  isolated.probabilities = isolated.isolate_network = true;
  const SegmentResult a = gpu.segment(c.data.data(), c.size(), {true}), b = gpu.segment(c.data.data(), c.size(), isolated);
  EXPECT_EQ(a.labels, b.labels);
  EXPECT_EQ(a.probabilities, b.probabilities);
}

#ifdef WAFFLE_WITH_CUDA
// The trunk's kernels launched chained (kernels/cuda/pdl.cuh: each may start while the one before
// it finishes) change only when they start: the trained L12's TF32 and fp16 labels and
// probabilities on a real scan are those of unchained launches, bit for bit, three runs each (a
// read of the chain's data before a kernel's wait would show as a difference, at least in some
// run).
TEST(CudaPipeline, ChainedLaunchesGiveTheSameResult) {
  if (!have_cuda()) GTEST_SKIP() << "no CUDA device";
  struct Restore {
    bool before = kernels::cuda::set_chained_launches(false);
    ~Restore() { kernels::cuda::set_chained_launches(before); }
  } restore;
  const io::PointCloud c = io::read_point_cloud(kData + "semantickitti/sequences/00/velodyne/000000.bin");
  SegmentOptions o;
  o.probabilities = o.isolate_network = true;
  for (const Precision p : {Precision::TF32, Precision::FP16}) {
    SCOPED_TRACE(p == Precision::TF32 ? "tf32" : "fp16");
    const Pipeline gpu = Pipeline::load(kTrained, "", Device::CUDA, p);
    kernels::cuda::set_chained_launches(false);
    const SegmentResult unchained = gpu.segment(c.data.data(), c.size(), o);
    kernels::cuda::set_chained_launches(true);
    for (int run = 0; run < 3; ++run) {
      const SegmentResult chained = gpu.segment(c.data.data(), c.size(), o);
      EXPECT_EQ(chained.labels, unchained.labels) << "run " << run;
      EXPECT_EQ(chained.probabilities, unchained.probabilities) << "run " << run;
    }
    EXPECT_TRUE(kernels::cuda::set_chained_launches(true)) << "the runtime refused the chained launches";
  }
}
#endif

// The accuracy bar for the fast modes, with the trained L12 weights (the labels of an
// untrained network sit on near ties that say nothing about a real model).
void check_fast_mode(Precision mode, const char* name) {
  const Pipeline strict = Pipeline::load(kTrained, "", Device::CUDA, Precision::Strict);
  const Pipeline fast = Pipeline::load(kTrained, "", Device::CUDA, mode);
  int64_t total = 0, same_total = 0, differs = 0;
  for (const std::string& rel : real_scans()) {
    const io::PointCloud c = io::read_point_cloud(kData + rel);
    const SegmentResult a = strict.segment(c.data.data(), c.size(), {true}),
                        b = fast.segment(c.data.data(), c.size(), {true});
    ASSERT_EQ(a.labels.size(), b.labels.size()) << rel;
    int64_t same = 0;
    for (size_t i = 0; i < a.labels.size(); ++i) same += a.labels[i] == b.labels[i];
    differs += a.probabilities != b.probabilities;
    const double agree = double(same) / double(a.labels.size());
    std::printf("%s vs strict, %s: %lld points, %.4f %% agree\n", name, rel.c_str(), (long long)a.labels.size(),
                100 * agree);
    EXPECT_GE(agree, 0.999) << rel;
    total += int64_t(a.labels.size());
    same_total += same;
  }
  // Without this the test would pass if the fast mode silently ran strict.
  EXPECT_GT(differs, 0) << name << " gave the strict probabilities bit for bit on every scan";
  std::printf("%s vs strict, all scans: %lld points, %.4f %% agree\n", name, (long long)total,
              100.0 * double(same_total) / double(total));
}

TEST(CudaFastMode, Tf32LabelsAgreeWithStrictOnEveryRealScan) {
  if (!have_cuda()) GTEST_SKIP() << "no CUDA device";
  check_fast_mode(Precision::TF32, "tf32");
}

TEST(CudaFastMode, Fp16LabelsAgreeWithStrictOnEveryRealScan) {
  if (!have_cuda()) GTEST_SKIP() << "no CUDA device";
  check_fast_mode(Precision::FP16, "fp16");
}

}  // namespace
}  // namespace waffle
