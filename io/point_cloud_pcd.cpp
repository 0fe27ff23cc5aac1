// PCD point files (the Point Cloud Library's format), DATA ascii and binary; any field order,
// any SIZE / TYPE / COUNT. x, y, z are required; intensity (also named i, reflectance,
// remission) is taken when present. binary_compressed is refused with the conversion command.
// Output rows [N, 4] float32: x, y, z, intensity.
#include <charconv>
#include <cstring>

#include "engine/error.h"
#include "io/point_cloud.h"
#include "io/point_cloud_detail.h"

namespace waffle::io {
namespace {

using detail::ScalarType;

struct PcdField {
  std::string name;
  ScalarType type;
  int count = 1;
  size_t byte_offset = 0;   // within a binary record
  size_t token_offset = 0;  // within an ascii line
};

bool is_intensity_name(const std::string& n) {
  return n == "intensity" || n == "i" || n == "reflectance" || n == "remission";
}

}  // namespace

PointCloud read_pcd(const std::string& path, bool drop_invalid) {
  const std::string b = read_file_bytes(path, "pcd");
  const auto bad = [&](const std::string& what) {
    return Error(str("pcd '", path, "': ", what));
  };
  std::vector<PcdField> fields;
  std::vector<int> sizes, counts;
  std::vector<char> types;
  int64_t width = -1, height = 1, points = -1;
  std::string data_kind;
  size_t pos = 0;
  int64_t line_no = 0;
  std::string_view line;
  while (data_kind.empty()) {
    if (!detail::next_line(b, pos, line)) {
      throw bad("the header ends before its DATA line (truncated header?); a PCD header needs "
                "FIELDS, SIZE, TYPE, WIDTH, POINTS and DATA");
    }
    ++line_no;
    const auto tok = detail::split_ws(line);
    if (tok.empty() || tok[0][0] == '#') continue;
    const std::string key = detail::lower(tok[0]);
    auto ints = [&](std::vector<int>& out) {
      out.clear();
      for (size_t i = 1; i < tok.size(); ++i) out.push_back(int(detail::parse_number(tok[i], path, line_no)));
    };
    if (key == "fields") {
      fields.clear();
      for (size_t i = 1; i < tok.size(); ++i) fields.push_back({detail::lower(tok[i]), {}, 1, 0, 0});
    } else if (key == "size") {
      ints(sizes);
    } else if (key == "type") {
      types.clear();
      for (size_t i = 1; i < tok.size(); ++i) types.push_back(char(std::tolower(tok[i][0])));
    } else if (key == "count") {
      ints(counts);
    } else if (key == "width") {
      WAFFLE_CHECK(tok.size() >= 2, "pcd '", path, "': WIDTH without a value");
      width = int64_t(detail::parse_number(tok[1], path, line_no));
    } else if (key == "height") {
      WAFFLE_CHECK(tok.size() >= 2, "pcd '", path, "': HEIGHT without a value");
      height = int64_t(detail::parse_number(tok[1], path, line_no));
    } else if (key == "points") {
      WAFFLE_CHECK(tok.size() >= 2, "pcd '", path, "': POINTS without a value");
      points = int64_t(detail::parse_number(tok[1], path, line_no));
    } else if (key == "data") {
      WAFFLE_CHECK(tok.size() >= 2, "pcd '", path, "': DATA without a kind");
      data_kind = detail::lower(tok[1]);
    }
    // VERSION, VIEWPOINT and unknown keys carry nothing we need.
  }
  if (data_kind == "binary_compressed") {
    throw bad("DATA binary_compressed is not supported; convert the file first, e.g. "
              "`pcl_convert_pcd_ascii_binary IN.pcd OUT.pcd 1` (1 = binary)");
  }
  if (data_kind != "ascii" && data_kind != "binary")
    throw bad(str("DATA '", data_kind, "' is unknown; expected ascii or binary"));
  if (fields.empty()) throw bad("no FIELDS line in the header");
  if (sizes.size() != fields.size() || types.size() != fields.size())
    throw bad(str("FIELDS has ", fields.size(), " entries but SIZE has ", sizes.size(),
                  " and TYPE ", types.size(), "; the header is inconsistent"));
  if (!counts.empty() && counts.size() != fields.size())
    throw bad(str("FIELDS has ", fields.size(), " entries but COUNT has ", counts.size()));
  size_t stride = 0, ntok = 0;
  int fx = -1, fy = -1, fz = -1, fi = -1;
  for (size_t i = 0; i < fields.size(); ++i) {
    PcdField& f = fields[i];
    f.type = {types[i], sizes[i]};
    if (f.type.kind == 'f' || f.type.kind == 'i' || f.type.kind == 'u') {
    } else {
      throw bad(str("field '", f.name, "' has TYPE '", types[i], "'; expected F, I or U"));
    }
    if (!detail::valid_scalar(f.type))
      throw bad(str("field '", f.name, "' has TYPE ", types[i], " with SIZE ", sizes[i],
                    ", which is not a valid scalar"));
    f.count = counts.empty() ? 1 : counts[i];
    if (f.count < 1) throw bad(str("field '", f.name, "' has COUNT ", f.count));
    f.byte_offset = stride;
    f.token_offset = ntok;
    stride += size_t(f.type.size) * size_t(f.count);
    ntok += size_t(f.count);
    const int ii = int(i);
    if (f.name == "x" && fx < 0) fx = ii;
    if (f.name == "y" && fy < 0) fy = ii;
    if (f.name == "z" && fz < 0) fz = ii;
    if (is_intensity_name(f.name) && fi < 0) fi = ii;
  }
  if (fx < 0 || fy < 0 || fz < 0) throw bad("FIELDS lacks x, y or z; a scan needs all three");
  if (points < 0) {
    if (width < 0) throw bad("the header has neither POINTS nor WIDTH");
    points = width * height;
  }
  if (points < 0) throw bad(str("POINTS = ", points, " is negative"));
  if (width >= 0 && width * height != points)
    throw bad(str("WIDTH x HEIGHT = ", width, " x ", height, " but POINTS = ", points,
                  "; the header is inconsistent"));

  const int want[4] = {fx, fy, fz, fi};
  std::vector<float> data(size_t(4 * points), 0.0f);
  if (data_kind == "binary") {
    const size_t have = b.size() - pos;
    if (have < size_t(points) * stride)
      throw bad(str("binary data is truncated: ", points, " points x ", stride, " bytes = ",
                    size_t(points) * stride, " bytes expected after the header, ", have,
                    " found"));
    const auto* base = reinterpret_cast<const unsigned char*>(b.data() + pos);
    for (int64_t i = 0; i < points; ++i) {
      const unsigned char* rec = base + size_t(i) * stride;
      for (int a = 0; a < 4; ++a)
        if (want[a] >= 0) {
          const PcdField& f = fields[size_t(want[a])];
          data[size_t(4 * i + a)] = float(detail::read_scalar(rec + f.byte_offset, f.type));
        }
    }
  } else {
    int64_t i = 0;
    while (i < points && detail::next_line(b, pos, line)) {
      ++line_no;
      const auto tok = detail::split_ws(line);
      if (tok.empty()) continue;
      if (tok.size() < ntok)
        throw bad(str("line ", line_no, " has ", tok.size(), " values, the FIELDS need ", ntok));
      for (int a = 0; a < 4; ++a)
        if (want[a] >= 0)
          data[size_t(4 * i + a)] =
              float(detail::parse_number(tok[fields[size_t(want[a])].token_offset], path, line_no));
      ++i;
    }
    if (i < points)
      throw bad(str("ascii data is truncated: POINTS = ", points, " but only ", i,
                    " point lines follow the header"));
  }
  return detail::finish_cloud(std::move(data), fi >= 0, path, "pcd", drop_invalid);
}

void write_pcd(const std::string& path, const PointCloud& cloud, Encoding enc) {
  const int64_t n = cloud.size();
  const int nf = cloud.has_intensity ? 4 : 3;
  std::string out;
  out += "# .PCD v0.7 - Point Cloud Data file format\nVERSION 0.7\n";
  out += nf == 4 ? "FIELDS x y z intensity\nSIZE 4 4 4 4\nTYPE F F F F\nCOUNT 1 1 1 1\n"
                 : "FIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nCOUNT 1 1 1\n";
  out += str("WIDTH ", n, "\nHEIGHT 1\nVIEWPOINT 0 0 0 1 0 0 0\nPOINTS ", n, "\nDATA ",
             enc == Encoding::Ascii ? "ascii" : "binary", "\n");
  detail::append_points(out, cloud, nf, enc == Encoding::Ascii);
  write_file_atomic(path, out.data(), out.size(), "pcd");
}

}  // namespace waffle::io
