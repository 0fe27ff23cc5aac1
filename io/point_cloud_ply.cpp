// PLY point files: format ascii, binary_little_endian (and binary_big_endian); the vertex
// element's x, y, z and, when present, its intensity (also named scalar_intensity, reflectance,
// remission, i, or else the first scalar_* property, as CloudCompare writes). Other elements
// (faces, ...) and list properties are skipped. Output rows [N, 4]: x, y, z, intensity.
#include <charconv>
#include <cstring>

#include "engine/error.h"
#include "io/point_cloud.h"
#include "io/point_cloud_detail.h"

namespace waffle::io {
namespace {

using detail::ScalarType;

struct PlyProperty {
  std::string name;
  ScalarType type;
  bool is_list = false;
  ScalarType count_type;
};

struct PlyElement {
  std::string name;
  int64_t count = 0;
  std::vector<PlyProperty> props;
};

bool ply_type(std::string_view t, ScalarType& out) {
  static const struct { const char* a; const char* b; ScalarType t; } kTypes[] = {
      {"char", "int8", {'i', 1}},     {"uchar", "uint8", {'u', 1}},
      {"short", "int16", {'i', 2}},   {"ushort", "uint16", {'u', 2}},
      {"int", "int32", {'i', 4}},     {"uint", "uint32", {'u', 4}},
      {"float", "float32", {'f', 4}}, {"double", "float64", {'f', 8}},
  };
  for (const auto& e : kTypes)
    if (t == e.a || t == e.b) {
      out = e.t;
      return true;
    }
  return false;
}

// Token cursor over an ascii body.
struct Tokens {
  const std::string& s;
  size_t pos;
  int64_t line;
  bool next(std::string_view& tok) {
    while (pos < s.size() && std::isspace(static_cast<unsigned char>(s[pos]))) {
      if (s[pos] == '\n') ++line;
      ++pos;
    }
    if (pos >= s.size()) return false;
    const size_t b = pos;
    while (pos < s.size() && !std::isspace(static_cast<unsigned char>(s[pos]))) ++pos;
    tok = std::string_view(s).substr(b, pos - b);
    return true;
  }
};

}  // namespace

PointCloud read_ply(const std::string& path, bool drop_invalid) {
  const std::string b = read_file_bytes(path, "ply");
  const auto bad = [&](const std::string& what) { return Error(str("ply '", path, "': ", what)); };
  size_t pos = 0;
  std::string_view line;
  int64_t line_no = 0;
  if (!detail::next_line(b, pos, line) || detail::split_ws(line).empty() ||
      detail::split_ws(line)[0] != "ply")
    throw bad("does not start with 'ply'; not a PLY file");
  ++line_no;
  std::string format;
  std::vector<PlyElement> elems;
  bool ended = false;
  while (!ended) {
    if (!detail::next_line(b, pos, line))
      throw bad("the header has no end_header line (truncated header?)");
    ++line_no;
    const auto tok = detail::split_ws(line);
    if (tok.empty()) continue;
    if (tok[0] == "format") {
      if (tok.size() < 2) throw bad("format line without a format");
      format = std::string(tok[1]);
    } else if (tok[0] == "element") {
      if (tok.size() < 3) throw bad(str("line ", line_no, ": 'element' needs a name and a count"));
      PlyElement e;
      e.name = std::string(tok[1]);
      e.count = int64_t(detail::parse_number(tok[2], path, line_no));
      if (e.count < 0) throw bad(str("element ", e.name, " has a negative count"));
      elems.push_back(e);
    } else if (tok[0] == "property") {
      if (elems.empty()) throw bad(str("line ", line_no, ": property before any element"));
      PlyProperty p;
      if (tok.size() >= 5 && tok[1] == "list") {
        p.is_list = true;
        if (!ply_type(tok[2], p.count_type) || !ply_type(tok[3], p.type))
          throw bad(str("line ", line_no, ": unknown list types '", tok[2], " ", tok[3], "'"));
        p.name = detail::lower(tok[4]);
      } else if (tok.size() >= 3) {
        if (!ply_type(tok[1], p.type))
          throw bad(str("line ", line_no, ": unknown property type '", tok[1], "'"));
        p.name = detail::lower(tok[2]);
      } else {
        throw bad(str("line ", line_no, ": malformed property line"));
      }
      elems.back().props.push_back(p);
    } else if (tok[0] == "end_header") {
      ended = true;
    }
    // comment / obj_info lines carry nothing we need.
  }
  const bool ascii = format == "ascii";
  const bool big = format == "binary_big_endian";
  if (!ascii && !big && format != "binary_little_endian")
    throw bad(str("format '", format, "' is unknown; expected ascii or binary_little_endian"));
  int vi = -1;
  for (size_t i = 0; i < elems.size(); ++i)
    if (elems[i].name == "vertex") {
      vi = int(i);
      break;
    }
  if (vi < 0) throw bad("no 'element vertex' in the header");
  const PlyElement& ve = elems[size_t(vi)];
  int want[4] = {-1, -1, -1, -1};
  for (size_t i = 0; i < ve.props.size(); ++i) {
    const std::string& n = ve.props[i].name;
    if (ve.props[i].is_list) continue;
    const int ii = int(i);
    if (n == "x" && want[0] < 0) want[0] = ii;
    if (n == "y" && want[1] < 0) want[1] = ii;
    if (n == "z" && want[2] < 0) want[2] = ii;
    if ((n == "intensity" || n == "scalar_intensity" || n == "reflectance" ||
         n == "remission" || n == "i") && want[3] < 0)
      want[3] = ii;
  }
  if (want[3] < 0)
    for (size_t i = 0; i < ve.props.size(); ++i)
      if (!ve.props[i].is_list && ve.props[i].name.rfind("scalar", 0) == 0) {
        want[3] = int(i);
        break;
      }
  if (want[0] < 0 || want[1] < 0 || want[2] < 0)
    throw bad("the vertex element lacks x, y or z; a scan needs all three");

  const int64_t n = ve.count;
  std::vector<float> data(size_t(4 * n), 0.0f);
  std::vector<double> rec(ve.props.size());
  if (ascii) {
    Tokens t{b, pos, line_no};
    std::string_view tok;
    auto value = [&](const char* what) {
      if (!t.next(tok))
        throw bad(str("ascii data is truncated while reading ", what, " (line ", t.line + 1, ")"));
      return detail::parse_number(tok, path, t.line + 1);
    };
    for (int e = 0; e <= vi; ++e) {
      const PlyElement& el = elems[size_t(e)];
      for (int64_t r = 0; r < el.count; ++r)
        for (size_t p = 0; p < el.props.size(); ++p) {
          if (el.props[p].is_list) {
            const int64_t c = int64_t(value(el.name.c_str()));
            for (int64_t j = 0; j < c; ++j) value(el.name.c_str());
          } else {
            rec[p] = value(el.name.c_str());
          }
          if (e == vi && p + 1 == el.props.size())
            for (int a = 0; a < 4; ++a)
              if (want[a] >= 0) data[size_t(4 * r + a)] = float(rec[size_t(want[a])]);
        }
    }
  } else {
    const auto* p = reinterpret_cast<const unsigned char*>(b.data());
    const size_t size = b.size();
    auto need = [&](size_t bytes, const std::string& what) {
      if (pos + bytes > size)
        throw bad(str("binary data is truncated while reading ", what, " (", size - pos,
                      " bytes left, file has ", size, ")"));
    };
    for (int e = 0; e <= vi; ++e) {
      const PlyElement& el = elems[size_t(e)];
      bool fixed = true;
      size_t rec_size = 0;
      for (const PlyProperty& pr : el.props) {
        fixed = fixed && !pr.is_list;
        rec_size += size_t(pr.type.size);
      }
      if (fixed && e < vi) {  // skip whole fixed-size elements at once
        need(rec_size * size_t(el.count), el.name);
        pos += rec_size * size_t(el.count);
        continue;
      }
      if (fixed) need(rec_size * size_t(el.count), str(el.count, " vertices of ", rec_size, " bytes"));
      for (int64_t r = 0; r < el.count; ++r) {
        for (size_t q = 0; q < el.props.size(); ++q) {
          const PlyProperty& pr = el.props[q];
          if (pr.is_list) {
            need(size_t(pr.count_type.size), el.name);
            const double c = detail::read_scalar(p + pos, pr.count_type, big);
            pos += size_t(pr.count_type.size);
            if (c < 0) throw bad(str("negative list length in element ", el.name));
            need(size_t(c) * size_t(pr.type.size), el.name);
            pos += size_t(c) * size_t(pr.type.size);
          } else {
            need(size_t(pr.type.size), el.name);
            rec[q] = detail::read_scalar(p + pos, pr.type, big);
            pos += size_t(pr.type.size);
          }
        }
        if (e == vi)
          for (int a = 0; a < 4; ++a)
            if (want[a] >= 0) data[size_t(4 * r + a)] = float(rec[size_t(want[a])]);
      }
    }
  }
  return detail::finish_cloud(std::move(data), want[3] >= 0, path, "ply", drop_invalid);
}

void write_ply(const std::string& path, const PointCloud& cloud, Encoding enc) {
  const int64_t n = cloud.size();
  const int nf = cloud.has_intensity ? 4 : 3;
  std::string out = str("ply\nformat ", enc == Encoding::Ascii ? "ascii" : "binary_little_endian",
                        " 1.0\ncomment written by waffle\nelement vertex ", n,
                        "\nproperty float x\nproperty float y\nproperty float z\n");
  if (nf == 4) out += "property float intensity\n";
  out += "end_header\n";
  detail::append_points(out, cloud, nf, enc == Encoding::Ascii);
  write_file_atomic(path, out.data(), out.size(), "ply");
}

}  // namespace waffle::io
