// Internal helpers of the point cloud readers (io/point_cloud*.cpp): scalar decoding for the
// typed formats (PCD, PLY, npy) and the common final checks of a cloud.
#pragma once
#include <cstdint>
#include <cstring>
#include <string>
#include <string_view>
#include <vector>

#include "io/point_cloud.h"

namespace waffle::io::detail {

// A scalar type of a file format: 'f' float, 'i' signed, 'u' unsigned; size in bytes.
struct ScalarType {
  char kind = 'f';
  int size = 4;
};

// Reads one scalar at p (little-endian unless big_endian) as double.
inline double read_scalar(const unsigned char* p, ScalarType t, bool big_endian = false) {
  unsigned char b[8];
  for (int i = 0; i < t.size; ++i) b[i] = big_endian ? p[t.size - 1 - i] : p[i];
  switch (t.kind) {
    case 'f':
      if (t.size == 4) {
        float v;
        std::memcpy(&v, b, 4);
        return v;
      } else {
        double v;
        std::memcpy(&v, b, 8);
        return v;
      }
    case 'i':
      switch (t.size) {
        case 1: { int8_t v; std::memcpy(&v, b, 1); return v; }
        case 2: { int16_t v; std::memcpy(&v, b, 2); return v; }
        case 4: { int32_t v; std::memcpy(&v, b, 4); return v; }
        default: { int64_t v; std::memcpy(&v, b, 8); return double(v); }
      }
    default:
      switch (t.size) {
        case 1: return b[0];
        case 2: { uint16_t v; std::memcpy(&v, b, 2); return v; }
        case 4: { uint32_t v; std::memcpy(&v, b, 4); return v; }
        default: { uint64_t v; std::memcpy(&v, b, 8); return double(v); }
      }
  }
}

inline bool valid_scalar(ScalarType t) {
  if (t.kind == 'f') return t.size == 4 || t.size == 8;
  return (t.kind == 'i' || t.kind == 'u') &&
         (t.size == 1 || t.size == 2 || t.size == 4 || t.size == 8);
}

// Checks a freshly read cloud [N, 4]: refuses an empty cloud, and NaN / Inf values unless
// drop_invalid (then those points are removed). Sets source and has_intensity.
PointCloud finish_cloud(std::vector<float>&& data, bool has_intensity, const std::string& path,
                        const char* format, bool drop_invalid);

// Splits on spaces / tabs, dropping empty pieces.
std::vector<std::string_view> split_ws(std::string_view s);
std::string lower(std::string_view s);
// One header line at `pos` (without its "\n" or "\r\n"); advances pos past it. Returns false
// at the end of the data.
bool next_line(const std::string& s, size_t& pos, std::string_view& line);
// Parses a number of a text body; throws an Error naming the file, the line and the token.
double parse_number(std::string_view tok, const std::string& path, int64_t line);

// Appends the first `fields` values of every point: text rows ("x y z i\n", shortest
// round-trip floats) or raw little-endian float32. Shared by the PCD and PLY writers.
void append_points(std::string& out, const PointCloud& cloud, int fields, bool ascii);

}  // namespace waffle::io::detail
