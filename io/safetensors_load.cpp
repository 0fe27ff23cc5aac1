// Tensor-level safetensors: load a file into contiguous CPU tensors, save a StateDict.
// Byte-level parsing and the atomic write are in safetensors.cpp.
#include "engine/error.h"
#include "engine/tensor.h"
#include "io/safetensors.h"

namespace waffle::io {

SafetensorsFile load_safetensors(const std::string& path) {
  MappedFile file(path);
  const SafetensorsHeader h = parse_safetensors(file.bytes(), path);
  SafetensorsFile out;
  out.metadata = h.metadata;
  out.tensors.reserve(h.tensors.size());
  for (const SafetensorsEntry& e : h.tensors) {
    const uint8_t* src = file.bytes().data() + h.data_offset + e.begin;
    out.tensors.emplace_back(e.name, Tensor::from_host(src, e.shape, e.dtype));
  }
  return out;
}

void save_safetensors(const std::string& path, const StateDict& tensors, const Metadata& metadata) {
  std::vector<Tensor> hold;  // contiguous CPU copies where needed, alive until written
  std::vector<SafetensorsEntry> entries;
  hold.reserve(tensors.size());
  entries.reserve(tensors.size());
  uint64_t at = 0;
  for (const auto& [name, tensor] : tensors) {
    WAFFLE_CHECK(tensor.defined(), path, ": tensor '", name, "' is undefined; nothing was written");
    WAFFLE_CHECK(safetensors_element_size(tensor.dtype()) != 0, path, ": tensor '", name,
                 "' has a dtype the format cannot hold");
    Tensor t = tensor.is_cuda() ? tensor.to(Device::CPU) : tensor;
    if (!t.is_contiguous()) t = t.contiguous();
    SafetensorsEntry e;
    e.name = name;
    e.dtype = t.dtype();
    e.shape = t.shape();
    e.begin = at;
    e.end = at + t.nbytes();
    at = e.end;
    entries.push_back(std::move(e));
    hold.push_back(std::move(t));
  }
  const std::string header = make_safetensors_header(entries, metadata);
  uint8_t len[8];
  for (int k = 0; k < 8; ++k) len[k] = static_cast<uint8_t>(static_cast<uint64_t>(header.size()) >> (8 * k));
  std::vector<Bytes> pieces;
  pieces.reserve(hold.size() + 2);
  pieces.emplace_back(len, 8);
  pieces.emplace_back(reinterpret_cast<const uint8_t*>(header.data()), header.size());
  for (const Tensor& t : hold)
    pieces.emplace_back(static_cast<const uint8_t*>(t.data_ptr()), t.nbytes());
  write_file_atomic(path, pieces);
}

}  // namespace waffle::io
