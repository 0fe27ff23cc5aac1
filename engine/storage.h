// Storage: one allocation on one device, shared by every Tensor view of it.
// CPU memory is 64-byte aligned; CUDA memory comes from the stream-ordered pool
// (cudaMallocAsync), so a training loop does not cudaMalloc every step.
// Host blocks of 1 MiB and more are recycled through a cache (engine/storage.cpp);
// host_block_stats() counts how they were served.
// memory_stats() reports the bytes our tensors hold now and at peak, per device.
#pragma once
#include <cstddef>
#include <cstdint>

#include "engine/dtype.h"

namespace waffle {

class Storage {
 public:
  Storage(size_t bytes, Device device);
  ~Storage();
  Storage(const Storage&) = delete;
  Storage& operator=(const Storage&) = delete;

  void* data() const { return data_; }
  size_t bytes() const { return bytes_; }
  Device device() const { return device_; }

 private:
  void* data_ = nullptr;
  size_t bytes_ = 0;
  size_t block_bytes_ = 0;  // host: the block's real size (a recycled block may be larger)
  Device device_;
};

struct MemoryStats {
  int64_t current_bytes = 0;
  int64_t peak_bytes = 0;
};
MemoryStats memory_stats(Device d);
void reset_peak_memory(Device d);

// Host blocks of 1 MiB and more since the process started: taken from the OS, or recycled.
struct HostBlockStats {
  int64_t fresh = 0, recycled = 0;
};
HostBlockStats host_block_stats();

}  // namespace waffle
