// libFuzzer entry point for the untrusted-input readers: every input is fed to
//  1. the torch.save reader (zip container -> pickle -> state dict views), with each tensor of
//     the state dict materialized (strided copies included), CRC checks off so that mutations
//     reach the pickle;
//  2. the pickle machine directly (the seeds include bare data.pkl files);
//  3. the safetensors header parser, touching every tensor's bytes.
// Only waffle::Error may come out of a reader: anything else (a crash, a sanitizer report,
// another exception type, a leak) is a finding. Build and run with tests/fuzz/run_fuzz.sh.
#include <cstdint>
#include <cstring>
#include <vector>

#include "engine/error.h"
#include "io/pickle.h"
#include "io/safetensors.h"
#include "io/torch_checkpoint.h"

using namespace waffle::io;

namespace {
volatile uint8_t g_sink;  // keeps the reads of tensor data from being optimized away
}

extern "C" int LLVMFuzzerTestOneInput(const uint8_t* data, size_t size) {
  const Bytes bytes(data, size);
  try {
    TorchReadOptions options;
    options.verify_crc = false;
    const TorchCheckpointInfo info = parse_torch_checkpoint(bytes, "fuzz.pth", options);
    for (const auto& [name, t] : info.tensors) {
      if (t.nbytes() > (size_t{4} << 20)) continue;  // validated; copying it is just slow
      std::vector<uint8_t> buf(t.nbytes() + 1);
      copy_contiguous(t, buf.data());
      g_sink = buf[t.nbytes() / 2];
    }
    for (const CheckpointEntry& e : info.entries) g_sink = static_cast<uint8_t>(e.description.size());
  } catch (const waffle::Error&) {
  }
  try {
    const Unpickled u = unpickle(bytes, "fuzz.pkl");
    g_sink = static_cast<uint8_t>(py_describe(u.root()).size());
  } catch (const waffle::Error&) {
  }
  try {
    const SafetensorsHeader h = parse_safetensors(bytes, "fuzz.safetensors");
    for (const SafetensorsEntry& e : h.tensors)
      if (e.end > e.begin) g_sink = data[h.data_offset + e.end - 1];
  } catch (const waffle::Error&) {
  }
  return 0;
}
