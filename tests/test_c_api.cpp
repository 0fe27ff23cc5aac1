// The C API (model/waffle_c.h, installed as <waffle.h>): on a real scan it gives exactly the
// C++ Pipeline's labels and probabilities; bad inputs give a status and the message the C++
// API would throw (or one naming the argument), never a crash or an exception; several threads
// sharing one model agree with the serial result; the last-error message is per thread.
#include <gtest/gtest.h>

#include <cmath>
#include <string>
#include <thread>
#include <vector>

#include "io/point_cloud.h"
#include "kernels/device.h"
#include "model/pipeline.h"
#include "model/waffle_c.h"

namespace waffle {
namespace {

const std::string kModel = std::string(WAFFLE_SOURCE_DIR) + "/tests/fixtures/model/";
// WaffleIron L4 F32 (LayerNorm), its config stored in the file: a full scan in about a second.
const std::string kWeights = kModel + "wi_l4_f32_ln.weights.safetensors";

std::string scan_path(const char* seq_frame) {
  return std::string(WAFFLE_SHARED_DATA) + "/semantickitti/sequences/" + seq_frame + ".bin";
}

// Owns a waffle_model for a test; fails the test (with the library's message) if create fails.
struct CModel {
  waffle_model* m = nullptr;
  explicit CModel(const std::string& weights, const char* config = nullptr) {
    const waffle_status s = waffle_model_create(weights.c_str(), config, WAFFLE_DEVICE_CPU,
                                                WAFFLE_PRECISION_STRICT, &m);
    EXPECT_EQ(s, WAFFLE_OK) << waffle_last_error();
    EXPECT_STREQ(waffle_last_error(), "");
  }
  ~CModel() { waffle_model_free(m); }
  CModel(const CModel&) = delete;
  CModel& operator=(const CModel&) = delete;
};

// The C++ exception text of f(), "" if it does not throw.
template <class F>
std::string cpp_error(F&& f) {
  try {
    f();
  } catch (const Error& e) {
    return e.what();
  }
  return "";
}

TEST(CApi, SameLabelsAndProbabilitiesAsTheCppPipelineOnARealScan) {
  const io::PointCloud cloud = io::read_point_cloud(scan_path("00/velodyne/000000"));
  const int64_t n = cloud.size();
  const Pipeline p = Pipeline::load(kWeights, "", Device::CPU);
  SegmentOptions opt;
  opt.probabilities = true;
  const SegmentResult want = p.segment(cloud.data.data(), n, opt);

  CModel c(kWeights);
  ASSERT_NE(c.m, nullptr);
  const int32_t C = waffle_model_classes(c.m);
  EXPECT_EQ(C, p.config().classes);
  EXPECT_STREQ(waffle_last_error(), "");
  std::vector<int32_t> labels(n, -1);
  std::vector<float> probs(n * C, -1.f);
  ASSERT_EQ(waffle_model_segment(c.m, cloud.data.data(), n, labels.data(), probs.data()), WAFFLE_OK)
      << waffle_last_error();
  EXPECT_STREQ(waffle_last_error(), "");
  // The same computation on the same thread count: bit for bit.
  EXPECT_EQ(labels, want.labels);
  EXPECT_EQ(probs, want.probabilities);
  // And consistent in themselves: rows sum to 1 and their argmax is the label.
  for (int64_t i = 0; i < n; i += 499) {
    double sum = 0;
    int best = 0;
    for (int c2 = 0; c2 < C; ++c2) {
      sum += probs[i * C + c2];
      if (probs[i * C + c2] > probs[i * C + best]) best = c2;
    }
    EXPECT_NEAR(sum, 1.0, 1e-5) << "point " << i;
    EXPECT_EQ(best, labels[i]) << "point " << i;
  }

  // Labels alone (probabilities NULL) are the same labels.
  std::vector<int32_t> only(n, -1);
  ASSERT_EQ(waffle_model_segment(c.m, cloud.data.data(), n, only.data(), nullptr), WAFFLE_OK)
      << waffle_last_error();
  EXPECT_EQ(only, want.labels);
}

TEST(CApi, AnExplicitConfigGivesTheSameModelAsTheStoredOne) {
  const io::PointCloud cloud = io::read_point_cloud(scan_path("00/velodyne/000000"));
  const int64_t n = 20000;  // a real part of the scan is enough here
  CModel stored(kWeights), given(kWeights, (kModel + "wi_l4_f32_ln.yaml").c_str());
  ASSERT_NE(given.m, nullptr);
  std::vector<int32_t> a(n), b(n);
  ASSERT_EQ(waffle_model_segment(stored.m, cloud.data.data(), n, a.data(), nullptr), WAFFLE_OK);
  ASSERT_EQ(waffle_model_segment(given.m, cloud.data.data(), n, b.data(), nullptr), WAFFLE_OK);
  EXPECT_EQ(a, b);
}

TEST(CApi, OnTheGpuTheSameAsTheCppPipelineOnTheGpu) {
  if (kernels::cuda::device_count() == 0) GTEST_SKIP() << "no CUDA device";
  const io::PointCloud cloud = io::read_point_cloud(scan_path("00/velodyne/000000"));
  const int64_t n = cloud.size();
  const Pipeline p = Pipeline::load(kWeights, "", Device::CUDA);
  SegmentOptions opt;
  opt.probabilities = true;
  const SegmentResult want = p.segment(cloud.data.data(), n, opt);
  waffle_model* m = nullptr;
  ASSERT_EQ(waffle_model_create(kWeights.c_str(), nullptr, WAFFLE_DEVICE_CUDA, WAFFLE_PRECISION_STRICT, &m),
            WAFFLE_OK)
      << waffle_last_error();
  const int32_t C = waffle_model_classes(m);
  std::vector<int32_t> labels(n, -1);
  std::vector<float> probs(n * C, -1.f);
  EXPECT_EQ(waffle_model_segment(m, cloud.data.data(), n, labels.data(), probs.data()), WAFFLE_OK)
      << waffle_last_error();
  waffle_model_free(m);
  // The CUDA ops are bitwise deterministic (tests/test_op_cuda.cpp), so the same calls agree exactly.
  EXPECT_EQ(labels, want.labels);
  EXPECT_EQ(probs, want.probabilities);
}

TEST(CApi, BadModelFilesGiveAStatusAndTheCppMessage) {
  const std::string missing = kModel + "no_such_model.safetensors";
  waffle_model* m = reinterpret_cast<waffle_model*>(&m);  // must be reset to NULL on failure
  EXPECT_EQ(waffle_model_create(missing.c_str(), nullptr, WAFFLE_DEVICE_CPU, WAFFLE_PRECISION_STRICT, &m),
            WAFFLE_ERROR_FAILED);
  EXPECT_EQ(m, nullptr);
  const std::string want = cpp_error([&] { Pipeline::load(missing, "", Device::CPU); });
  ASSERT_FALSE(want.empty());
  EXPECT_EQ(std::string(waffle_last_error()), "waffle_model_create: " + want);
  EXPECT_NE(std::string(waffle_last_error()).find(missing), std::string::npos) << waffle_last_error();

  const std::string bad_config = kModel + "no_such_config.yaml";
  EXPECT_EQ(waffle_model_create(kWeights.c_str(), bad_config.c_str(), WAFFLE_DEVICE_CPU,
                                WAFFLE_PRECISION_STRICT, &m),
            WAFFLE_ERROR_FAILED);
  EXPECT_EQ(m, nullptr);
  EXPECT_NE(std::string(waffle_last_error()).find(bad_config), std::string::npos) << waffle_last_error();

  // A file that is not a model at all (a config where the weights go).
  const std::string yaml = kModel + "wi_l4_f32_ln.yaml";
  EXPECT_EQ(waffle_model_create(yaml.c_str(), nullptr, WAFFLE_DEVICE_CPU, WAFFLE_PRECISION_STRICT, &m),
            WAFFLE_ERROR_FAILED);
  EXPECT_EQ(m, nullptr);
  EXPECT_NE(std::string(waffle_last_error()).find("unknown file type"), std::string::npos) << waffle_last_error();
}

TEST(CApi, BadCreateArgumentsGiveAStatusAndNameTheArgument) {
  waffle_model* m = nullptr;
  EXPECT_EQ(waffle_model_create(kWeights.c_str(), nullptr, WAFFLE_DEVICE_CPU, WAFFLE_PRECISION_STRICT, nullptr),
            WAFFLE_ERROR_ARGUMENT);
  EXPECT_NE(std::string(waffle_last_error()).find("out is NULL"), std::string::npos) << waffle_last_error();
  EXPECT_EQ(waffle_model_create(nullptr, nullptr, WAFFLE_DEVICE_CPU, WAFFLE_PRECISION_STRICT, &m),
            WAFFLE_ERROR_ARGUMENT);
  EXPECT_NE(std::string(waffle_last_error()).find("weights_path"), std::string::npos) << waffle_last_error();
  EXPECT_EQ(waffle_model_create("", nullptr, WAFFLE_DEVICE_CPU, WAFFLE_PRECISION_STRICT, &m),
            WAFFLE_ERROR_ARGUMENT);
  EXPECT_EQ(waffle_model_create(kWeights.c_str(), nullptr, static_cast<waffle_device>(7),
                                WAFFLE_PRECISION_STRICT, &m),
            WAFFLE_ERROR_ARGUMENT);
  EXPECT_NE(std::string(waffle_last_error()).find("device"), std::string::npos) << waffle_last_error();
  EXPECT_EQ(waffle_model_create(kWeights.c_str(), nullptr, WAFFLE_DEVICE_CPU,
                                static_cast<waffle_precision>(-1), &m),
            WAFFLE_ERROR_ARGUMENT);
  EXPECT_NE(std::string(waffle_last_error()).find("precision"), std::string::npos) << waffle_last_error();
  EXPECT_EQ(waffle_model_create(kWeights.c_str(), nullptr, WAFFLE_DEVICE_CPU, static_cast<waffle_precision>(3), &m),
            WAFFLE_ERROR_ARGUMENT);
  EXPECT_EQ(m, nullptr);
  // Every listed precision is accepted (the CPU computes all of them in fp32).
  for (waffle_precision p : {WAFFLE_PRECISION_TF32, WAFFLE_PRECISION_FP16}) {
    EXPECT_EQ(waffle_model_create(kWeights.c_str(), nullptr, WAFFLE_DEVICE_CPU, p, &m), WAFFLE_OK) << waffle_last_error();
    waffle_model_free(m);
    m = nullptr;
  }
  if (kernels::cuda::device_count() == 0) {  // no GPU (or no CUDA in this build): a clear refusal
    EXPECT_EQ(waffle_model_create(kWeights.c_str(), nullptr, WAFFLE_DEVICE_CUDA, WAFFLE_PRECISION_STRICT, &m),
              WAFFLE_ERROR_FAILED);
    EXPECT_EQ(m, nullptr);
    EXPECT_NE(std::string(waffle_last_error()).find("use WAFFLE_DEVICE_CPU"), std::string::npos)
        << waffle_last_error();
  }
  EXPECT_EQ(waffle_model_classes(nullptr), -1);
  EXPECT_NE(std::string(waffle_last_error()).find("model is NULL"), std::string::npos) << waffle_last_error();
  waffle_model_free(nullptr);  // allowed, does nothing
}

TEST(CApi, BadScansGiveAStatusAndLeaveTheBuffersAlone) {
  CModel c(kWeights);
  ASSERT_NE(c.m, nullptr);
  const int32_t C = waffle_model_classes(c.m);
  std::vector<float> pts{1, 2, 3, 0, NAN, 0, 0, 0};
  std::vector<int32_t> labels(2, -7);
  std::vector<float> probs(2 * C, -7.f);
  const std::vector<int32_t> labels0 = labels;
  const std::vector<float> probs0 = probs;

  EXPECT_EQ(waffle_model_segment(nullptr, pts.data(), 2, labels.data(), probs.data()), WAFFLE_ERROR_ARGUMENT);
  EXPECT_NE(std::string(waffle_last_error()).find("model is NULL"), std::string::npos) << waffle_last_error();
  EXPECT_EQ(waffle_model_segment(c.m, nullptr, 2, labels.data(), probs.data()), WAFFLE_ERROR_ARGUMENT);
  EXPECT_NE(std::string(waffle_last_error()).find("points is NULL"), std::string::npos) << waffle_last_error();
  EXPECT_EQ(waffle_model_segment(c.m, pts.data(), 2, nullptr, probs.data()), WAFFLE_ERROR_ARGUMENT);
  EXPECT_NE(std::string(waffle_last_error()).find("labels is NULL"), std::string::npos) << waffle_last_error();
  for (int64_t n : {int64_t(0), int64_t(-3)}) {
    EXPECT_EQ(waffle_model_segment(c.m, pts.data(), n, labels.data(), probs.data()), WAFFLE_ERROR_ARGUMENT);
    EXPECT_NE(std::string(waffle_last_error()).find("no points"), std::string::npos) << waffle_last_error();
  }
  EXPECT_EQ(waffle_model_segment(c.m, pts.data(), INT64_MAX / 2, labels.data(), nullptr), WAFFLE_ERROR_ARGUMENT);
  EXPECT_NE(std::string(waffle_last_error()).find("too large"), std::string::npos) << waffle_last_error();

  // NaN: the Pipeline's own message, naming the point and the fix.
  const Pipeline p = Pipeline::load(kWeights, "", Device::CPU);
  EXPECT_EQ(waffle_model_segment(c.m, pts.data(), 2, labels.data(), probs.data()), WAFFLE_ERROR_FAILED);
  const std::string nan_msg = cpp_error([&] { p.segment(pts.data(), 2); });
  ASSERT_NE(nan_msg.find("NaN"), std::string::npos) << nan_msg;
  EXPECT_EQ(std::string(waffle_last_error()), "waffle_model_segment: " + nan_msg);

  std::vector<float> few(4 * 5, 1.f);  // 5 identical points: one voxel
  std::vector<int32_t> few_labels(5, -7);
  EXPECT_EQ(waffle_model_segment(c.m, few.data(), 5, few_labels.data(), nullptr), WAFFLE_ERROR_FAILED);
  EXPECT_NE(std::string(waffle_last_error()).find("remain after voxels"), std::string::npos) << waffle_last_error();
  EXPECT_EQ(few_labels, std::vector<int32_t>(5, -7));

  EXPECT_EQ(labels, labels0);
  EXPECT_EQ(probs, probs0);
  // The model still works after all that, and success clears the message.
  const io::PointCloud cloud = io::read_point_cloud(scan_path("00/velodyne/000000"));
  std::vector<int32_t> ok(5000);
  EXPECT_EQ(waffle_model_segment(c.m, cloud.data.data(), 5000, ok.data(), nullptr), WAFFLE_OK) << waffle_last_error();
  EXPECT_STREQ(waffle_last_error(), "");
}

TEST(CApi, OneModelServesSeveralThreadsAtOnce) {
  const io::PointCloud cloud = io::read_point_cloud(scan_path("07/velodyne/000964"));
  const int64_t n = cloud.size();
  CModel c(kWeights);
  ASSERT_NE(c.m, nullptr);
  const int32_t C = waffle_model_classes(c.m);
  std::vector<int32_t> serial(n);
  std::vector<float> serial_probs(n * C);
  ASSERT_EQ(waffle_model_segment(c.m, cloud.data.data(), n, serial.data(), serial_probs.data()), WAFFLE_OK)
      << waffle_last_error();

  struct Out {
    std::vector<int32_t> labels;
    std::vector<float> probs;
    waffle_status status = WAFFLE_ERROR_INTERNAL;
    std::string error = "not run";
  };
  std::vector<Out> outs(3);
  std::vector<std::thread> threads;
  for (auto& o : outs)
    threads.emplace_back([&] {
      o.labels.assign(n, -1);
      o.probs.assign(n * C, -1.f);
      o.status = waffle_model_segment(c.m, cloud.data.data(), n, o.labels.data(), o.probs.data());
      o.error = waffle_last_error();
    });
  for (auto& t : threads) t.join();
  for (const Out& o : outs) {
    EXPECT_EQ(o.status, WAFFLE_OK) << o.error;
    EXPECT_EQ(o.error, "");
    EXPECT_EQ(o.labels, serial);
    EXPECT_EQ(o.probs, serial_probs);
  }
}

TEST(CApi, TheLastErrorIsPerThread) {
  waffle_model* m = nullptr;
  ASSERT_EQ(waffle_model_create(nullptr, nullptr, WAFFLE_DEVICE_CPU, WAFFLE_PRECISION_STRICT, &m),
            WAFFLE_ERROR_ARGUMENT);
  const std::string mine = waffle_last_error();
  std::string theirs_before, theirs_after;
  std::thread t([&] {
    theirs_before = waffle_last_error();
    waffle_model_classes(nullptr);
    theirs_after = waffle_last_error();
  });
  t.join();
  EXPECT_EQ(theirs_before, "");
  EXPECT_NE(theirs_after.find("waffle_model_classes"), std::string::npos) << theirs_after;
  EXPECT_EQ(std::string(waffle_last_error()), mine);
}

TEST(CApi, StatusNamesAndVersion) {
  EXPECT_STREQ(waffle_status_name(WAFFLE_OK), "WAFFLE_OK");
  EXPECT_STREQ(waffle_status_name(WAFFLE_ERROR_FAILED), "WAFFLE_ERROR_FAILED");
  EXPECT_STREQ(waffle_status_name(static_cast<waffle_status>(99)), "unknown waffle_status");
  EXPECT_STRNE(waffle_version(), "unknown");
  EXPECT_NE(std::string(waffle_version()).find('.'), std::string::npos);
}

}  // namespace
}  // namespace waffle
