// Storage allocation and the per-device byte counters behind memory_stats().
#include "engine/storage.h"

#include <atomic>
#include <cstdlib>
#include <map>
#include <mutex>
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

// Host blocks of 1 MiB and more are recycled: a fresh 60 MB block from the OS costs ~15,000
// page faults on first touch (~30 ms here), which every op of the network would otherwise pay
// for its output. Freed blocks wait in 1 MiB size classes, at most kHostCacheBytes in all (the
// smallest go first when it is full); a request takes the smallest waiting block of its class
// or up to 25 % larger, so scans of different sizes (N changes every scan) reuse each other's
// blocks. The cache is never destroyed: storages may outlive it.
constexpr size_t kHostCacheMin = size_t(1) << 20, kHostCacheBytes = size_t(1) << 30;

size_t host_class(size_t bytes) {
  return bytes < kHostCacheMin ? (bytes + 63) / 64 * 64 : (bytes + kHostCacheMin - 1) / kHostCacheMin * kHostCacheMin;
}

class HostCache {
 public:
  static HostCache& get() {
    static HostCache* c = new HostCache;
    return *c;
  }
  // A waiting block of at least `cls` bytes and at most 25 % more, and its size; null if none.
  void* take(size_t cls, size_t* got) {
    std::lock_guard<std::mutex> lock(m_);
    auto it = free_.lower_bound(cls);
    if (it == free_.end() || it->first > cls + cls / 4) {
      ++stats_.fresh;
      return nullptr;
    }
    void* p = it->second;
    *got = it->first;
    cached_ -= it->first;
    free_.erase(it);
    ++stats_.recycled;
    return p;
  }
  void give(void* p, size_t cls) {
    std::lock_guard<std::mutex> lock(m_);
    while (cached_ + cls > kHostCacheBytes && !free_.empty()) {
      std::free(free_.begin()->second);
      cached_ -= free_.begin()->first;
      free_.erase(free_.begin());
    }
    if (cls > kHostCacheBytes) {
      std::free(p);
      return;
    }
    free_.emplace(cls, p);
    cached_ += cls;
  }
  HostBlockStats stats() {
    std::lock_guard<std::mutex> lock(m_);
    return stats_;
  }

 private:
  std::mutex m_;
  std::multimap<size_t, void*> free_;
  size_t cached_ = 0;
  HostBlockStats stats_;
};

}  // namespace

Storage::Storage(size_t bytes, Device device) : bytes_(bytes), device_(device) {
  size_t request = bytes == 0 ? 64 : bytes;
  if (device == Device::CPU) {
    const size_t cls = host_class(request);
    block_bytes_ = cls;
    data_ = cls >= kHostCacheMin ? HostCache::get().take(cls, &block_bytes_) : nullptr;
    if (!data_) data_ = std::aligned_alloc(64, cls);
    if (!data_) throw Error(str("out of host memory allocating ", bytes, " bytes"));
  } else {
    WAFFLE_CUDA_ONLY(data_ = kernels::cuda::malloc_async(request, kernels::cuda::current_stream()));
  }
  counter(device).add(static_cast<int64_t>(bytes));
}

Storage::~Storage() {
  if (device_ == Device::CPU) {
    if (block_bytes_ >= kHostCacheMin)
      HostCache::get().give(data_, block_bytes_);
    else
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
HostBlockStats host_block_stats() { return HostCache::get().stats(); }
void reset_peak_memory(Device d) { counter(d).peak.store(counter(d).current.load()); }

}  // namespace waffle
