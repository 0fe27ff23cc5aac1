// Point cloud files, part 1: the raw float formats (KITTI .bin, nuScenes .bin), .npy, format
// detection, and the shared file helpers. PCD and PLY are in point_cloud_pcd.cpp / _ply.cpp.
// Clouds are [N, 4] float32 rows: x, y, z, intensity.
#include "io/point_cloud.h"

#include <unistd.h>

#include <algorithm>
#include <bit>
#include <cerrno>
#include <charconv>
#include <cmath>
#include <cstdio>
#include <cstring>
#include <filesystem>
#include <fstream>
#include <random>

#include "engine/error.h"
#include "io/mapped_file.h"
#include "io/point_cloud_detail.h"

static_assert(std::endian::native == std::endian::little,
              "the io readers assume a little-endian host");

namespace waffle::io {

std::vector<float> PointCloud::xyz() const {
  const int64_t n = size();
  std::vector<float> out(size_t(3 * n));
  for (int64_t i = 0; i < n; ++i)
    for (int a = 0; a < 3; ++a) out[size_t(3 * i + a)] = data[size_t(4 * i + a)];
  return out;
}

std::string read_file_bytes(const std::string& path, const char* what) {
  std::ifstream f(path, std::ios::binary);
  if (!f) {
    throw Error(str(what, ": cannot open '", path, "': ", std::strerror(errno),
                    "; check the path"));
  }
  f.seekg(0, std::ios::end);
  const std::streamoff size = f.tellg();
  WAFFLE_CHECK(size >= 0, what, ": cannot read '", path, "' (not a regular file?)");
  f.seekg(0, std::ios::beg);
  std::string bytes(size_t(size), '\0');
  if (size > 0) f.read(bytes.data(), size);
  WAFFLE_CHECK(f.good() || f.eof(), what, ": read error on '", path, "'");
  return bytes;
}

void write_file_atomic(const std::string& path, const void* bytes, size_t size, const char* what) {
  namespace fs = std::filesystem;
  const fs::path target(path);
  std::error_code ec;
  if (target.has_parent_path()) {
    fs::create_directories(target.parent_path(), ec);
    WAFFLE_CHECK(!ec, what, ": cannot create folder '", target.parent_path().string(), "': ",
                 ec.message());
  }
  write_file_atomic(path, {Bytes(static_cast<const uint8_t*>(bytes), size)});
}

namespace detail {

PointCloud finish_cloud(std::vector<float>&& data, bool has_intensity, const std::string& path,
                        const char* format, bool drop_invalid) {
  const int64_t n = int64_t(data.size() / 4);
  int64_t bad = 0, first_bad = -1;
  for (int64_t i = 0; i < n; ++i) {
    const float* p = &data[size_t(4 * i)];
    if (!(std::isfinite(p[0]) && std::isfinite(p[1]) && std::isfinite(p[2]) &&
          std::isfinite(p[3]))) {
      if (first_bad < 0) first_bad = i;
      ++bad;
    }
  }
  if (bad > 0 && !drop_invalid) {
    const float* p = &data[size_t(4 * first_bad)];
    throw Error(str(format, " '", path, "': ", bad, " of ", n,
                    " points have NaN or Inf values (first: point ", first_bad, " = (", p[0],
                    ", ", p[1], ", ", p[2], ", ", p[3],
                    ")); read with ReadOptions::drop_invalid = true to skip them, or clean the "
                    "file"));
  }
  if (bad > 0) {
    int64_t w = 0;
    for (int64_t i = 0; i < n; ++i) {
      const float* p = &data[size_t(4 * i)];
      if (std::isfinite(p[0]) && std::isfinite(p[1]) && std::isfinite(p[2]) &&
          std::isfinite(p[3])) {
        std::memmove(&data[size_t(4 * w)], p, 4 * sizeof(float));
        ++w;
      }
    }
    data.resize(size_t(4 * w));
  }
  WAFFLE_CHECK(!data.empty(), format, " '", path, "': the cloud has no ",
               bad > 0 ? "valid " : "", "points; give a scan with at least one point");
  PointCloud c;
  c.data = std::move(data);
  c.has_intensity = has_intensity;
  c.source = path;
  return c;
}

std::vector<std::string_view> split_ws(std::string_view s) {
  std::vector<std::string_view> out;
  size_t i = 0;
  while (i < s.size()) {
    while (i < s.size() && (s[i] == ' ' || s[i] == '\t' || s[i] == '\r')) ++i;
    size_t j = i;
    while (j < s.size() && !(s[j] == ' ' || s[j] == '\t' || s[j] == '\r')) ++j;
    if (j > i) out.push_back(s.substr(i, j - i));
    i = j;
  }
  return out;
}

std::string lower(std::string_view s) {
  std::string o(s);
  for (char& ch : o) ch = char(std::tolower(static_cast<unsigned char>(ch)));
  return o;
}

bool next_line(const std::string& s, size_t& pos, std::string_view& line) {
  if (pos >= s.size()) return false;
  size_t e = s.find('\n', pos);
  const size_t stop = e == std::string::npos ? s.size() : e;
  size_t len = stop - pos;
  if (len > 0 && s[pos + len - 1] == '\r') --len;
  line = std::string_view(s).substr(pos, len);
  pos = e == std::string::npos ? s.size() : e + 1;
  return true;
}

double parse_number(std::string_view tok, const std::string& path, int64_t line) {
  double v = 0;
  const char* b = tok.data();
  const char* e = tok.data() + tok.size();
  if (!tok.empty() && *b == '+') ++b;
  auto r = std::from_chars(b, e, v);
  if (r.ec != std::errc() || r.ptr != e) {
    // from_chars rejects "nan"/"inf" spellings some writers use; map them to the values so
    // the NaN check can report them properly.
    const std::string l = lower(tok);
    if (l == "nan" || l == "-nan") return NAN;
    if (l == "inf" || l == "+inf") return INFINITY;
    if (l == "-inf") return -INFINITY;
    throw Error(str("'", path, "' line ", line, ": '", tok, "' is not a number"));
  }
  return v;
}

}  // namespace detail

namespace {

// Raw float32 records of `fields` floats, the first four being x, y, z, intensity.
PointCloud read_float_records(const std::string& path, int fields, const char* format,
                              const char* layout, bool drop_invalid) {
  const std::string bytes = read_file_bytes(path, format);
  const size_t rec = size_t(fields) * 4;
  if (bytes.size() % rec != 0) {
    throw Error(str(format, " '", path, "': ", bytes.size(), " bytes is not a multiple of ", rec,
                    " (", layout, "); the file is truncated or in another format",
                    fields == 4 ? " (a nuScenes scan has 5 floats per point: read it as "
                                  "nuscenes_bin)"
                                : " (a KITTI scan has 4 floats per point: read it as kitti_bin)"));
  }
  const size_t n = bytes.size() / rec;
  std::vector<float> data(4 * n);
  for (size_t i = 0; i < n; ++i) std::memcpy(&data[4 * i], bytes.data() + i * rec, 16);
  return detail::finish_cloud(std::move(data), true, path, format, drop_invalid);
}

bool ends_with(const std::string& s, std::string_view suf) {
  return s.size() >= suf.size() && s.compare(s.size() - suf.size(), suf.size(), suf) == 0;
}

// A nuScenes .bin has 5 floats per point whose last (ring) is an integer 0..255 and whose
// intensity is in [0, 255]; a KITTI scan read that way fails this almost surely.
bool looks_like_nuscenes(const std::string& bytes) {
  if (bytes.empty() || bytes.size() % 20 != 0) return false;
  const size_t n = bytes.size() / 20;
  for (size_t i = 0; i < n; ++i) {
    float v[5];
    std::memcpy(v, bytes.data() + 20 * i, 20);
    if (!(v[4] >= 0 && v[4] < 256 && v[4] == std::floor(v[4]))) return false;
    if (!(v[3] >= 0 && v[3] <= 255)) return false;
  }
  return true;
}

// Little-endian (or host-order '=') floats of 4 or 8 bytes.
detail::ScalarType npy_scalar(const std::string& descr, bool& big_endian) {
  WAFFLE_CHECK(descr.size() >= 3, "npy: bad dtype '", descr, "'");
  const char order = descr[0];
  big_endian = order == '>';
  detail::ScalarType t;
  t.kind = descr[1];
  t.size = std::atoi(descr.c_str() + 2);
  if (t.kind == 'b') t.kind = 'u';  // bool
  return t;
}

}  // namespace

int64_t NpyArray::numel() const {
  int64_t n = 1;
  for (int64_t d : shape) n *= d;
  return n;
}

int NpyArray::itemsize() const { return descr.size() >= 3 ? std::atoi(descr.c_str() + 2) : 0; }

NpyArray read_npy(const std::string& path) {
  const std::string b = read_file_bytes(path, "npy");
  const std::string fix = "; the file is not a valid .npy (write it with numpy.save)";
  WAFFLE_CHECK(b.size() >= 10 && std::memcmp(b.data(), "\x93NUMPY", 6) == 0, "npy '", path,
               "': missing the \\x93NUMPY magic", fix);
  const int major = static_cast<unsigned char>(b[6]);
  size_t hlen, hstart;
  if (major == 1) {
    hlen = size_t(static_cast<unsigned char>(b[8])) | size_t(static_cast<unsigned char>(b[9])) << 8;
    hstart = 10;
  } else {
    WAFFLE_CHECK(b.size() >= 12, "npy '", path, "': truncated header", fix);
    hlen = 0;
    for (int i = 0; i < 4; ++i) hlen |= size_t(static_cast<unsigned char>(b[8 + i])) << (8 * i);
    hstart = 12;
  }
  WAFFLE_CHECK(hstart + hlen <= b.size(), "npy '", path, "': header of ", hlen,
               " bytes is truncated (file has ", b.size(), " bytes)", fix);
  const std::string h = b.substr(hstart, hlen);
  auto value_of = [&](const char* key) -> std::string {
    const size_t k = h.find(str("'", key, "'"));
    WAFFLE_CHECK(k != std::string::npos, "npy '", path, "': header has no '", key, "'", fix);
    size_t c = h.find(':', k);
    WAFFLE_CHECK(c != std::string::npos, "npy '", path, "': malformed header", fix);
    ++c;
    while (c < h.size() && h[c] == ' ') ++c;
    size_t e;
    if (h[c] == '\'') {
      e = h.find('\'', c + 1);
      return h.substr(c + 1, e - c - 1);
    }
    if (h[c] == '(') {
      e = h.find(')', c);
      WAFFLE_CHECK(e != std::string::npos, "npy '", path, "': malformed shape", fix);
      return h.substr(c + 1, e - c - 1);
    }
    e = h.find_first_of(",}", c);
    return h.substr(c, e - c);
  };
  NpyArray a;
  a.descr = value_of("descr");
  a.fortran_order = value_of("fortran_order").find("True") != std::string::npos;
  const std::string shp = value_of("shape");
  size_t i = 0;
  while (i < shp.size()) {
    while (i < shp.size() && (shp[i] == ' ' || shp[i] == ',')) ++i;
    if (i >= shp.size()) break;
    int64_t v = 0;
    auto r = std::from_chars(shp.data() + i, shp.data() + shp.size(), v);
    WAFFLE_CHECK(r.ec == std::errc() && v >= 0, "npy '", path, "': bad shape (", shp, ")", fix);
    a.shape.push_back(v);
    i = size_t(r.ptr - shp.data());
  }
  const size_t need = size_t(a.numel()) * size_t(std::max(a.itemsize(), 0));
  const size_t have = b.size() - hstart - hlen;
  WAFFLE_CHECK(have >= need, "npy '", path, "': shape (", shp, ") of ", a.descr, " needs ", need,
               " data bytes but the file has ", have, "; it is truncated");
  a.bytes = b.substr(hstart + hlen, need);
  return a;
}

PointCloud read_npy_points(const std::string& path, bool drop_invalid) {
  const NpyArray a = read_npy(path);
  bool big = false;
  const detail::ScalarType t = npy_scalar(a.descr, big);
  WAFFLE_CHECK(t.kind == 'f' && (t.size == 4 || t.size == 8), "npy '", path, "': dtype ",
               a.descr, " is not float32 / float64; save the points as float32");
  WAFFLE_CHECK(a.shape.size() == 2 && (a.shape[1] == 3 || a.shape[1] == 4), "npy '", path,
               "': points must have shape [N, 3] (x y z) or [N, 4] (x y z intensity), got ",
               a.shape.size(), " dims", a.shape.size() == 2 ? str(" [", a.shape[0], ", ",
                                                                 a.shape[1], "]") : "");
  const int64_t n = a.shape[0], c = a.shape[1];
  std::vector<float> data(size_t(4 * n), 0.0f);
  const auto* p = reinterpret_cast<const unsigned char*>(a.bytes.data());
  for (int64_t i = 0; i < n; ++i)
    for (int64_t j = 0; j < c; ++j) {
      const int64_t e = a.fortran_order ? j * n + i : i * c + j;
      data[size_t(4 * i + j)] = float(detail::read_scalar(p + e * t.size, t, big));
    }
  return detail::finish_cloud(std::move(data), c == 4, path, "npy", drop_invalid);
}

PointCloud read_kitti_bin(const std::string& path, bool drop_invalid) {
  return read_float_records(path, 4, "kitti_bin", "4 float32 per point: x y z intensity",
                            drop_invalid);
}

PointCloud read_nuscenes_bin(const std::string& path, bool drop_invalid) {
  return read_float_records(path, 5, "nuscenes_bin",
                            "5 float32 per point: x y z intensity ring", drop_invalid);
}

void write_kitti_bin(const std::string& path, const PointCloud& cloud) {
  write_file_atomic(path, cloud.data.data(), cloud.data.size() * sizeof(float), "kitti_bin");
}

const char* point_format_name(PointFormat f) {
  switch (f) {
    case PointFormat::Auto: return "auto";
    case PointFormat::KittiBin: return "kitti_bin";
    case PointFormat::NuscenesBin: return "nuscenes_bin";
    case PointFormat::Pcd: return "pcd";
    case PointFormat::Ply: return "ply";
    case PointFormat::Npy: return "npy";
  }
  return "?";
}

PointFormat parse_point_format(const std::string& name) {
  for (PointFormat f : {PointFormat::Auto, PointFormat::KittiBin, PointFormat::NuscenesBin,
                        PointFormat::Pcd, PointFormat::Ply, PointFormat::Npy})
    if (name == point_format_name(f)) return f;
  throw Error(str("point format '", name,
                  "' is unknown; use auto, kitti_bin, nuscenes_bin, pcd, ply or npy"));
}

PointFormat detect_point_format(const std::string& path) {
  const std::string l = detail::lower(path);
  if (ends_with(l, ".pcd.bin")) return PointFormat::NuscenesBin;
  if (ends_with(l, ".pcd")) return PointFormat::Pcd;
  if (ends_with(l, ".ply")) return PointFormat::Ply;
  if (ends_with(l, ".npy")) return PointFormat::Npy;
  if (ends_with(l, ".bin")) {
    std::error_code ec;
    const auto size = std::filesystem::file_size(path, ec);
    if (ec) return PointFormat::KittiBin;  // the reader reports the real problem
    if (size % 16 != 0 && size % 20 == 0) return PointFormat::NuscenesBin;
    if (size % 16 == 0 && size % 20 == 0 && looks_like_nuscenes(read_file_bytes(path, "bin")))
      return PointFormat::NuscenesBin;
    return PointFormat::KittiBin;
  }
  throw Error(str("'", path, "': cannot tell the point format from the name; use a .bin, ",
                  ".pcd.bin, .pcd, .ply or .npy file, or give the format explicitly"));
}

PointCloud read_point_cloud(const std::string& path, const ReadOptions& opt) {
  const PointFormat f = opt.format == PointFormat::Auto ? detect_point_format(path) : opt.format;
  switch (f) {
    case PointFormat::KittiBin: return read_kitti_bin(path, opt.drop_invalid);
    case PointFormat::NuscenesBin: return read_nuscenes_bin(path, opt.drop_invalid);
    case PointFormat::Pcd: return read_pcd(path, opt.drop_invalid);
    case PointFormat::Ply: return read_ply(path, opt.drop_invalid);
    case PointFormat::Npy: return read_npy_points(path, opt.drop_invalid);
    case PointFormat::Auto: break;
  }
  throw Error("read_point_cloud: unreachable format");
}

namespace detail {

void append_points(std::string& out, const PointCloud& cloud, int fields, bool ascii) {
  const int64_t n = cloud.size();
  if (ascii) {
    char buf[32];
    for (int64_t i = 0; i < n; ++i) {
      for (int a = 0; a < fields; ++a) {
        if (a) out += ' ';
        auto r = std::to_chars(buf, buf + sizeof(buf), cloud.row(i)[a]);  // shortest exact text
        out.append(buf, r.ptr);
      }
      out += '\n';
    }
    return;
  }
  const size_t h = out.size(), row = size_t(fields) * 4;
  out.resize(h + size_t(n) * row);
  for (int64_t i = 0; i < n; ++i) std::memcpy(&out[h + size_t(i) * row], cloud.row(i), row);
}

}  // namespace detail
}  // namespace waffle::io
