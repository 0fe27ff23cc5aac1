// Our weight format: the safetensors layout. A file is
//   [8 bytes: N, little-endian u64][N bytes: JSON header, space-padded so N % 8 == 0][data]
// where the header maps each tensor name to {"dtype": F32|F16|BF16|F64|I64|I32|U8, "shape": [...],
// "data_offsets": [begin, end]} (byte offsets into the data, which is raw little-endian and
// row-major), plus an optional "__metadata__": {string: string}.
// The reader checks everything against the file before use: header length, JSON structure
// (depth, sizes), dtypes, shapes, sizes vs offsets, and that the tensors tile the data exactly
// (no overlap, no gap, nothing out of range). The writer is atomic: it writes a temporary file in
// the target's directory, fsyncs it and renames it over the target, so a failure or crash never
// leaves a half-written file behind or damages an existing one.
// Like torch_checkpoint.h there are two layers: byte-level (no engine; used by the fuzzer) and
// waffle::Tensor-level (load_safetensors / save_safetensors).
#pragma once
#include <cstdint>
#include <optional>
#include <string>
#include <utility>
#include <vector>

#include "engine/dtype.h"
#include "io/mapped_file.h"
#include "io/state_dict.h"

namespace waffle::io {

using Metadata = std::vector<std::pair<std::string, std::string>>;

struct SafetensorsEntry {
  std::string name;
  DType dtype = DType::F32;
  std::vector<int64_t> shape;
  uint64_t begin = 0, end = 0;  // byte offsets into the data section
};

struct SafetensorsHeader {
  std::vector<SafetensorsEntry> tensors;  // sorted by data offset (= the order written)
  Metadata metadata;                      // sorted by key
  uint64_t data_offset = 0;               // where the data section starts in the file
};

const char* safetensors_dtype_name(DType t);  // "F32"
std::optional<DType> safetensors_dtype(const std::string& name);
size_t safetensors_element_size(DType t);

// Parses and validates the header of a whole file held in `file`; `name` prefixes errors.
SafetensorsHeader parse_safetensors(Bytes file, const std::string& name);

// The JSON header for tensors with the given offsets, space-padded to a multiple of 8 bytes.
std::string make_safetensors_header(const std::vector<SafetensorsEntry>& tensors,
                                    const Metadata& metadata);


struct SafetensorsFile {
  StateDict tensors;  // contiguous CPU tensors, in data order
  Metadata metadata;
};

SafetensorsFile load_safetensors(const std::string& path);
// Tensors may live on any device and be non-contiguous; they are written as contiguous data.
void save_safetensors(const std::string& path, const StateDict& tensors,
                      const Metadata& metadata = {});

}  // namespace waffle::io
