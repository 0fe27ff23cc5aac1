// Byte-level safetensors: header parsing/validation, header writing, atomic file writes.
// See safetensors.h for the layout. JSON is nlohmann-json (Debian nlohmann-json3-dev).
#include "io/safetensors.h"

#include <fcntl.h>
#include <sys/stat.h>
#include <unistd.h>

#include <algorithm>
#include <cerrno>
#include <cstring>
#include <nlohmann/json.hpp>
#include <unordered_set>

#include "engine/error.h"

namespace waffle::io {
namespace {

using json = nlohmann::json;

constexpr uint64_t kMaxHeaderBytes = 100'000'000;  // the limit of the reference implementation
constexpr size_t kMaxDims = 64;

struct DTypeName {
  DType dtype;
  const char* name;
  size_t size;
};
constexpr DTypeName kDTypes[] = {
    {DType::F32, "F32", 4}, {DType::F16, "F16", 2}, {DType::BF16, "BF16", 2}, {DType::F64, "F64", 8},
    {DType::I64, "I64", 8}, {DType::I32, "I32", 4}, {DType::U8, "U8", 1},
};

std::string shape_text(const std::vector<int64_t>& s) {
  std::string out = "[";
  for (size_t d = 0; d < s.size(); ++d) out += str(d ? ", " : "", s[d]);
  return out + "]";
}

// Reads one non-negative integer of the header.
bool get_uint(const json& j, uint64_t* out) {
  if (j.is_number_unsigned()) {
    *out = j.get<uint64_t>();
    return true;
  }
  if (j.is_number_integer() && j.get<int64_t>() >= 0) {
    *out = static_cast<uint64_t>(j.get<int64_t>());
    return true;
  }
  return false;
}

}  // namespace

const char* safetensors_dtype_name(DType t) {
  for (const DTypeName& d : kDTypes)
    if (d.dtype == t) return d.name;
  return "?";
}

std::optional<DType> safetensors_dtype(const std::string& name) {
  for (const DTypeName& d : kDTypes)
    if (name == d.name) return d.dtype;
  return std::nullopt;
}

size_t safetensors_element_size(DType t) {
  for (const DTypeName& d : kDTypes)
    if (d.dtype == t) return d.size;
  return 0;
}

SafetensorsHeader parse_safetensors(Bytes file, const std::string& name) {
  auto fail = [&](const std::string& what) -> void { throw Error(str(name, ": ", what)); };
  if (file.size() < 8)
    fail(str("only ", file.size(), " bytes: truncated (a safetensors file starts with an 8-byte "
             "header length)"));
  uint64_t n = 0;
  for (int k = 7; k >= 0; --k) n = (n << 8) | file[k];
  if (n > kMaxHeaderBytes) fail(str("header length ", n, " exceeds the limit of ", kMaxHeaderBytes, " bytes: not a safetensors file?"));
  if (n > file.size() - 8)
    fail(str("header length ", n, " runs past the end of the file (", file.size(),
             " bytes): truncated or not a safetensors file"));
  if (n < 2 || file[8] != '{') fail("the header is not a JSON object");
  const char* begin = reinterpret_cast<const char*>(file.data() + 8);

  // Parse with a callback that bounds depth and array sizes and catches duplicate names, so a
  // hostile header cannot make the DOM deep or large beyond its own size.
  std::unordered_set<std::string> names;
  size_t array_items = 0;
  json header;
  try {
    header = json::parse(begin, begin + n, [&](int depth, json::parse_event_t ev, json& parsed) {
      if ((ev == json::parse_event_t::object_start || ev == json::parse_event_t::array_start) && depth > 2)
        throw Error(str(name, ": header JSON is nested deeper than a safetensors header"));
      if (ev == json::parse_event_t::array_start || ev == json::parse_event_t::object_start) array_items = 0;
      if (ev == json::parse_event_t::value && depth == 3 && ++array_items > kMaxDims)
        throw Error(str(name, ": header has an array of more than ", kMaxDims, " items"));
      if (ev == json::parse_event_t::key && depth == 1 && !names.insert(parsed.get<std::string>()).second)
        throw Error(str(name, ": header names '", parsed.get<std::string>(), "' twice"));
      return true;
    });
  } catch (const json::exception& e) {
    throw Error(str(name, ": the header is not valid JSON: ", e.what()));
  }
  if (!header.is_object()) fail("the header is not a JSON object");

  SafetensorsHeader out;
  out.data_offset = 8 + n;
  const uint64_t data_size = file.size() - out.data_offset;
  for (auto it = header.begin(); it != header.end(); ++it) {
    const std::string& key = it.key();
    const json& v = it.value();
    if (key == "__metadata__") {
      if (!v.is_object()) fail("__metadata__ is not an object");
      for (auto m = v.begin(); m != v.end(); ++m) {
        if (!m.value().is_string()) fail(str("__metadata__ value of '", m.key(), "' is not a string"));
        out.metadata.emplace_back(m.key(), m.value().get<std::string>());
      }
      continue;
    }
    const std::string what = str("tensor '", key, "'");
    if (!v.is_object()) fail(str(what, " is not described by an object"));
    auto dt = v.find("dtype"), sh = v.find("shape"), off = v.find("data_offsets");
    if (dt == v.end() || sh == v.end() || off == v.end())
      fail(str(what, " lacks one of dtype, shape, data_offsets"));
    if (!dt->is_string()) fail(str(what, ": dtype is not a string"));
    std::optional<DType> dtype = safetensors_dtype(dt->get<std::string>());
    if (!dtype)
      fail(str(what, ": dtype '", dt->get<std::string>(), "' is not supported (F32, F16, BF16, F64, "
               "I64, I32, U8)"));
    SafetensorsEntry e;
    e.name = key;
    e.dtype = *dtype;
    if (!sh->is_array()) fail(str(what, ": shape is not an array"));
    uint64_t numel = 1;
    bool overflow = false;
    for (const json& d : *sh) {
      uint64_t x = 0;
      if (!get_uint(d, &x) || x > (uint64_t{1} << 62)) fail(str(what, ": shape holds a value that is not a non-negative integer"));
      overflow |= __builtin_mul_overflow(numel, x, &numel);
      e.shape.push_back(static_cast<int64_t>(x));
    }
    uint64_t nbytes = 0;
    overflow |= __builtin_mul_overflow(numel, safetensors_element_size(e.dtype), &nbytes);
    if (overflow) fail(str(what, ": shape ", shape_text(e.shape), " overflows"));
    if (!off->is_array() || off->size() != 2 || !get_uint((*off)[0], &e.begin) || !get_uint((*off)[1], &e.end))
      fail(str(what, ": data_offsets is not [begin, end]"));
    if (e.begin > e.end || e.end > data_size)
      fail(str(what, ": data_offsets [", e.begin, ", ", e.end, "] lie outside the data section of ",
               data_size, " bytes (truncated?)"));
    if (e.end - e.begin != nbytes)
      fail(str(what, ": shape ", shape_text(e.shape), " of ", safetensors_dtype_name(e.dtype), " needs ",
               nbytes, " bytes but data_offsets [", e.begin, ", ", e.end, "] hold ", e.end - e.begin));
    out.tensors.push_back(std::move(e));
  }
  std::sort(out.tensors.begin(), out.tensors.end(), [](const SafetensorsEntry& a, const SafetensorsEntry& b) {
    return a.begin != b.begin ? a.begin < b.begin : a.end < b.end;
  });
  uint64_t at = 0;
  for (const SafetensorsEntry& e : out.tensors) {
    if (e.begin < at)
      fail(str("tensor '", e.name, "' (bytes ", e.begin, "..", e.end, ") overlaps the tensor before it"));
    if (e.begin > at)
      fail(str("bytes ", at, "..", e.begin, " of the data section belong to no tensor"));
    at = e.end;
  }
  if (at != data_size)
    fail(str("the data section has ", data_size, " bytes but the tensors cover ", at));
  return out;
}

std::string make_safetensors_header(const std::vector<SafetensorsEntry>& tensors, const Metadata& metadata) {
  json h = json::object();
  if (!metadata.empty()) {
    json m = json::object();
    for (const auto& [k, v] : metadata) m[k] = v;
    h["__metadata__"] = m;
  }
  for (const SafetensorsEntry& e : tensors) {
    if (e.name == "__metadata__") throw Error("safetensors: a tensor may not be named '__metadata__'");
    if (h.contains(e.name)) throw Error(str("safetensors: two tensors are named '", e.name, "'"));
    h[e.name] = {{"dtype", safetensors_dtype_name(e.dtype)}, {"shape", e.shape},
                 {"data_offsets", {e.begin, e.end}}};
  }
  std::string s;
  try {
    s = h.dump();
  } catch (const json::exception& e) {
    throw Error(str("safetensors: cannot write the header (names must be valid UTF-8): ", e.what()));
  }
  s.append((8 - s.size() % 8) % 8, ' ');
  return s;
}


}  // namespace waffle::io
