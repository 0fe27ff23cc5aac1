// ZipReader: the read-only zip container under torch.save files, parsed from one byte span.
// Supports what torch (and Python's zipfile) write: stored entries, data descriptors (sizes are
// taken from the central directory), ZIP64 (end-of-central-directory locator and record, and
// the 0x0001 extra field in central and local headers). Compressed or encrypted entries are
// listed but refused when read. Every offset, size and name length is checked against the
// span before it is used; any inconsistency throws waffle::Error naming the file (`name`) and
// the problem. Entry data is returned as sub-spans of the input (no copy).
#pragma once
#include <cstdint>
#include <string>
#include <unordered_map>
#include <vector>

#include "io/mapped_file.h"

namespace waffle::io {

struct ZipEntry {
  std::string name;
  uint16_t method = 0;  // 0 = stored; 8 = deflate, ...
  uint16_t flags = 0;
  uint32_t crc32 = 0;
  uint64_t compressed_size = 0;
  uint64_t size = 0;
  uint64_t local_header_offset = 0;
  uint64_t data_offset = 0;  // first byte of the entry's data (after the local header)
};

struct ZipOptions {
  bool verify_crc = true;  // check each entry's CRC-32 when it is read
};

class ZipReader {
 public:
  // `bytes` must outlive the reader; `name` (usually the path) prefixes every error message.
  ZipReader(Bytes bytes, std::string name, ZipOptions options = {});

  const std::vector<ZipEntry>& entries() const { return entries_; }
  const ZipEntry* find(const std::string& entry_name) const;  // nullptr when absent
  // The stored bytes of an entry; throws for compressed/encrypted entries or a CRC mismatch.
  Bytes read(const ZipEntry& entry) const;
  const std::string& name() const { return name_; }

 private:
  void parse();
  void parse_central_directory(uint64_t offset, uint64_t size, uint64_t count);
  [[noreturn]] void fail(const std::string& what) const;

  Bytes bytes_;
  std::string name_;
  ZipOptions options_;
  std::vector<ZipEntry> entries_;
  std::unordered_map<std::string, size_t> index_;
};

uint32_t crc32_update(uint32_t crc, Bytes data);  // standard zip CRC-32 (poly 0xEDB88320)

}  // namespace waffle::io
