// MappedFile: a whole file mapped read-only into memory (mmap), as one byte span.
// The checkpoint and weight readers parse straight out of this span, so loading a large state
// dict costs one copy (mapped page -> tensor) and no read buffers. Empty files map to an empty
// span. Errors name the path and the system's reason.
#pragma once
#include <cstddef>
#include <cstdint>
#include <span>
#include <string>
#include <vector>

namespace waffle::io {

using Bytes = std::span<const uint8_t>;

class MappedFile {
 public:
  explicit MappedFile(const std::string& path);
  ~MappedFile();
  MappedFile(const MappedFile&) = delete;
  MappedFile& operator=(const MappedFile&) = delete;

  Bytes bytes() const { return {static_cast<const uint8_t*>(data_), size_}; }
  size_t size() const { return size_; }
  const std::string& path() const { return path_; }

 private:
  std::string path_;
  void* data_ = nullptr;
  size_t size_ = 0;
};

// Writes the concatenation of `pieces` to `path` atomically: a temporary file in the same
// folder, fsync, rename over the target, fsync of the folder. A failure leaves the target as it
// was and no temporary file behind. The one atomic writer of io (weights, labels, points).
void write_file_atomic(const std::string& path, const std::vector<Bytes>& pieces);

}  // namespace waffle::io
