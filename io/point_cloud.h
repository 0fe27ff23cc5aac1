// Point cloud files: SemanticKITTI / KITTI .bin (4 x float32 per point), nuScenes .pcd.bin and
// points.bin (5 x float32: x, y, z, intensity 0..255, ring), PCD (ascii / binary), PLY (ascii /
// binary little- or big-endian) and .npy ([N, 3] or [N, 4] float32 / float64).
// A PointCloud holds points as rows [N, 4] float32: x, y, z, intensity (0 when the file has
// none). Every reader checks its input and throws waffle::Error naming the file, what is
// wrong and how to fix it: truncated data, sizes that are not a whole number of points,
// NaN / Inf values, empty clouds.
#pragma once
#include <cstdint>
#include <string>
#include <vector>

namespace waffle::io {

struct PointCloud {
  std::vector<float> data;    // [N, 4]: x, y, z, intensity
  bool has_intensity = true;  // false when the file had no intensity (then 0)
  std::string source;         // the file it was read from

  int64_t size() const { return int64_t(data.size() / 4); }
  bool empty() const { return data.empty(); }
  const float* row(int64_t i) const { return data.data() + 4 * i; }
  std::vector<float> xyz() const;  // [N, 3]
};

enum class PointFormat { Auto, KittiBin, NuscenesBin, Pcd, Ply, Npy };
const char* point_format_name(PointFormat f);  // "kitti_bin", "nuscenes_bin", "pcd", "ply", ...
PointFormat parse_point_format(const std::string& name);  // inverse; throws on unknown names
// From the file name (.pcd.bin -> nuscenes_bin, .pcd, .ply, .npy, .bin) and, for a plain
// .bin whose size fits both layouts, from its content (a nuScenes ring column is integral).
PointFormat detect_point_format(const std::string& path);

struct ReadOptions {
  PointFormat format = PointFormat::Auto;
  // Skip points with a NaN / Inf value (organized PCD clouds mark empty returns that way)
  // instead of refusing the file.
  bool drop_invalid = false;
};

PointCloud read_point_cloud(const std::string& path, const ReadOptions& opt = {});
PointCloud read_kitti_bin(const std::string& path, bool drop_invalid = false);
PointCloud read_nuscenes_bin(const std::string& path, bool drop_invalid = false);
PointCloud read_pcd(const std::string& path, bool drop_invalid = false);
PointCloud read_ply(const std::string& path, bool drop_invalid = false);
PointCloud read_npy_points(const std::string& path, bool drop_invalid = false);

// Writers (atomic: a temporary file in the same folder, then a rename).
enum class Encoding { Ascii, Binary };
void write_kitti_bin(const std::string& path, const PointCloud& cloud);
void write_pcd(const std::string& path, const PointCloud& cloud, Encoding enc);
void write_ply(const std::string& path, const PointCloud& cloud, Encoding enc);  // binary = LE

// A .npy array as stored: dtype string ("<f4", "<i4", "|u1", ...), shape, C or Fortran order,
// and the raw data bytes (exactly numel * itemsize, checked).
struct NpyArray {
  std::string descr;
  std::vector<int64_t> shape;
  bool fortran_order = false;
  std::string bytes;
  int64_t numel() const;
  int itemsize() const;  // from descr
};
NpyArray read_npy(const std::string& path);

// Whole-file helpers shared by the io readers and writers.
std::string read_file_bytes(const std::string& path, const char* what);
// Writes bytes to a temporary file next to `path`, then renames it onto `path`, so a reader
// never sees a half-written file. Creates missing parent folders.
void write_file_atomic(const std::string& path, const void* bytes, size_t size, const char* what);

}  // namespace waffle::io
