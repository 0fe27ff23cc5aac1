// ZipReader: locate the end-of-central-directory record (and its ZIP64 form), walk the central
// directory, and resolve each entry's data through its local header. See zip_reader.h.
// Layout reference: PKWARE APPNOTE 6.3 sections 4.3.6-4.3.16 and 4.5.3 (ZIP64 extra field).
#include "io/zip_reader.h"

#include <array>
#include <cstring>

#include "engine/error.h"

namespace waffle::io {
namespace {

constexpr uint32_t kLocalSig = 0x04034b50;
constexpr uint32_t kCentralSig = 0x02014b50;
constexpr uint32_t kEndSig = 0x06054b50;
constexpr uint32_t kEnd64Sig = 0x06064b50;
constexpr uint32_t kEnd64LocatorSig = 0x07064b50;
constexpr size_t kEndSize = 22, kEnd64LocatorSize = 20, kEnd64Size = 56;
constexpr size_t kCentralSize = 46, kLocalSize = 30;

uint16_t le16(const uint8_t* p) { return static_cast<uint16_t>(p[0] | (p[1] << 8)); }
uint32_t le32(const uint8_t* p) {
  return static_cast<uint32_t>(p[0]) | (static_cast<uint32_t>(p[1]) << 8) |
         (static_cast<uint32_t>(p[2]) << 16) | (static_cast<uint32_t>(p[3]) << 24);
}
uint64_t le64(const uint8_t* p) { return le32(p) | (static_cast<uint64_t>(le32(p + 4)) << 32); }

// True when [offset, offset + length) lies inside [0, limit); no overflow.
bool fits(uint64_t offset, uint64_t length, uint64_t limit) {
  return offset <= limit && length <= limit - offset;
}

const char* method_name(uint16_t m) {
  switch (m) {
    case 8: return "deflate";
    case 9: return "deflate64";
    case 12: return "bzip2";
    case 14: return "lzma";
    case 93: return "zstd";
    case 95: return "xz";
    default: return "unknown";
  }
}

// CRC-32 tables for slice-by-8: table[k][b] is the CRC of byte b followed by k zero bytes.
struct CrcTables {
  std::array<std::array<uint32_t, 256>, 8> t{};
  CrcTables() {
    for (uint32_t b = 0; b < 256; ++b) {
      uint32_t c = b;
      for (int k = 0; k < 8; ++k) c = (c & 1) ? 0xEDB88320u ^ (c >> 1) : c >> 1;
      t[0][b] = c;
    }
    for (uint32_t b = 0; b < 256; ++b)
      for (int k = 1; k < 8; ++k) t[k][b] = (t[k - 1][b] >> 8) ^ t[0][t[k - 1][b] & 0xFF];
  }
};

}  // namespace

uint32_t crc32_update(uint32_t crc, Bytes data) {
  static const CrcTables tables;
  const auto& t = tables.t;
  uint32_t c = ~crc;
  const uint8_t* p = data.data();
  size_t n = data.size();
  while (n >= 8) {
    uint32_t lo = le32(p) ^ c, hi = le32(p + 4);
    c = t[7][lo & 0xFF] ^ t[6][(lo >> 8) & 0xFF] ^ t[5][(lo >> 16) & 0xFF] ^ t[4][lo >> 24] ^
        t[3][hi & 0xFF] ^ t[2][(hi >> 8) & 0xFF] ^ t[1][(hi >> 16) & 0xFF] ^ t[0][hi >> 24];
    p += 8;
    n -= 8;
  }
  while (n-- > 0) c = t[0][(c ^ *p++) & 0xFF] ^ (c >> 8);
  return ~c;
}

ZipReader::ZipReader(Bytes bytes, std::string name, ZipOptions options)
    : bytes_(bytes), name_(std::move(name)), options_(options) {
  parse();
}

void ZipReader::fail(const std::string& what) const { throw Error(str(name_, ": ", what)); }

void ZipReader::parse() {
  const uint8_t* base = bytes_.data();
  const uint64_t size = bytes_.size();
  if (size < kEndSize)
    fail(str("only ", size, " bytes, too short for a zip archive (truncated?)"));

  // The end record sits in the last 22 + 65535 (max comment) bytes; scan back for it.
  uint64_t end_pos = 0;
  bool found = false;
  const uint64_t lowest = size >= kEndSize + 0xFFFF ? size - kEndSize - 0xFFFF : 0;
  for (uint64_t pos = size - kEndSize + 1; pos-- > lowest;) {
    if (le32(base + pos) == kEndSig && pos + kEndSize + le16(base + pos + 20) <= size) {
      end_pos = pos;
      found = true;
      break;
    }
  }
  if (!found)
    fail("no zip end-of-central-directory record: the file is truncated or is not a zip "
         "archive");
  const uint8_t* e = base + end_pos;
  uint64_t disk = le16(e + 4), cd_disk = le16(e + 6);
  uint64_t count = le16(e + 10), cd_size = le32(e + 12), cd_offset = le32(e + 16);
  uint64_t cd_limit = end_pos;  // the central directory ends before the end record(s)

  // ZIP64: a locator right before the end record points at the 64-bit end record.
  if (end_pos >= kEnd64LocatorSize && le32(e - kEnd64LocatorSize) == kEnd64LocatorSig) {
    const uint8_t* loc = e - kEnd64LocatorSize;
    uint64_t rec = le64(loc + 8);
    if (!fits(rec, kEnd64Size, end_pos - kEnd64LocatorSize))
      fail(str("ZIP64 end record offset ", rec, " lies outside the file (truncated?)"));
    const uint8_t* r = base + rec;
    if (le32(r) != kEnd64Sig) fail(str("no ZIP64 end record at offset ", rec));
    disk = le32(r + 16);
    cd_disk = le32(r + 20);
    count = le64(r + 32);
    cd_size = le64(r + 40);
    cd_offset = le64(r + 48);
    cd_limit = rec;
  }
  if (disk != 0 || cd_disk != 0) fail("multi-volume (split) zip archives are not supported");
  if (!fits(cd_offset, cd_size, cd_limit))
    fail(str("central directory (offset ", cd_offset, ", ", cd_size,
             " bytes) lies outside the file of ", size, " bytes (truncated?)"));
  parse_central_directory(cd_offset, cd_size, count);
}

void ZipReader::parse_central_directory(uint64_t offset, uint64_t size, uint64_t count) {
  const uint8_t* base = bytes_.data();
  if (count > size / kCentralSize)
    fail(str("central directory claims ", count, " entries in ", size, " bytes"));
  entries_.reserve(count);
  const uint64_t cd_end = offset + size;
  uint64_t p = offset;
  for (uint64_t i = 0; i < count; ++i) {
    if (!fits(p, kCentralSize, cd_end)) fail(str("central directory entry ", i, " is cut off"));
    const uint8_t* h = base + p;
    if (le32(h) != kCentralSig) fail(str("bad signature for central directory entry ", i));
    ZipEntry z;
    z.flags = le16(h + 8);
    z.method = le16(h + 10);
    z.crc32 = le32(h + 16);
    z.compressed_size = le32(h + 20);
    z.size = le32(h + 24);
    const uint64_t name_len = le16(h + 28), extra_len = le16(h + 30), comment_len = le16(h + 32);
    const uint32_t disk = le16(h + 34);
    z.local_header_offset = le32(h + 42);
    if (!fits(p + kCentralSize, name_len + extra_len + comment_len, cd_end))
      fail(str("central directory entry ", i, " has a name/extra/comment running past the "
               "directory"));
    z.name.assign(reinterpret_cast<const char*>(h + kCentralSize), name_len);

    // ZIP64 extra field: 64-bit values for exactly the 32-bit fields that are saturated, in
    // the order size, compressed size, local header offset, disk.
    const bool need_size = z.size == 0xFFFFFFFFu, need_csize = z.compressed_size == 0xFFFFFFFFu;
    const bool need_offset = z.local_header_offset == 0xFFFFFFFFu, need_disk = disk == 0xFFFF;
    if (need_size || need_csize || need_offset || need_disk) {
      const uint8_t* x = h + kCentralSize + name_len;
      uint64_t q = 0;
      bool got = false;
      while (q + 4 <= extra_len) {
        const uint16_t id = le16(x + q), len = le16(x + q + 2);
        if (q + 4 + len > extra_len) break;
        if (id == 0x0001) {
          const uint8_t* f = x + q + 4;
          uint64_t need = 8 * (need_size + need_csize + need_offset) + 4 * need_disk;
          if (len < need)
            fail(str("entry '", z.name, "': ZIP64 extra field has ", len, " bytes, needs ", need));
          if (need_size) z.size = le64(f), f += 8;
          if (need_csize) z.compressed_size = le64(f), f += 8;
          if (need_offset) z.local_header_offset = le64(f), f += 8;
          got = true;
          break;
        }
        q += 4 + len;
      }
      if (!got) fail(str("entry '", z.name, "' has saturated sizes but no ZIP64 extra field"));
    } else if (disk != 0) {
      fail(str("entry '", z.name, "' lives on disk ", disk, " of a split archive"));
    }

    // The local header repeats the name and has its own extra field (torch pads with it so
    // that data is 64-byte aligned); the data follows it.
    const uint64_t lh = z.local_header_offset;
    if (!fits(lh, kLocalSize, offset))
      fail(str("entry '", z.name, "': local header offset ", lh,
               " is outside the data area (truncated?)"));
    const uint8_t* l = base + lh;
    if (le32(l) != kLocalSig) fail(str("entry '", z.name, "': bad local header signature"));
    const uint64_t lname = le16(l + 26), lextra = le16(l + 28);
    if (!fits(lh + kLocalSize, lname + lextra, offset))
      fail(str("entry '", z.name, "': local header runs past the data area (truncated?)"));
    if (lname != name_len || std::memcmp(l + kLocalSize, z.name.data(), name_len) != 0)
      fail(str("entry '", z.name, "': local header names a different file"));
    z.data_offset = lh + kLocalSize + lname + lextra;
    if (!fits(z.data_offset, z.compressed_size, offset))
      fail(str("entry '", z.name, "': its ", z.compressed_size, " bytes at offset ", z.data_offset,
               " run past the data area (truncated?)"));
    if (!index_.emplace(z.name, entries_.size()).second)
      fail(str("duplicate entry '", z.name, "'"));
    entries_.push_back(std::move(z));
    p += kCentralSize + name_len + extra_len + comment_len;
  }
}

const ZipEntry* ZipReader::find(const std::string& entry_name) const {
  auto it = index_.find(entry_name);
  return it == index_.end() ? nullptr : &entries_[it->second];
}

Bytes ZipReader::read(const ZipEntry& z) const {
  if (z.flags & 1) fail(str("entry '", z.name, "' is encrypted; encrypted archives are refused"));
  if (z.method != 0)
    fail(str("entry '", z.name, "' is compressed (method ", z.method, ", ", method_name(z.method),
             "); only stored (uncompressed) entries are read, as torch.save writes them. "
             "Re-save the checkpoint with torch.save instead of repacking it with a zip tool"));
  if (z.compressed_size != z.size)
    fail(str("entry '", z.name, "' is stored but its sizes differ (", z.compressed_size, " vs ",
             z.size, ")"));
  Bytes data = bytes_.subspan(z.data_offset, z.size);
  if (options_.verify_crc) {
    const uint32_t crc = crc32_update(0, data);
    if (crc != z.crc32)
      fail(str("entry '", z.name, "' fails its CRC-32 check (stored ", z.crc32, ", computed ", crc,
               "): the file is corrupt"));
  }
  return data;
}

}  // namespace waffle::io
