// Point and label files (io/point_cloud.h, io/label_io.h) on the real files of shared/data,
// round-trips of PCD / PLY written here from a real scan, hand-made files with unusual
// layouts, and broken copies (truncated, NaN, wrong counts...) in a temporary folder, which
// must raise a waffle::Error naming the file.
#include <gtest/gtest.h>
#include <unistd.h>

#include <cmath>
#include <cstring>
#include <filesystem>
#include <functional>
#include <fstream>
#include <string>
#include <vector>

#include "engine/error.h"
#include "io/label_io.h"
#include "io/point_cloud.h"

namespace {

namespace fs = std::filesystem;
using waffle::io::PointCloud;
using waffle::io::PointFormat;

std::string data(const std::string& rel) { return std::string(WAFFLE_SHARED_DATA) + "/" + rel; }
const std::string kKitti = "semantickitti/sequences/00/velodyne/000000.bin";
const std::string kKittiLabel = "semantickitti/sequences/00/labels/000000.label";
const std::string kNus = "nuscenes_lidarseg/data/data0/points.bin";
const std::string kNusLabel = "nuscenes_lidarseg/data/data0/ground.bin";
const std::string kNusPcdBin =
    "nuscenes_mmdet3d_demo/samples/LIDAR_TOP/"
    "n015-2018-07-24-11-22-45+0800__LIDAR_TOP__1532402927647951.pcd.bin";

std::string slurp(const std::string& path) {
  std::ifstream f(path, std::ios::binary);
  return std::string(std::istreambuf_iterator<char>(f), {});
}

std::vector<float> raw_floats(const std::string& path) {
  const std::string b = slurp(path);
  std::vector<float> v(b.size() / 4);
  std::memcpy(v.data(), b.data(), v.size() * 4);
  return v;
}

class PointIoFiles : public ::testing::Test {
 protected:
  void SetUp() override {
    dir_ = fs::temp_directory_path() /
           ("waffle_point_io_" + std::to_string(::getpid()) + "_" +
            ::testing::UnitTest::GetInstance()->current_test_info()->name());
    fs::create_directories(dir_);
  }
  void TearDown() override { fs::remove_all(dir_); }
  std::string path(const std::string& name) const { return (dir_ / name).string(); }
  void write(const std::string& name, const std::string& bytes) const {
    std::ofstream(path(name), std::ios::binary) << bytes;
  }
  // Expects an Error whose message names the file and contains `needle`.
  void expect_error(const std::function<void()>& f, const std::string& file,
                    const std::string& needle) const {
    try {
      f();
      ADD_FAILURE() << "no error for " << file;
    } catch (const waffle::Error& e) {
      const std::string m = e.what();
      EXPECT_NE(m.find(file), std::string::npos) << m;
      EXPECT_NE(m.find(needle), std::string::npos) << m;
    }
  }
  fs::path dir_;
};

TEST(PointIo, ReadsRealKittiAndNuscenesScans) {
  const PointCloud k = waffle::io::read_point_cloud(data(kKitti));
  const std::vector<float> kr = raw_floats(data(kKitti));
  ASSERT_EQ(k.size(), 124668);  // MANIFEST.tsv
  EXPECT_EQ(k.data, kr);
  EXPECT_TRUE(k.has_intensity);
  EXPECT_EQ(waffle::io::detect_point_format(data(kKitti)), PointFormat::KittiBin);

  // points.bin fits both 16- and 20-byte records; its integral ring column says nuScenes.
  EXPECT_EQ(waffle::io::detect_point_format(data(kNus)), PointFormat::NuscenesBin);
  const PointCloud n = waffle::io::read_point_cloud(data(kNus));
  const std::vector<float> nr = raw_floats(data(kNus));
  ASSERT_EQ(n.size(), 34720);
  for (int64_t i = 0; i < n.size(); ++i)
    for (int a = 0; a < 4; ++a) ASSERT_EQ(n.row(i)[a], nr[size_t(5 * i + a)]);

  EXPECT_EQ(waffle::io::detect_point_format(data(kNusPcdBin)), PointFormat::NuscenesBin);
  EXPECT_EQ(waffle::io::read_point_cloud(data(kNusPcdBin)).size(), 34688);
  for (int i = 0; i < 10; ++i) {
    const std::string p = data("nuscenes_lidarseg/data/data" + std::to_string(i) + "/points.bin");
    EXPECT_EQ(waffle::io::detect_point_format(p), PointFormat::NuscenesBin) << p;
  }
  for (const char* f : {"kitti_object/training/velodyne/000000.bin", "rellis3d/example/000104.bin",
                        "semantickitti/sequences/07/velodyne/000964.bin"})
    EXPECT_EQ(waffle::io::detect_point_format(data(f)), PointFormat::KittiBin) << f;
}

TEST(PointIo, ReadsOpen3dNpy) {
  const std::string p = data("semantickitti_open3d_npy/kitti_01_points_000000.npy");
  const PointCloud c = waffle::io::read_point_cloud(p);
  ASSERT_EQ(c.size(), 90404);
  EXPECT_FALSE(c.has_intensity);
  const std::string b = slurp(p);
  const size_t hdr = 10 + size_t(uint8_t(b[8])) + (size_t(uint8_t(b[9])) << 8);
  std::vector<float> raw(size_t(3 * c.size()));
  std::memcpy(raw.data(), b.data() + hdr, raw.size() * 4);
  for (int64_t i = 0; i < c.size(); ++i) {
    for (int a = 0; a < 3; ++a) ASSERT_EQ(c.row(i)[a], raw[size_t(3 * i + a)]);
    ASSERT_EQ(c.row(i)[3], 0.0f);
  }
  const auto labels = waffle::io::read_npy_labels(
      data("semantickitti_open3d_npy/kitti_01_labels_000000.npy"), c.size());
  ASSERT_EQ(labels.size(), 90404u);
  for (int32_t l : labels) ASSERT_TRUE(l >= 0 && l <= 19) << l;
  const auto train = waffle::io::learning_to_train(labels, 19);
  for (size_t i = 0; i < labels.size(); ++i)
    ASSERT_EQ(int(train[i]), labels[i] == 0 ? 255 : labels[i] - 1);
}

TEST(PointIo, SemanticKittiLabelsAndMap) {
  const auto map = waffle::io::load_label_map(data("semantic-kitti.yaml"));
  ASSERT_EQ(map.num_classes(), 19);
  const auto raw = waffle::io::read_kitti_labels(data(kKittiLabel), 124668);
  ASSERT_EQ(raw.size(), 124668u);
  const auto bytes = slurp(data(kKittiLabel));
  uint32_t first;
  std::memcpy(&first, bytes.data(), 4);
  EXPECT_EQ(raw[0], first);
  // Pairs read off semantic-kitti.yaml by hand: raw -> learning id -> training id (minus 1).
  const std::vector<std::pair<uint32_t, int>> pairs = {
      {0, 255}, {1, 255}, {10, 0}, {11, 1}, {13, 4}, {40, 8}, {44, 9}, {52, 255}, {60, 8},
      {70, 14}, {81, 18}, {99, 255}, {252, 0}, {254, 5}, {259, 4}, {10 | (7u << 16), 0},
      {1234, 255}};
  std::vector<uint32_t> in;
  for (auto [r, t] : pairs) in.push_back(r);
  const auto tr = waffle::io::kitti_labels_to_train(in, map);
  for (size_t i = 0; i < pairs.size(); ++i) EXPECT_EQ(int(tr[i]), pairs[i].second) << pairs[i].first;
  // Real labels map into 0..18 or 255, and road / car / vegetation are present.
  const auto t = waffle::io::kitti_labels_to_train(raw, map);
  std::vector<int64_t> count(256, 0);
  for (uint8_t v : t) count[v]++;
  for (int c = 19; c < 255; ++c) EXPECT_EQ(count[size_t(c)], 0);
  EXPECT_GT(count[8], 10000);  // road
  EXPECT_GT(count[0], 1000);   // car
  // Back to raw ids with learning_map_inv; 255 -> unlabeled.
  std::vector<int32_t> pred;
  for (int c = 0; c < 19; ++c) pred.push_back(c);
  pred.push_back(255);
  const auto back = waffle::io::train_to_kitti_labels(pred, map);
  const std::vector<uint32_t> inv = {10, 11, 15, 18, 20, 30, 31, 32, 40, 44,
                                     48, 49, 50, 51, 70, 71, 72, 80, 81, 0};
  EXPECT_EQ(back, inv);
  EXPECT_THROW(waffle::io::train_to_kitti_labels({19}, map), waffle::Error);
  EXPECT_EQ(map.class_name(0), "car");
  EXPECT_EQ(map.class_name(18), "traffic-sign");
  // color_map is BGR: car is [245, 150, 100] -> RGB (100, 150, 245).
  EXPECT_EQ(map.class_rgb(0), (std::array<uint8_t, 3>{100, 150, 245}));
}

TEST(PointIo, NuscenesLidarseg) {
  const auto raw = waffle::io::read_nuscenes_lidarseg(data(kNusLabel), 34720);
  ASSERT_EQ(raw.size(), 34720u);
  const auto t = waffle::io::nuscenes_labels_to_train(raw);
  for (size_t i = 0; i < raw.size(); ++i) ASSERT_TRUE(t[i] < 16 || t[i] == 255);
  const std::vector<std::pair<uint8_t, int>> pairs = {
      {0, 255}, {1, 255}, {2, 6},  {3, 6},  {4, 6},  {5, 255}, {6, 6},   {7, 255},
      {8, 255}, {9, 0},   {10, 255}, {11, 255}, {12, 7}, {13, 255}, {14, 1}, {15, 2},
      {16, 2},  {17, 3},  {18, 4},  {19, 255}, {20, 255}, {21, 5}, {22, 8}, {23, 9},
      {24, 10}, {25, 11}, {26, 12}, {27, 13}, {28, 14}, {29, 255}, {30, 15}, {31, 255}};
  std::vector<uint8_t> in;
  for (auto [r, c] : pairs) in.push_back(r);
  const auto m = waffle::io::nuscenes_labels_to_train(in);
  for (size_t i = 0; i < pairs.size(); ++i) EXPECT_EQ(int(m[i]), pairs[i].second) << int(pairs[i].first);
  EXPECT_STREQ(waffle::io::nuscenes_class_names()[10], "driveable_surface");
  const std::string tiny = data("nuscenes_tiny/lidarseg/v1.0-trainval/5f6c1e0a0c3b444b97e78d2aa3fa34d2_lidarseg.bin");
  EXPECT_EQ(waffle::io::read_nuscenes_lidarseg(tiny, 40).size(), 40u);
}

TEST_F(PointIoFiles, PcdAndPlyRoundTrips) {
  PointCloud c = waffle::io::read_kitti_bin(data(kKitti));
  c.data.resize(4 * 3000);  // the first 3000 points
  for (auto enc : {waffle::io::Encoding::Ascii, waffle::io::Encoding::Binary}) {
    const std::string e = enc == waffle::io::Encoding::Ascii ? "ascii" : "binary";
    waffle::io::write_pcd(path(e + ".pcd"), c, enc);
    waffle::io::write_ply(path(e + ".ply"), c, enc);
    const PointCloud p = waffle::io::read_point_cloud(path(e + ".pcd"));
    const PointCloud q = waffle::io::read_point_cloud(path(e + ".ply"));
    EXPECT_EQ(p.data, c.data) << e;
    EXPECT_EQ(q.data, c.data) << e;
    EXPECT_TRUE(p.has_intensity && q.has_intensity);
  }
  PointCloud x = c;
  x.has_intensity = false;
  for (size_t i = 3; i < x.data.size(); i += 4) x.data[i] = 0;
  waffle::io::write_pcd(path("xyz.pcd"), x, waffle::io::Encoding::Binary);
  const PointCloud px = waffle::io::read_pcd(path("xyz.pcd"));
  EXPECT_FALSE(px.has_intensity);
  EXPECT_EQ(px.data, x.data);
  waffle::io::write_kitti_bin(path("k.bin"), c);
  EXPECT_EQ(waffle::io::read_point_cloud(path("k.bin")).data, c.data);
  for (const auto& f : fs::directory_iterator(dir_))
    EXPECT_EQ(f.path().string().find(".tmp."), std::string::npos) << "temporary file left";
}

// PCD with another field order, mixed sizes / types, a COUNT 3 field and padding.
TEST_F(PointIoFiles, PcdWithUnusualLayout) {
  const PointCloud c = waffle::io::read_kitti_bin(data(kKitti));
  const int n = 200;
  std::string head =
      "# .PCD v0.7\nVERSION 0.7\nFIELDS intensity ring x normal y z _\nSIZE 4 2 8 4 8 4 1\n"
      "TYPE F U F F F F U\nCOUNT 1 1 1 3 1 1 3\nWIDTH " + std::to_string(n) +
      "\nHEIGHT 1\nVIEWPOINT 0 0 0 1 0 0 0\nPOINTS " + std::to_string(n) + "\n";
  std::string bin = head + "DATA binary\n", asc = head + "DATA ascii\n";
  for (int i = 0; i < n; ++i) {
    const float* p = c.row(i);
    const float in = p[3], nx[3] = {1, 2, 3};
    const uint16_t ring = uint16_t(i % 64);
    const double x = p[0], y = p[1];
    const float z = p[2];
    const uint8_t pad[3] = {7, 7, 7};
    bin.append(reinterpret_cast<const char*>(&in), 4).append(reinterpret_cast<const char*>(&ring), 2);
    bin.append(reinterpret_cast<const char*>(&x), 8).append(reinterpret_cast<const char*>(nx), 12);
    bin.append(reinterpret_cast<const char*>(&y), 8).append(reinterpret_cast<const char*>(&z), 4);
    bin.append(reinterpret_cast<const char*>(pad), 3);
    char line[256];
    std::snprintf(line, sizeof(line), "%.9g %d %.17g 1 2 3 %.17g %.9g 7 7 7\r\n", in, ring, x, y, z);
    asc += line;
  }
  write("odd_bin.pcd", bin);
  write("odd_ascii.pcd", asc);
  for (const char* f : {"odd_bin.pcd", "odd_ascii.pcd"}) {
    const PointCloud r = waffle::io::read_pcd(path(f));
    ASSERT_EQ(r.size(), n) << f;
    for (int i = 0; i < n; ++i)
      for (int a = 0; a < 4; ++a) ASSERT_EQ(r.row(i)[a], c.row(i)[a]) << f << " point " << i;
  }
}

// PLY with an element before the vertices, a list property, int intensity, a face element
// after, in ascii, little- and big-endian binary.
TEST_F(PointIoFiles, PlyWithOtherElements) {
  const PointCloud c = waffle::io::read_kitti_bin(data(kKitti));
  const int n = 100;
  auto header = [&](const char* fmt) {
    return std::string("ply\nformat ") + fmt +
           " 1.0\ncomment hand-made\nelement camera 1\nproperty float f\nelement vertex " +
           std::to_string(n) +
           "\nproperty double z\nproperty float x\nproperty list uchar int tags\nproperty float y\n"
           "property ushort scalar_Intensity\nelement face 1\nproperty list uchar int vertex_indices\n"
           "end_header\n";
  };
  auto put = [](std::string& s, const void* v, int size, bool big) {
    const char* b = static_cast<const char*>(v);
    for (int i = 0; i < size; ++i) s += big ? b[size - 1 - i] : b[i];
  };
  for (const char* fmt : {"ascii", "binary_little_endian", "binary_big_endian"}) {
    const bool ascii = std::string(fmt) == "ascii", big = std::string(fmt) == "binary_big_endian";
    std::string s = header(fmt);
    const float f = 1.5f;
    if (ascii) s += "1.5\n"; else put(s, &f, 4, big);
    for (int i = 0; i < n; ++i) {
      const float* p = c.row(i);
      const double z = p[2];
      const uint16_t in = uint16_t(i * 3);
      if (ascii) {
        char line[200];
        std::snprintf(line, sizeof(line), "%.17g %.9g 2 5 6 %.9g %d\n", z, p[0], p[1], in);
        s += line;
      } else {
        const uint8_t cnt = 2;
        const int32_t tags[2] = {5, 6};
        put(s, &z, 8, big);
        put(s, &p[0], 4, big);
        put(s, &cnt, 1, big);
        put(s, &tags[0], 4, big);
        put(s, &tags[1], 4, big);
        put(s, &p[1], 4, big);
        put(s, &in, 2, big);
      }
    }
    if (ascii) s += "3 0 1 2\n";
    else {
      const uint8_t cnt = 3;
      const int32_t ids[3] = {0, 1, 2};
      put(s, &cnt, 1, big);
      for (int32_t v : ids) put(s, &v, 4, big);
    }
    const std::string name = std::string(fmt) + ".ply";
    write(name, s);
    const PointCloud r = waffle::io::read_ply(path(name));
    ASSERT_EQ(r.size(), n) << fmt;
    EXPECT_TRUE(r.has_intensity);
    for (int i = 0; i < n; ++i) {
      for (int a = 0; a < 3; ++a) ASSERT_EQ(r.row(i)[a], c.row(i)[a]) << fmt << " " << i;
      ASSERT_EQ(r.row(i)[3], float(i * 3)) << fmt;
    }
  }
}

TEST_F(PointIoFiles, BrokenFilesAreRefusedWithTheFileNamed) {
  const std::string kb = slurp(data(kKitti));
  write("trunc.bin", kb.substr(0, kb.size() - 3));
  expect_error([&] { waffle::io::read_kitti_bin(path("trunc.bin")); }, "trunc.bin", "multiple of 16");
  write("empty.bin", "");
  expect_error([&] { waffle::io::read_kitti_bin(path("empty.bin")); }, "empty.bin", "no points");
  expect_error([&] { waffle::io::read_kitti_bin(path("missing.bin")); }, "missing.bin", "cannot open");
  // A NaN coordinate: refused, or skipped on request.
  std::string nan = kb.substr(0, 16 * 100);
  const float q = NAN;
  std::memcpy(&nan[16 * 42 + 4], &q, 4);
  write("nan.bin", nan);
  expect_error([&] { waffle::io::read_kitti_bin(path("nan.bin")); }, "nan.bin", "NaN");
  EXPECT_EQ(waffle::io::read_kitti_bin(path("nan.bin"), true).size(), 99);
  std::string inf = kb.substr(0, 16 * 10);
  const float i = INFINITY;
  std::memcpy(&inf[0], &i, 4);
  write("inf.bin", inf);
  expect_error([&] { waffle::io::read_kitti_bin(path("inf.bin")); }, "inf.bin", "Inf");
  // Labels: count mismatch and truncation.
  const std::string lb = slurp(data(kKittiLabel));
  write("short.label", lb.substr(0, lb.size() - 4));
  expect_error([&] { waffle::io::read_kitti_labels(path("short.label"), 124668); }, "short.label",
               "124668 points");
  write("odd.label", lb.substr(0, lb.size() - 1));
  expect_error([&] { waffle::io::read_kitti_labels(path("odd.label")); }, "odd.label", "multiple of 4");
  expect_error([&] { waffle::io::read_nuscenes_lidarseg(data(kNusLabel), 100); }, "ground.bin", "points");
  write("bad_seg.bin", std::string(10, char(40)));
  expect_error([&] { waffle::io::read_nuscenes_lidarseg(path("bad_seg.bin")); }, "bad_seg.bin", "0..31");
  // PCD: truncated header, truncated data, compressed, missing fields.
  waffle::io::write_pcd(path("ok.pcd"), waffle::io::read_kitti_bin(path("nan.bin"), true),
                        waffle::io::Encoding::Binary);
  const std::string pcd = slurp(path("ok.pcd"));
  write("head.pcd", pcd.substr(0, pcd.find("DATA")));
  expect_error([&] { waffle::io::read_pcd(path("head.pcd")); }, "head.pcd", "DATA");
  write("data.pcd", pcd.substr(0, pcd.size() - 10));
  expect_error([&] { waffle::io::read_pcd(path("data.pcd")); }, "data.pcd", "truncated");
  std::string comp = pcd;
  comp.replace(comp.find("DATA binary"), 11, "DATA binary_compressed");
  write("comp.pcd", comp);
  expect_error([&] { waffle::io::read_pcd(path("comp.pcd")); }, "comp.pcd", "pcl_convert_pcd_ascii_binary");
  write("noz.pcd", "VERSION 0.7\nFIELDS x y\nSIZE 4 4\nTYPE F F\nCOUNT 1 1\nWIDTH 1\nHEIGHT 1\nPOINTS 1\nDATA ascii\n1 2\n");
  expect_error([&] { waffle::io::read_pcd(path("noz.pcd")); }, "noz.pcd", "x, y or z");
  write("few.pcd", "VERSION 0.7\nFIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nWIDTH 3\nHEIGHT 1\nPOINTS 3\nDATA ascii\n1 2 3\n4 5 6\n");
  expect_error([&] { waffle::io::read_pcd(path("few.pcd")); }, "few.pcd", "truncated");
  write("word.pcd", "VERSION 0.7\nFIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nWIDTH 1\nHEIGHT 1\nPOINTS 1\nDATA ascii\n1 abc 3\n");
  expect_error([&] { waffle::io::read_pcd(path("word.pcd")); }, "word.pcd", "not a number");
  // PLY: no end_header, truncated binary body, not a PLY.
  waffle::io::write_ply(path("ok.ply"), waffle::io::read_kitti_bin(path("nan.bin"), true),
                        waffle::io::Encoding::Binary);
  const std::string ply = slurp(path("ok.ply"));
  write("head.ply", ply.substr(0, ply.find("end_header")));
  expect_error([&] { waffle::io::read_ply(path("head.ply")); }, "head.ply", "end_header");
  write("body.ply", ply.substr(0, ply.size() - 7));
  expect_error([&] { waffle::io::read_ply(path("body.ply")); }, "body.ply", "truncated");
  write("not.ply", "hello\n");
  expect_error([&] { waffle::io::read_ply(path("not.ply")); }, "not.ply", "not a PLY");
  // npy: truncated data, wrong shape.
  const std::string npy = slurp(data("semantickitti_open3d_npy/kitti_01_points_000000.npy"));
  write("t.npy", npy.substr(0, npy.size() - 8));
  expect_error([&] { waffle::io::read_npy_points(path("t.npy")); }, "t.npy", "truncated");
  write("h.npy", npy.substr(0, 40));
  expect_error([&] { waffle::io::read_npy_points(path("h.npy")); }, "h.npy", "truncated");
  expect_error([&] { waffle::io::read_npy_points(data("squeezeseg_kitti_raw/data/samples/2011_09_26_0001_0000000010.npy")); },
               "2011_09_26_0001_0000000010.npy", "[N, 3]");
  // Unknown extension without an explicit format.
  expect_error([&] { waffle::io::read_point_cloud(path("scan.xyz")); }, "scan.xyz", "format");
}

// float64 [N, 4] in Fortran order (column after column), written by hand.
TEST_F(PointIoFiles, NpyFloat64FortranOrder) {
  const PointCloud c = waffle::io::read_kitti_bin(data(kKitti));
  const int n = 7;
  std::string h = "{'descr': '<f8', 'fortran_order': True, 'shape': (7, 4), }";
  while ((10 + h.size() + 1) % 64 != 0) h += ' ';
  h += '\n';
  std::string b = std::string("\x93NUMPY\x01\x00", 8);
  b += char(h.size() & 0xff);
  b += char(h.size() >> 8);
  b += h;
  for (int col = 0; col < 4; ++col)
    for (int i = 0; i < n; ++i) {
      const double v = c.row(i)[col];
      b.append(reinterpret_cast<const char*>(&v), 8);
    }
  write("f8.npy", b);
  const PointCloud r = waffle::io::read_point_cloud(path("f8.npy"));
  ASSERT_EQ(r.size(), n);
  EXPECT_TRUE(r.has_intensity);
  for (int i = 0; i < n; ++i)
    for (int a = 0; a < 4; ++a) EXPECT_EQ(r.row(i)[a], c.row(i)[a]);
}

TEST_F(PointIoFiles, LabelLoaderRefusesBadYaml) {
  write("bad.yaml", "learning_map: {0: 0, 10: 1}\nlearning_map_inv: {0: 0, 2: 10}\n");
  expect_error([&] { waffle::io::load_label_map(path("bad.yaml")); }, "bad.yaml", "lacks id 1");
  write("worse.yaml", "learning_map: [1, 2\n");
  expect_error([&] { waffle::io::load_label_map(path("worse.yaml")); }, "worse.yaml", "YAML");
}

TEST_F(PointIoFiles, WriteLabelsIsAtomicAndExact) {
  const auto raw = waffle::io::read_kitti_labels(data(kKittiLabel));
  const std::string out = path("sequences/00/predictions/000000.label");  // folders created
  waffle::io::write_labels(out, raw);
  EXPECT_EQ(slurp(out), slurp(data(kKittiLabel)));
  waffle::io::write_labels(out, {1, 2, 3});  // replaces the old file whole
  EXPECT_EQ(waffle::io::read_kitti_labels(out, 3), (std::vector<uint32_t>{1, 2, 3}));
  int files = 0;
  for (const auto& f : fs::directory_iterator(fs::path(out).parent_path())) {
    ++files;
    EXPECT_EQ(f.path().filename(), "000000.label");
  }
  EXPECT_EQ(files, 1);
}

}  // namespace
