// Our weight format (safetensors layout): reading a file written by Python (every dtype, values
// from formulas recomputed here), round trips of every dtype, the atomic writer (an existing
// file survives a failed write), and refusal of corrupt headers with specific messages.
#include <gtest/gtest.h>

#include "tests/test_util.h"
#include <signal.h>
#include <stdlib.h>
#include <sys/resource.h>

#include <cmath>
#include <cstring>
#include <filesystem>
#include <fstream>
#include <functional>
#include <nlohmann/json.hpp>
#include <random>

#include "engine/error.h"
#include "io/safetensors.h"
#include "io/torch_checkpoint.h"

namespace waffle::io {
namespace {

namespace fs = std::filesystem;

const auto fixture = test::pth_fixture;

using test::error_of;

std::string read_file(const std::string& path) {
  std::ifstream f(path, std::ios::binary);
  return std::string(std::istreambuf_iterator<char>(f), {});
}

// A fresh directory per test, removed afterwards.
class TempDir {
 public:
  TempDir() {
    std::string t = (fs::temp_directory_path() / "waffle_st_XXXXXX").string();
    path_ = ::mkdtemp(t.data());
  }
  ~TempDir() { fs::remove_all(path_); }
  std::string file(const std::string& name) const { return path_ + "/" + name; }
  size_t count() const { return static_cast<size_t>(std::distance(fs::directory_iterator(path_), {})); }

 private:
  std::string path_;
};

template <class T>
T value_at(const Tensor& t, int64_t i) {
  T v;
  std::memcpy(&v, static_cast<const uint8_t*>(t.data_ptr()) + i * sizeof(T), sizeof(T));
  return v;
}

// IEEE half bits of a float that half represents exactly (normal numbers only).
uint16_t exact_half_bits(float x) {
  int e = 0;
  const float m = std::frexp(std::fabs(x), &e);  // |x| = m * 2^e, m in [0.5, 1)
  const uint16_t mant = static_cast<uint16_t>((m * 2.0f - 1.0f) * 1024.0f);
  return static_cast<uint16_t>((x < 0 ? 0x8000 : 0) | ((e - 1 + 15) << 10) | mant);
}

TEST(Safetensors, ReadsEveryDtypeWrittenByPython) {
  const SafetensorsFile f = load_safetensors(fixture("dtypes.safetensors"));
  const char* names[] = {"f32", "f64", "f16", "bf16", "i64", "i32", "u8", "empty"};
  ASSERT_EQ(f.tensors.size(), 8u);
  for (size_t k = 0; k < 8; ++k) EXPECT_EQ(f.tensors[k].first, names[k]);
  const Tensor &f32 = f.tensors[0].second, &f64 = f.tensors[1].second, &f16 = f.tensors[2].second,
               &bf16 = f.tensors[3].second, &i64 = f.tensors[4].second, &i32 = f.tensors[5].second,
               &u8 = f.tensors[6].second, &empty = f.tensors[7].second;
  EXPECT_EQ(f32.shape(), (Shape{2, 3}));
  EXPECT_EQ(f64.shape(), (Shape{3, 2}));
  EXPECT_EQ(bf16.shape(), (Shape{1, 6}));
  EXPECT_EQ(empty.shape(), (Shape{0, 4}));
  EXPECT_EQ(f16.dtype(), DType::F16);
  EXPECT_EQ(bf16.dtype(), DType::BF16);
  EXPECT_EQ(u8.dtype(), DType::U8);
  for (int64_t i = 0; i < 6; ++i) {
    const double v = (static_cast<double>(i) - 2.5) * 0.25;
    EXPECT_EQ(value_at<float>(f32, i), static_cast<float>(v));
    EXPECT_EQ(value_at<double>(f64, i), v);
    EXPECT_EQ(value_at<uint16_t>(f16, i), exact_half_bits(static_cast<float>(v)));
    uint32_t fbits;
    const float fv = static_cast<float>(v);
    std::memcpy(&fbits, &fv, 4);
    EXPECT_EQ(value_at<uint16_t>(bf16, i), fbits >> 16);
    EXPECT_EQ(value_at<int64_t>(i64, i), i * 1000000007LL - 3);
    EXPECT_EQ(value_at<int32_t>(i32, i), static_cast<int32_t>(-7 * i + 1));
    EXPECT_EQ(value_at<uint8_t>(u8, i), (37 * i) % 256);
  }
  ASSERT_EQ(f.metadata.size(), 2u);
  EXPECT_EQ(f.metadata[0], (std::pair<std::string, std::string>("format", "waffle")));
  EXPECT_EQ(f.metadata[1], (std::pair<std::string, std::string>("note", "dtypes")));
}

TEST(Safetensors, RoundTripsEveryDtype) {
  TempDir dir;
  std::mt19937 rng(7);
  StateDict sd;
  const DType dtypes[] = {DType::F32, DType::F64, DType::F16, DType::BF16, DType::I64, DType::I32, DType::U8};
  const Shape shapes[] = {{3, 5}, {7}, {2, 1, 3}, {}, {4, 0}};
  for (DType dt : dtypes) {
    for (const Shape& s : shapes) {
      std::vector<uint8_t> raw(static_cast<size_t>(shape_numel(s)) * safetensors_element_size(dt));
      for (uint8_t& b : raw) b = static_cast<uint8_t>(rng());
      sd.emplace_back(str("t_", safetensors_dtype_name(dt), "_", sd.size()), Tensor::from_host(raw.data(), s, dt));
    }
  }
  const Metadata meta = {{"epoch", "12"}, {"model", "waffleandrange"}};
  const std::string path = dir.file("w.safetensors");
  save_safetensors(path, sd, meta);

  const SafetensorsFile back = load_safetensors(path);
  ASSERT_EQ(back.tensors.size(), sd.size());
  for (size_t k = 0; k < sd.size(); ++k) {
    SCOPED_TRACE(sd[k].first);
    EXPECT_EQ(back.tensors[k].first, sd[k].first);  // data order = the order given
    EXPECT_EQ(back.tensors[k].second.dtype(), sd[k].second.dtype());
    EXPECT_EQ(back.tensors[k].second.shape(), sd[k].second.shape());
    ASSERT_EQ(back.tensors[k].second.nbytes(), sd[k].second.nbytes());
    if (sd[k].second.nbytes() > 0) {
      EXPECT_EQ(std::memcmp(back.tensors[k].second.data_ptr(), sd[k].second.data_ptr(), sd[k].second.nbytes()), 0);
    }
  }
  EXPECT_EQ(back.metadata, meta);

  // The layout, checked independently of our reader: LE length, padded JSON, exact data size.
  const std::string bytes = read_file(path);
  uint64_t n = 0;
  for (int k = 7; k >= 0; --k) n = (n << 8) | static_cast<uint8_t>(bytes[k]);
  EXPECT_EQ(n % 8, 0u);
  const nlohmann::json h = nlohmann::json::parse(bytes.substr(8, n));
  size_t total = 0;
  for (const auto& [name, t] : sd) total += t.nbytes();
  EXPECT_EQ(bytes.size(), 8 + n + total);
  EXPECT_EQ(h["__metadata__"]["model"], "waffleandrange");
  EXPECT_EQ(h["t_BF16_18"]["dtype"], "BF16");
  EXPECT_EQ(h["t_BF16_15"]["shape"], nlohmann::json::array({3, 5}));
  EXPECT_EQ(dir.count(), 1u);  // no temporary file left behind
}

TEST(Safetensors, WritesViewsAsContiguousData) {
  TempDir dir;
  std::vector<float> v(12);
  for (int k = 0; k < 12; ++k) v[k] = static_cast<float>(k);
  const Tensor base = Tensor::from_vector(v, {3, 4});
  save_safetensors(dir.file("t.safetensors"), {{"t", base.transpose(0, 1)}});
  const SafetensorsFile back = load_safetensors(dir.file("t.safetensors"));
  const Tensor& t = back.tensors[0].second;
  ASSERT_EQ(t.shape(), (Shape{4, 3}));
  for (int i = 0; i < 4; ++i)
    for (int j = 0; j < 3; ++j) EXPECT_EQ(value_at<float>(t, i * 3 + j), static_cast<float>(j * 4 + i));
}

TEST(Safetensors, CheckpointConvertsLosslessly) {
  TempDir dir;
  const TorchCheckpoint ck = load_torch_checkpoint(fixture("war_f8_l2.pth"));
  save_safetensors(dir.file("m.safetensors"), ck.state, {{"epoch", std::to_string(*ck.epoch)}});
  const SafetensorsFile back = load_safetensors(dir.file("m.safetensors"));
  ASSERT_EQ(back.tensors.size(), ck.state.size());
  for (size_t k = 0; k < ck.state.size(); ++k) {
    EXPECT_EQ(back.tensors[k].first, ck.state[k].first);
    ASSERT_EQ(back.tensors[k].second.nbytes(), ck.state[k].second.nbytes());
    if (ck.state[k].second.nbytes() > 0) {
      EXPECT_EQ(std::memcmp(back.tensors[k].second.data_ptr(), ck.state[k].second.data_ptr(), ck.state[k].second.nbytes()), 0);
    }
  }
}

// A write that fails halfway (the file-size limit makes write() fail with EFBIG, even as root)
// leaves the existing file byte-for-byte intact and no temporary file behind.
TEST(Safetensors, FailedWriteLeavesExistingFileIntact) {
  TempDir dir;
  const std::string path = dir.file("model.safetensors");
  save_safetensors(path, {{"old", Tensor::full({4}, 1.5)}}, {{"v", "1"}});
  const std::string before = read_file(path);

  rlimit old{};
  ASSERT_EQ(::getrlimit(RLIMIT_FSIZE, &old), 0);
  rlimit small = old;
  small.rlim_cur = 64 * 1024;
  auto* prev = ::signal(SIGXFSZ, SIG_IGN);
  ASSERT_EQ(::setrlimit(RLIMIT_FSIZE, &small), 0);
  const std::string msg = error_of([&] { save_safetensors(path, {{"big", Tensor::zeros({1 << 18})}}); });
  ::setrlimit(RLIMIT_FSIZE, &old);
  ::signal(SIGXFSZ, prev);

  EXPECT_NE(msg.find("write failed"), std::string::npos) << msg;
  EXPECT_NE(msg.find("left untouched"), std::string::npos) << msg;
  EXPECT_EQ(read_file(path), before);
  EXPECT_EQ(dir.count(), 1u);
  EXPECT_EQ(load_safetensors(path).tensors[0].first, "old");
}

TEST(Safetensors, UnwritableTargetsGiveClearErrors) {
  TempDir dir;
  const std::string path = dir.file("keep.safetensors");
  save_safetensors(path, {{"a", Tensor::full({2}, 3.0)}});
  const std::string before = read_file(path);
  EXPECT_NE(error_of([&] { save_safetensors(path, {{"a", Tensor()}}); }).find("tensor 'a' is undefined"), std::string::npos);
  EXPECT_NE(error_of([&] { save_safetensors(path, {{"a", Tensor::zeros({1})}, {"a", Tensor::zeros({1})}}); })
                .find("two tensors are named 'a'"),
            std::string::npos);
  EXPECT_EQ(read_file(path), before);
  for (const std::string target : {"/proc/waffle.safetensors", "/nonexistent_waffle_dir/w.safetensors"}) {
    const std::string msg = error_of([&] { save_safetensors(target, {{"a", Tensor::zeros({1})}}); });
    EXPECT_NE(msg.find(target), std::string::npos) << msg;
    EXPECT_NE(msg.find("cannot create a temporary file"), std::string::npos) << msg;
  }
}

// ---------------------------------------------------------------- corrupt files
std::string le64(uint64_t n) {
  std::string s(8, '\0');
  for (int k = 0; k < 8; ++k) s[k] = static_cast<char>(n >> (8 * k));
  return s;
}

struct CorruptCase {
  const char* label;
  std::string file;
  const char* message;
};

std::string with_header(const std::string& h, size_t data_bytes) { return le64(h.size()) + h + std::string(data_bytes, '\0'); }

TEST(Safetensors, CorruptHeadersAreRefused) {
  const std::string f32x4 = R"("dtype":"F32","shape":[4])";
  std::string seventy_ones = "1";
  for (int k = 1; k < 70; ++k) seventy_ones += ",1";
  const CorruptCase cases[] = {
      {"short", std::string(5, '\0'), "only 5 bytes: truncated"},
      {"length past end", le64(1000) + "{}", "runs past the end of the file"},
      {"huge length", le64(200'000'000) + "{}", "exceeds the limit"},
      {"not an object", with_header("[1, 2]  ", 0), "not a JSON object"},
      {"bad json", with_header(R"({"a": {"dtype": )", 0), "not valid JSON"},
      {"bad utf8", with_header("{\"\xff\":{}}", 0), "not valid JSON"},
      {"dtype", with_header(R"({"a":{"dtype":"F8","shape":[1],"data_offsets":[0,1]}})", 1), "dtype 'F8' is not supported"},
      {"negative dim", with_header(R"({"a":{"dtype":"U8","shape":[-1],"data_offsets":[0,1]}})", 1), "not a non-negative integer"},
      {"float dim", with_header(R"({"a":{"dtype":"U8","shape":[1.5],"data_offsets":[0,1]}})", 1), "not a non-negative integer"},
      {"size mismatch", with_header(R"({"a":{"dtype":"F32","shape":[2,2],"data_offsets":[0,8]}})", 8), "needs 16 bytes"},
      {"overlap", with_header("{\"a\":{" + f32x4 + R"(,"data_offsets":[0,16]},"b":{)" + f32x4 + R"(,"data_offsets":[8,24]}})", 24), "overlaps"},
      {"out of range", with_header("{\"a\":{" + f32x4 + R"(,"data_offsets":[0,16]}})", 8), "lie outside the data section"},
      {"reversed", with_header(R"({"a":{"dtype":"U8","shape":[0],"data_offsets":[4,0]}})", 4), "lie outside"},
      {"gap", with_header("{\"a\":{" + f32x4 + R"(,"data_offsets":[0,16]},"b":{)" + f32x4 + R"(,"data_offsets":[20,36]}})", 36), "belong to no tensor"},
      {"trailing", with_header("{\"a\":{" + f32x4 + R"(,"data_offsets":[0,16]}})", 20), "the tensors cover 16"},
      {"metadata", with_header(R"({"__metadata__":{"x":1}})", 0), "__metadata__ value of 'x'"},
      {"duplicate", with_header("{\"a\":{" + f32x4 + R"(,"data_offsets":[0,16]},"a":{)" + f32x4 + R"(,"data_offsets":[0,16]}})", 16), "names 'a' twice"},
      {"deep", with_header(R"({"a":{"b":{"c":{}}}})", 0), "nested deeper"},
      {"missing field", with_header(R"({"a":{"dtype":"F32","shape":[1]}})", 4), "lacks one of"},
      {"many dims", with_header(R"({"a":{"dtype":"U8","shape":[)" + seventy_ones + R"(],"data_offsets":[0,1]}})", 1), "more than 64 items"},
      {"overflow", with_header(R"({"a":{"dtype":"F32","shape":[4294967296,4294967296,4],"data_offsets":[0,4]}})", 4), "overflows"},
  };
  for (const CorruptCase& c : cases) {
    SCOPED_TRACE(c.label);
    const Bytes b(reinterpret_cast<const uint8_t*>(c.file.data()), c.file.size());
    const std::string msg = error_of([&] { parse_safetensors(b, "bad.safetensors"); });
    EXPECT_TRUE(msg.starts_with("bad.safetensors: ")) << msg;
    EXPECT_NE(msg.find(c.message), std::string::npos) << "want '" << c.message << "' in: " << msg;
  }
}

TEST(Safetensors, EveryTruncationIsRefused) {
  const std::string data = read_file(fixture("dtypes.safetensors"));
  for (size_t n = 0; n < data.size(); ++n) {
    EXPECT_THROW(parse_safetensors(Bytes(reinterpret_cast<const uint8_t*>(data.data()), n), "cut"), Error) << n;
  }
}

}  // namespace
}  // namespace waffle::io
