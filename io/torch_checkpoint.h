// Reading torch.save checkpoints (the zip format of PyTorch >= 1.6) without Python or libtorch.
// A file is a zip archive "<prefix>/data.pkl" (a protocol-2 pickle), "<prefix>/data/<key>" (raw
// little-endian storages), "<prefix>/version", optionally "<prefix>/byteorder"; see SPEC
// section 4. The checkpoint may be the authors' {"epoch", "net", "optim", "scheduler",
// "scaler", "best_miou"} or a bare state dict; a leading "module." (DataParallel) is stripped
// from every key. The legacy pre-1.6 format is refused with instructions to re-save.
// Two layers:
//  - parse_torch_checkpoint: from the file's bytes to a list of TorchTensor views (dtype, shape,
//    strides, a span of the storage) plus a summary of the other entries. No engine needed;
//    this is what `waffle inspect` and the fuzzer use.
//  - load_torch_checkpoint: maps a file and materializes each state-dict tensor as a
//    contiguous CPU waffle::Tensor.
// Every failure is a waffle::Error whose message names the file and what is wrong.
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

// One tensor of the checkpoint, still inside the file.
struct TorchTensor {
  DType dtype = DType::F32;
  std::string storage_class;  // "torch.FloatStorage"; torch.BoolStorage reads as U8 0/1
  std::vector<int64_t> shape, strides;
  int64_t offset = 0;  // in elements, into the storage
  std::string storage_key, location;
  size_t element_size = 4;
  Bytes storage;  // the whole storage, numel * element_size bytes

  int64_t numel() const;
  size_t nbytes() const { return static_cast<size_t>(numel()) * element_size; }
  bool is_contiguous() const;
};

// Copies t's elements in row-major order into dst (t.nbytes() bytes).
void copy_contiguous(const TorchTensor& t, void* dst);

// A top-level entry of the checkpoint other than the state dict.
struct CheckpointEntry {
  std::string name;
  std::string description;      // "int 7", "optimizer state: 1 param group (lr=0.002, ...)"
  std::optional<double> number;  // for numbers (and one-element float tensors)
};

struct TorchCheckpointInfo {
  std::vector<std::pair<std::string, TorchTensor>> tensors;  // the state dict, in file order
  std::vector<CheckpointEntry> entries;                      // the rest, in file order
  std::string state_dict_key;        // "net" (or "state_dict", "model"); "" for a bare state dict
  bool stripped_module_prefix = false;
  std::string archive_prefix;        // "archive" (newer torch) or the file's stem (older)
  std::optional<int64_t> epoch;
  std::optional<double> best_miou;
};

struct TorchReadOptions {
  bool verify_crc = true;  // the fuzzer turns this off to reach the pickle parser
};

// `file` must stay alive while the result's spans are used; `name` prefixes error messages.
TorchCheckpointInfo parse_torch_checkpoint(Bytes file, const std::string& name,
                                           const TorchReadOptions& options = {});

struct TorchCheckpoint {
  StateDict state;  // contiguous CPU tensors, names without "module."
  std::vector<CheckpointEntry> entries;
  std::string state_dict_key;
  bool stripped_module_prefix = false;
  std::optional<int64_t> epoch;
  std::optional<double> best_miou;
};

TorchCheckpoint load_torch_checkpoint(const std::string& path);

// True when the bytes start like the legacy (pre-1.6) torch.save format.
bool is_legacy_torch_file(Bytes file);

}  // namespace waffle::io
