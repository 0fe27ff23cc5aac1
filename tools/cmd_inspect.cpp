// `waffle inspect FILE`: a quick look inside a torch.save checkpoint (.pth) or one of our weight
// files (.safetensors): every tensor (name, dtype, shape), the parameter count, and the other
// entries (epoch, best_miou, optimizer/scheduler summaries) or the file's metadata.
// Nothing is materialized: the readers' byte-level layers validate the file and list it.
// The waffle command dispatcher calls cmd_inspect(args) with the arguments after "inspect";
// a file it cannot read throws waffle::Error (printed by main, exit 1); usage errors exit 2.
#include <algorithm>
#include <cstdio>
#include <iostream>
#include <string>
#include <vector>

#include "engine/error.h"
#include "io/mapped_file.h"
#include "io/safetensors.h"
#include "io/torch_checkpoint.h"
#include "tools/commands.h"

namespace waffle {
namespace {

const char* kUsage =
    "usage: waffle inspect FILE\n"
    "  Lists the tensors (name, dtype, shape) of a torch.save checkpoint (.pth/.pt) or a\n"
    "  .safetensors weight file, the parameter count, and the checkpoint's other entries\n"
    "  (epoch, best_miou, optimizer, scheduler) or the file's metadata.\n";

std::string shape_text(const std::vector<int64_t>& s) {
  std::string out = "[";
  for (size_t d = 0; d < s.size(); ++d) out += str(d ? ", " : "", s[d]);
  return out + "]";
}

// BatchNorm buffers are not trainable parameters; count them apart so the total can be held
// against the model sizes in SPEC section 3.
bool is_buffer(const std::string& name) {
  return name.ends_with(".running_mean") || name.ends_with(".running_var") ||
         name.ends_with(".num_batches_tracked");
}

struct Row {
  std::string name, dtype, shape;
  int64_t numel;
};

void print_rows(const std::vector<Row>& rows) {
  size_t w = 4, wd = 5;
  for (const Row& r : rows) w = std::max(w, r.name.size()), wd = std::max(wd, r.dtype.size());
  std::printf("  %-*s  %-*s  %s\n", static_cast<int>(w), "name", static_cast<int>(wd), "dtype", "shape");
  int64_t total = 0, buffers = 0;
  for (const Row& r : rows) {
    std::printf("  %-*s  %-*s  %s\n", static_cast<int>(w), r.name.c_str(), static_cast<int>(wd),
                r.dtype.c_str(), r.shape.c_str());
    total += r.numel;
    if (is_buffer(r.name)) buffers += r.numel;
  }
  std::printf("%zu tensors, %lld values; %lld parameters without BatchNorm buffers (%.3f M)\n",
              rows.size(), static_cast<long long>(total), static_cast<long long>(total - buffers),
              static_cast<double>(total - buffers) / 1e6);
}

bool looks_like_safetensors(io::Bytes b) { return b.size() >= 9 && b[8] == '{' && b[6] == 0 && b[7] == 0; }

void inspect_torch(const io::MappedFile& f) {
  const io::TorchCheckpointInfo info = io::parse_torch_checkpoint(f.bytes(), f.path());
  std::string where = info.state_dict_key.empty() ? "a bare state dict"
                                                  : str("state dict under '", info.state_dict_key, "'");
  if (info.stripped_module_prefix) where += ", 'module.' prefix stripped";
  std::printf("%s: torch.save checkpoint (archive '%s', %s)\n", f.path().c_str(),
              info.archive_prefix.c_str(), where.c_str());
  std::vector<Row> rows;
  rows.reserve(info.tensors.size());
  std::string locations;
  for (const auto& [name, t] : info.tensors) {
    std::string dt = t.storage_class == "torch.BoolStorage" ? "bool" : dtype_name(t.dtype);
    if (!t.is_contiguous()) dt += "*";
    rows.push_back({name, dt, shape_text(t.shape), t.numel()});
    if (locations.find("'" + t.location + "'") == std::string::npos)
      locations += str(locations.empty() ? "" : ", ", "'", t.location, "'");
  }
  print_rows(rows);
  if (!locations.empty()) std::printf("saved from device %s (read onto the CPU)\n", locations.c_str());
  if (std::any_of(rows.begin(), rows.end(), [](const Row& r) { return r.dtype.ends_with("*"); }))
    std::printf("* a strided view in the file; it is loaded as a contiguous copy\n");
  if (!info.entries.empty()) {
    std::printf("other entries:\n");
    for (const io::CheckpointEntry& e : info.entries)
      std::printf("  %s: %s\n", e.name.c_str(), e.description.c_str());
  }
}

void inspect_safetensors(const io::MappedFile& f) {
  const io::SafetensorsHeader h = io::parse_safetensors(f.bytes(), f.path());
  std::printf("%s: safetensors weights (%zu-byte header)\n", f.path().c_str(),
              static_cast<size_t>(h.data_offset - 8));
  std::vector<Row> rows;
  rows.reserve(h.tensors.size());
  for (const io::SafetensorsEntry& e : h.tensors) {
    int64_t n = 1;
    for (int64_t s : e.shape) n *= s;
    rows.push_back({e.name, dtype_name(e.dtype), shape_text(e.shape), n});
  }
  print_rows(rows);
  if (!h.metadata.empty()) {
    std::printf("metadata:\n");
    for (const auto& [k, v] : h.metadata) std::printf("  %s: %s\n", k.c_str(), v.c_str());
  }
}

}  // namespace

int cmd_inspect(const Args& args) {
  if (args.size() == 1 && (args[0] == "-h" || args[0] == "--help")) {
    std::fputs(kUsage, stdout);
    return 0;
  }
  if (args.size() != 1 || args[0].empty() || args[0][0] == '-') {
    std::fprintf(stderr, "waffle inspect: %s\n%s",
                 args.empty() ? "missing FILE" : args.size() > 1 ? "expected one FILE" : str("unknown option '", args[0], "'").c_str(),
                 kUsage);
    return 2;
  }
  const io::MappedFile f(args[0]);
  const io::Bytes b = f.bytes();
  const bool zip = b.size() >= 4 && b[0] == 'P' && b[1] == 'K';
  if (!zip && !io::is_legacy_torch_file(b) && (looks_like_safetensors(b) || args[0].ends_with(".safetensors")))
    inspect_safetensors(f);
  else
    inspect_torch(f);
  return 0;
}

}  // namespace waffle
