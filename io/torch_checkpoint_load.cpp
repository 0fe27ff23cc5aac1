// load_torch_checkpoint: map the file, parse it (torch_checkpoint.cpp), and copy each tensor of
// the state dict into a contiguous CPU waffle::Tensor. Storage offsets and strides are applied
// here; shared storages simply give independent copies.
#include "engine/tensor.h"
#include "io/torch_checkpoint.h"

namespace waffle::io {

TorchCheckpoint load_torch_checkpoint(const std::string& path) {
  MappedFile file(path);
  TorchCheckpointInfo info = parse_torch_checkpoint(file.bytes(), path);
  TorchCheckpoint out;
  out.state.reserve(info.tensors.size());
  for (auto& [name, t] : info.tensors) {
    if (t.is_contiguous()) {
      const uint8_t* src = t.storage.data() + static_cast<size_t>(t.offset) * t.element_size;
      out.state.emplace_back(name, Tensor::from_host(src, t.shape, t.dtype));
    } else {
      Tensor dst = Tensor::empty(t.shape, t.dtype);
      copy_contiguous(t, dst.data_ptr());
      out.state.emplace_back(name, std::move(dst));
    }
  }
  out.entries = std::move(info.entries);
  out.state_dict_key = std::move(info.state_dict_key);
  out.stripped_module_prefix = info.stripped_module_prefix;
  out.epoch = info.epoch;
  out.best_miou = info.best_miou;
  return out;
}

}  // namespace waffle::io
