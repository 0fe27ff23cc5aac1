// Storage allocation and the per-device byte counters behind memory_stats().
#include "engine/storage.h"

#include <atomic>
#include <cstdlib>
#include <new>

#include "engine/error.h"
#include "kernels/device.h"

namespace waffle {
namespace {

struct Counter {
  std::atomic<int64_t> current{0};
  std::atomic<int64_t> peak{0};
  void add(int64_t n) {
    int64_t now = current.fetch_add(n) + n;
    int64_t p = peak.load();
    while (now > p && !peak.compare_exchange_weak(p, now)) {
    }
  }
};
Counter& counter(Device d) {
  static Counter cpu, cuda;
  return d == Device::CPU ? cpu : cuda;
}

}  // namespace

Storage::Storage(size_t bytes, Device device) : bytes_(bytes), device_(device) {
  size_t request = bytes == 0 ? 64 : bytes;
  if (device == Device::CPU) {
    data_ = std::aligned_alloc(64, (request + 63) / 64 * 64);
    if (!data_) throw Error(str("out of host memory allocating ", bytes, " bytes"));
  } else {
    WAFFLE_CUDA_ONLY(data_ = kernels::cuda::malloc_async(request, kernels::cuda::current_stream()));
  }
  counter(device).add(static_cast<int64_t>(bytes));
}

Storage::~Storage() {
  if (device_ == Device::CPU) {
    std::free(data_);
  } else {
#ifdef WAFFLE_WITH_CUDA
    try {
      kernels::cuda::free_async(data_, kernels::cuda::current_stream());
    } catch (...) {  // a destructor must not throw; the pool reclaims it at exit
    }
#endif
  }
  counter(device_).add(-static_cast<int64_t>(bytes_));
}

MemoryStats memory_stats(Device d) {
  return {counter(d).current.load(), counter(d).peak.load()};
}
void reset_peak_memory(Device d) { counter(d).peak.store(counter(d).current.load()); }

}  // namespace waffle
