// The torch.save reader against real PyTorch fixtures (tests/fixtures/pth, written by
// tools/reference/make_pth_fixtures.py with Debian's torch 1.13). Each valid NAME.pth must load
// to exactly the tensors in NAME.expected.safetensors (written by numpy in that script); each
// hostile file must be refused with its specific message. Engine-free pieces (zip, pickle) are
// also tested on hand-made bytes whose meaning comes from CPython's pickle.
#include <gtest/gtest.h>

#include "tests/test_util.h"

#include <cstring>
#include <fstream>
#include <functional>
#include <string>
#include <vector>

#include "engine/error.h"
#include "io/mapped_file.h"
#include "io/pickle.h"
#include "io/safetensors.h"
#include "io/torch_checkpoint.h"
#include "io/zip_reader.h"

namespace waffle::io {
namespace {

const auto fixture = test::pth_fixture;

using test::error_of;

std::vector<uint8_t> read_all(const std::string& path) {
  std::ifstream f(path, std::ios::binary);
  return std::vector<uint8_t>(std::istreambuf_iterator<char>(f), {});
}

// A byte string from a literal that may hold NULs.
#define B(lit) std::string(lit, sizeof(lit) - 1)

Bytes as_bytes(const std::string& s) { return {reinterpret_cast<const uint8_t*>(s.data()), s.size()}; }

const std::string* meta(const Metadata& m, const std::string& key) {
  for (const auto& [k, v] : m)
    if (k == key) return &v;
  return nullptr;
}

struct ValidCase {
  const char* file;
  const char* expected;  // NAME of NAME.expected.safetensors
};

class ValidCheckpoint : public ::testing::TestWithParam<ValidCase> {};

TEST_P(ValidCheckpoint, MatchesExpectedTensorsExactly) {
  const ValidCase c = GetParam();
  const TorchCheckpoint ck = load_torch_checkpoint(fixture(std::string(c.file) + ".pth"));
  const SafetensorsFile ex = load_safetensors(fixture(std::string(c.expected) + ".expected.safetensors"));
  ASSERT_EQ(ck.state.size(), ex.tensors.size());
  for (size_t i = 0; i < ex.tensors.size(); ++i) {
    const auto& [name, t] = ck.state[i];
    const auto& [ename, et] = ex.tensors[i];
    SCOPED_TRACE(ename);
    EXPECT_EQ(name, ename);  // same order as the file's state dict
    EXPECT_EQ(t.dtype(), et.dtype());
    EXPECT_EQ(t.shape(), et.shape());
    EXPECT_FALSE(t.is_cuda());
    EXPECT_TRUE(t.is_contiguous());
    ASSERT_EQ(t.nbytes(), et.nbytes());
    if (t.nbytes() > 0) {
      EXPECT_EQ(std::memcmp(t.data_ptr(), et.data_ptr(), t.nbytes()), 0);
    }
  }
  const std::string* key = meta(ex.metadata, "state_dict_key");
  ASSERT_NE(key, nullptr);
  EXPECT_EQ(ck.state_dict_key, *key);
  if (const std::string* epoch = meta(ex.metadata, "epoch")) {
    ASSERT_TRUE(ck.epoch.has_value());
    EXPECT_EQ(*ck.epoch, std::stoll(*epoch));
  } else {
    EXPECT_FALSE(ck.epoch.has_value());
  }
  if (const std::string* miou = meta(ex.metadata, "best_miou")) {
    ASSERT_TRUE(ck.best_miou.has_value());
    EXPECT_EQ(*ck.best_miou, std::stod(*miou));  // repr() round-trips exactly
  }
  std::string entries;
  for (const CheckpointEntry& e : ck.entries) entries += (entries.empty() ? "" : ",") + e.name;
  const std::string* want = meta(ex.metadata, "entries");
  EXPECT_EQ(entries, want ? *want : "");
}

INSTANTIATE_TEST_SUITE_P(
    Fixtures, ValidCheckpoint,
    ::testing::Values(ValidCase{"war_f8_l2", "war_f8_l2"}, ValidCase{"wi_f8_l3", "wi_f8_l3"},
                      ValidCase{"bare_state_dict", "bare_state_dict"},
                      ValidCase{"module_prefix", "module_prefix"}, ValidCase{"fp16", "fp16"},
                      ValidCase{"bf16", "bf16"}, ValidCase{"cuda_location", "cuda_location"},
                      ValidCase{"strided_view", "strided_view"},
                      ValidCase{"shared_storage", "shared_storage"},
                      ValidCase{"int_dtypes", "int_dtypes"}, ValidCase{"zip64", "war_f8_l2"},
                      ValidCase{"zip64_pyzip", "war_f8_l2"},
                      ValidCase{"archive_prefix", "war_f8_l2"}, ValidCase{"parameter", "parameter"},
                      ValidCase{"tensor_metric", "tensor_metric"}),
    [](const auto& info) { return std::string(info.param.file); });

// SPEC section 4 names and shapes at F=8, C=5, depth 3.
TEST(TorchCheckpoint, SpecKeysAndShapes) {
  const TorchCheckpoint ck = load_torch_checkpoint(fixture("wi_f8_l3.pth"));
  auto shape = [&](const std::string& k) {
    const Tensor* t = find_tensor(ck.state, k);
    return t ? t->shape() : Shape{-1};
  };
  EXPECT_EQ(shape("embed.norm.running_var"), (Shape{5}));
  EXPECT_EQ(shape("embed.conv1.weight"), (Shape{8, 5, 1}));
  EXPECT_EQ(shape("embed.conv2.1.weight"), (Shape{8, 5, 1, 1}));
  EXPECT_EQ(shape("embed.conv2.4.weight"), (Shape{8, 8, 1, 1}));
  EXPECT_EQ(shape("embed.final.weight"), (Shape{8, 16, 1}));
  EXPECT_EQ(shape("waffleiron.channel_mix.2.mlp.2.weight"), (Shape{8, 8, 1}));
  EXPECT_EQ(shape("waffleiron.channel_mix.2.scale.weight"), (Shape{8, 1, 1}));
  EXPECT_EQ(shape("waffleiron.spatial_mix.1.ffn.0.weight"), (Shape{8, 1, 3, 3}));
  EXPECT_EQ(shape("classif.weight"), (Shape{5, 8, 1}));
  EXPECT_EQ(shape("classif.bias"), (Shape{5}));
  const Tensor* nbt = find_tensor(ck.state, "embed.norm.num_batches_tracked");
  ASSERT_NE(nbt, nullptr);
  EXPECT_EQ(nbt->dtype(), DType::I64);
  EXPECT_EQ(nbt->shape(), Shape{});
  // 5 BN + conv1 (2) + BN + conv + BN + conv + final (2) = 5+2+5+1+5+1+2 in the embedding;
  // per layer: channel mix 5+2+2+1, spatial mix 5+2+2+1; the classifier 2.
  EXPECT_EQ(ck.state.size(), size_t{21 + 3 * 20 + 2});
}

TEST(TorchCheckpoint, ModulePrefixIsStripped) {
  const TorchCheckpoint ck = load_torch_checkpoint(fixture("module_prefix.pth"));
  EXPECT_TRUE(ck.stripped_module_prefix);
  for (const auto& [name, t] : ck.state) EXPECT_FALSE(name.starts_with("module.")) << name;
  EXPECT_NE(find_tensor(ck.state, "embed.conv1.weight"), nullptr);
}

TEST(TorchCheckpoint, Fp16KeepsIntegerCounters) {
  const TorchCheckpoint ck = load_torch_checkpoint(fixture("fp16.pth"));
  EXPECT_EQ(find_tensor(ck.state, "classif.weight")->dtype(), DType::F16);
  EXPECT_EQ(find_tensor(ck.state, "embed.norm.num_batches_tracked")->dtype(), DType::I64);
}

TEST(TorchCheckpoint, OtherEntriesAreSummarized) {
  MappedFile f(fixture("war_f8_l2.pth"));
  const TorchCheckpointInfo info = parse_torch_checkpoint(f.bytes(), f.path());
  EXPECT_EQ(info.archive_prefix, "war_f8_l2");  // torch 1.13 names the archive after the file
  ASSERT_EQ(info.entries.size(), 5u);
  EXPECT_EQ(info.entries[1].name, "optim");
  EXPECT_NE(info.entries[1].description.find("optimizer state: 1 param group"), std::string::npos)
      << info.entries[1].description;
  EXPECT_NE(info.entries[1].description.find("state for 42 parameter"), std::string::npos);
  EXPECT_NE(info.entries[2].description.find("scheduler"), std::string::npos);
  EXPECT_NE(info.entries[3].description.find("scale=65536"), std::string::npos);
  EXPECT_EQ(info.entries[4].name, "best_miou");  // a numpy.float64 in the file
  EXPECT_EQ(info.entries[4].number, 0.5173);
  const TorchCheckpointInfo cuda = [] {
    MappedFile g(fixture("cuda_location.pth"));
    return parse_torch_checkpoint(g.bytes(), g.path());
  }();
  EXPECT_EQ(cuda.tensors[0].second.location, "cuda:0");
}

TEST(TorchCheckpoint, StridedViewsAndSharedStorages) {
  MappedFile f(fixture("strided_view.pth"));
  const TorchCheckpointInfo info = parse_torch_checkpoint(f.bytes(), f.path());
  const TorchTensor& view = info.tensors[0].second;  // base[1:5, 2:9:2] of a 6x10 base
  EXPECT_EQ(view.offset, 12);
  EXPECT_EQ(view.strides, (std::vector<int64_t>{10, 2}));
  EXPECT_FALSE(view.is_contiguous());
  MappedFile g(fixture("shared_storage.pth"));
  const TorchCheckpointInfo shared = parse_torch_checkpoint(g.bytes(), g.path());
  ASSERT_EQ(shared.tensors.size(), 4u);
  for (const auto& [n, t] : shared.tensors) EXPECT_EQ(t.storage.data(), shared.tensors[0].second.storage.data()) << n;
}

// ---------------------------------------------------------------- refusals
struct RefusalCase {
  const char* file;
  std::vector<const char*> must_contain;
};

class RefusedCheckpoint : public ::testing::TestWithParam<RefusalCase> {};

TEST_P(RefusedCheckpoint, NamesTheProblem) {
  const RefusalCase c = GetParam();
  const std::string path = fixture(c.file);
  const std::string msg = error_of([&] { load_torch_checkpoint(path); });
  EXPECT_NE(msg.find(path), std::string::npos) << msg;  // every message names the file
  for (const char* s : c.must_contain) EXPECT_NE(msg.find(s), std::string::npos) << "missing '" << s << "' in: " << msg;
}

INSTANTIATE_TEST_SUITE_P(
    Fixtures, RefusedCheckpoint,
    ::testing::Values(
        RefusalCase{"legacy.pth", {"legacy", "PyTorch >= 1.6", "torch.save(torch.load("}},
        RefusalCase{"os_system.pth", {"'os.system'", "not allowed", "data.pkl"}},
        RefusalCase{"builtins_eval.pth", {"'builtins.eval'", "not allowed"}},
        RefusalCase{"truncated.pth", {"truncated"}},
        RefusalCase{"short_storage.pth", {"tensor 'w'", "shape [6]", "shorter than its tensor"}},
        RefusalCase{"short_entry.pth", {"crafted/data/0", "has 8 bytes", "16 bytes"}},
        RefusalCase{"deflate.pth", {"compressed", "deflate", "strided_view/data.pkl"}},
        RefusalCase{"big_endian.pth", {"big-endian"}},
        RefusalCase{"no_state_dict.pth", {"no state dict", "'weights'"}},
        RefusalCase{"non_tensor_entry.pth", {"entry 'b'", "int 3", "not a tensor"}},
        RefusalCase{"dtypes.safetensors", {"not a zip archive"}},
        RefusalCase{"does_not_exist.pth", {"cannot open"}}),
    [](const auto& info) {
      std::string n = info.param.file;
      return n.substr(0, n.find('.'));
    });

// Every prefix of a real file is refused with an error (never a crash or a read past the end).
TEST(TorchCheckpoint, EveryTruncationIsRefused) {
  const std::vector<uint8_t> data = read_all(fixture("strided_view.pth"));
  ASSERT_GT(data.size(), 1000u);
  for (size_t n = 0; n < data.size(); ++n) {
    const std::vector<uint8_t> cut(data.begin(), data.begin() + static_cast<std::ptrdiff_t>(n));
    EXPECT_THROW(parse_torch_checkpoint(Bytes(cut.data(), cut.size()), "cut.pth"), Error) << n;
  }
}

// Every single-byte corruption either loads or is refused with a waffle::Error.
TEST(TorchCheckpoint, EveryByteFlipIsHandled) {
  const std::vector<uint8_t> data = read_all(fixture("shared_storage.pth"));
  size_t refused = 0;
  for (bool crc : {true, false}) {
    for (size_t i = 0; i < data.size(); ++i) {
      std::vector<uint8_t> bad = data;
      bad[i] ^= 0xA5;
      try {
        TorchReadOptions o;
        o.verify_crc = crc;
        const TorchCheckpointInfo info = parse_torch_checkpoint(Bytes(bad.data(), bad.size()), "flip.pth", o);
        for (const auto& [n, t] : info.tensors) {
          std::vector<uint8_t> buf(t.nbytes());
          copy_contiguous(t, buf.data());
        }
      } catch (const Error&) {
        ++refused;
      }
    }
  }
  EXPECT_GT(refused, data.size() / 2);
}

TEST(TorchCheckpoint, CorruptStorageFailsCrc) {
  std::vector<uint8_t> data = read_all(fixture("shared_storage.pth"));
  uint64_t at = 0;
  {
    ZipReader z(Bytes(data.data(), data.size()), "x");
    const ZipEntry* e = z.find("shared_storage/data/0");
    ASSERT_NE(e, nullptr);
    at = e->data_offset + 3;
  }
  data[at] ^= 1;
  const std::string msg = error_of([&] { parse_torch_checkpoint(Bytes(data.data(), data.size()), "bad.pth"); });
  EXPECT_NE(msg.find("shared_storage/data/0' fails its CRC-32 check"), std::string::npos) << msg;
}

// ---------------------------------------------------------------- zip
TEST(ZipReader, Crc32CheckValue) {
  EXPECT_EQ(crc32_update(0, as_bytes("123456789")), 0xCBF43926u);  // the standard check value
  EXPECT_EQ(crc32_update(0, as_bytes("")), 0u);
}

// The same archive in three containers (torch's own, ZIP64 everywhere, Python zipfile with
// ZIP64 local headers) gives the same entries and bytes.
TEST(ZipReader, Zip64ContainersMatchTorchsOwn) {
  MappedFile a(fixture("war_f8_l2.pth")), b(fixture("zip64.pth")), c(fixture("zip64_pyzip.pth"));
  ZipReader za(a.bytes(), a.path()), zb(b.bytes(), b.path()), zc(c.bytes(), c.path());
  ASSERT_EQ(za.entries().size(), zb.entries().size());
  ASSERT_EQ(za.entries().size(), zc.entries().size());
  for (const ZipEntry& e : za.entries()) {
    for (const ZipReader* z : {&zb, &zc}) {
      const ZipEntry* o = z->find(e.name);
      ASSERT_NE(o, nullptr) << e.name;
      Bytes x = za.read(e), y = z->read(*o);
      ASSERT_EQ(x.size(), y.size());
      EXPECT_EQ(std::memcmp(x.data(), y.data(), x.size()), 0) << e.name;
    }
  }
}

// ---------------------------------------------------------------- pickle
// pickle.dumps({'a': [1, -1, 300, 70000, -2**31, 2**40, -2**63, 1.5, True, False, None,
// 'h\u00e9llo', (1, 2), ()], 'b': b'\x00\xff'}, protocol=P) for P = 2 and 4 (CPython 3.11).
const std::string kPickle2(
    "\x80\x02\x7d\x71\x00\x28\x58\x01\x00\x00\x00\x61\x71\x01\x5d\x71\x02\x28\x4b\x01\x4a\xff\xff"
    "\xff\xff\x4d\x2c\x01\x4a\x70\x11\x01\x00\x4a\x00\x00\x00\x80\x8a\x06\x00\x00\x00\x00\x00\x01"
    "\x8a\x08\x00\x00\x00\x00\x00\x00\x00\x80\x47\x3f\xf8\x00\x00\x00\x00\x00\x00\x88\x89\x4e\x58"
    "\x06\x00\x00\x00\x68\xc3\xa9\x6c\x6c\x6f\x71\x03\x4b\x01\x4b\x02\x86\x71\x04\x29\x65\x58\x01"
    "\x00\x00\x00\x62\x71\x05\x63\x5f\x63\x6f\x64\x65\x63\x73\x0a\x65\x6e\x63\x6f\x64\x65\x0a\x71"
    "\x06\x58\x03\x00\x00\x00\x00\xc3\xbf\x71\x07\x58\x06\x00\x00\x00\x6c\x61\x74\x69\x6e\x31\x71"
    "\x08\x86\x71\x09\x52\x71\x0a\x75\x2e", 147);
const std::string kPickle4(
    "\x80\x04\x95\x58\x00\x00\x00\x00\x00\x00\x00\x7d\x94\x28\x8c\x01\x61\x94\x5d\x94\x28\x4b\x01"
    "\x4a\xff\xff\xff\xff\x4d\x2c\x01\x4a\x70\x11\x01\x00\x4a\x00\x00\x00\x80\x8a\x06\x00\x00\x00"
    "\x00\x00\x01\x8a\x08\x00\x00\x00\x00\x00\x00\x00\x80\x47\x3f\xf8\x00\x00\x00\x00\x00\x00\x88"
    "\x89\x4e\x8c\x06\x68\xc3\xa9\x6c\x6c\x6f\x94\x4b\x01\x4b\x02\x86\x94\x29\x65\x8c\x01\x62\x94"
    "\x43\x02\x00\xff\x94\x75\x2e", 99);

TEST(Pickle, DecodesWhatCPythonWrote) {
  for (const std::string* p : {&kPickle2, &kPickle4}) {
    const Unpickled u = unpickle(as_bytes(*p), "test.pkl");
    const PyValue* root = u.root();
    ASSERT_EQ(root->kind, PyKind::Dict);
    const PyValue* a = root->get("a");
    ASSERT_NE(a, nullptr);
    ASSERT_EQ(a->kind, PyKind::List);
    ASSERT_EQ(a->items.size(), 14u);
    const int64_t ints[] = {1, -1, 300, 70000, -2147483648LL, 1LL << 40, INT64_MIN};
    for (int k = 0; k < 7; ++k) {
      EXPECT_EQ(a->items[k]->kind, PyKind::Int);
      EXPECT_EQ(a->items[k]->i, ints[k]) << k;
    }
    EXPECT_EQ(a->items[7]->f, 1.5);
    EXPECT_TRUE(a->items[8]->b);
    EXPECT_FALSE(a->items[9]->b);
    EXPECT_EQ(a->items[10]->kind, PyKind::None);
    EXPECT_EQ(a->items[11]->s, "h\xc3\xa9llo");
    EXPECT_EQ(a->items[12]->items.size(), 2u);
    EXPECT_EQ(a->items[13]->kind, PyKind::Tuple);
    const PyValue* b = root->get("b");
    ASSERT_NE(b, nullptr);
    EXPECT_EQ(b->kind, PyKind::Bytes);
    EXPECT_EQ(b->s, B("\x00\xff"));
  }
}

TEST(Pickle, RefusesGlobalsOpcodesAndBrokenStructure) {
  struct Case {
    std::string bytes;
    const char* message;
  };
  const Case cases[] = {
      {B("\x80\x02" "cos\nsystem\n" "X\x02\x00\x00\x00ls" "\x85R."), "'os.system' is not allowed"},
      {B("\x80\x04\x8c\x08" "builtins" "\x8c\x04" "eval" "\x93."), "'builtins.eval' is not allowed"},
      {B("\x80\x02" "ctorch\nShortStorage\n."), "torch.ShortStorage' has no waffle dtype"},
      {B("\x80\x02" "ctorch._utils\n_rebuild_qtensor\n."), "_rebuild_qtensor' is not allowed"},
      {B("\x80\x02(i__main__\nX\n."), "opcode INST"},
      {B("\x80\x02" "ccollections\nOrderedDict\n)\x81."), "opcode NEWOBJ"},
      {B("\x80\x02\xff"), "unknown opcode 0xff"},
      {B("\x80\x02X\xff\xff\xff\x7f" "abc"), "truncated"},
      {B("\x80\x02N"), "ends before STOP"},
      {B("\x80\x02h\x05."), "memo entry 5"},
      {B("\x80\x02\x8a\x09\x01\x02\x03\x04\x05\x06\x07\x08\x09."), "64 bits"},
      {B("\x80\x02."), "stack underflow"},
      {B("\x80\x02N(a."), "stack underflow"},  // APPEND may not reach below a MARK
      {B("\x80\x02Nt."), "needs a MARK"},
      {B("\x80\x02))R."), "REDUCE calls a tuple"},
      {B("\x80\x02NNa."), "APPEND/APPENDS to a None"},
      {B("\x80\x02}]Ns."), "dict key of type list"},
      {B("\x80\x02" "ccollections\nOrderedDict\nK\x01\x85R."), "unexpected arguments"},
      {B("\x80\x02" "ctorch._utils\n_rebuild_tensor_v2\n)R."), "takes 6 or 7 arguments"},
      {B("\x80\x09."), "protocol 9"},
      {B("\x80\x02(X\x07\x00\x00\x00storageNX\x01\x00\x00\x00" "0" "X\x03\x00\x00\x00" "cpu" "K\x01tQ."),
       "not a storage type"},
  };
  for (const Case& c : cases) {
    const std::string msg = error_of([&] { unpickle(as_bytes(c.bytes), "evil.pkl"); });
    EXPECT_NE(msg.find(c.message), std::string::npos) << "want '" << c.message << "' in: " << msg;
    EXPECT_TRUE(msg.starts_with("evil.pkl: pickle: ")) << msg;
  }
}

// [torch.device('cuda', 0), torch.device('cpu'), np.float32(0.5), np.int64(-7), np.float16(1.5),
//  np.bool_(True), np.int32(-2), np.float64(0.1), np.uint8(200)] pickled by CPython (protocol 2).
TEST(Pickle, DevicesAndNumpyScalarsBecomeData) {
  MappedFile f(fixture("scalars.pkl"));
  const Unpickled u = unpickle(f.bytes(), f.path());
  const auto& v = u.root()->items;
  ASSERT_EQ(v.size(), 9u);
  EXPECT_EQ(v[0]->kind, PyKind::Device);
  EXPECT_EQ(v[0]->s, "cuda:0");
  EXPECT_EQ(v[1]->s, "cpu");
  EXPECT_EQ(v[2]->kind, PyKind::Float);
  EXPECT_EQ(v[2]->f, 0.5);
  EXPECT_EQ(v[3]->kind, PyKind::Int);
  EXPECT_EQ(v[3]->i, -7);
  EXPECT_EQ(v[4]->f, 1.5);
  EXPECT_EQ(v[5]->kind, PyKind::Bool);
  EXPECT_TRUE(v[5]->b);
  EXPECT_EQ(v[6]->i, -2);
  EXPECT_EQ(v[7]->f, 0.1);
  EXPECT_EQ(v[8]->i, 200);
}

TEST(Pickle, DeepNestingAndCyclesAreData) {
  // 200k nested lists: ']' x n then 'a' x (n-1) (the machine is a loop, not a recursion).
  const size_t n = 200000;
  std::string deep = "\x80\x02" + std::string(n, ']') + std::string(n - 1, 'a') + ".";
  const Unpickled u = unpickle(as_bytes(deep), "deep.pkl");
  EXPECT_EQ(u.root()->kind, PyKind::List);
  EXPECT_EQ(u.root()->items.size(), 1u);
  // A list that contains itself: EMPTY_LIST, BINPUT 0, BINGET 0, APPEND.
  const Unpickled c = unpickle(as_bytes(B("\x80\x02]q\x00h\x00" "a.")), "cycle.pkl");
  EXPECT_EQ(c.root()->items[0], c.root());
  // As a checkpoint it is simply the wrong structure.
  EXPECT_NE(error_of([&] { unpickle(as_bytes(std::string(3000000, 'N')), "big.pkl"); }).find("objects"),
            std::string::npos);
}

TEST(Pickle, LimitsBoundMemory) {
  PickleLimits small;
  small.max_values = 10;
  const std::string many = "\x80\x02" + std::string(20, 'N') + ".";
  EXPECT_NE(error_of([&] { unpickle(as_bytes(many), "x", small); }).find("more than 10 objects"), std::string::npos);
  PickleLimits memo;
  memo.max_memo = 3;
  std::string puts = "\x80\x02N";
  for (int k = 0; k < 5; ++k) puts += std::string("q") + static_cast<char>(k);
  EXPECT_NE(error_of([&] { unpickle(as_bytes(puts + "."), "x", memo); }).find("memo entries"), std::string::npos);
}

TEST(TorchCheckpoint, LegacyMagicIsRecognized) {
  const std::vector<uint8_t> legacy = read_all(fixture("legacy.pth"));
  EXPECT_TRUE(is_legacy_torch_file(Bytes(legacy.data(), legacy.size())));
  const std::vector<uint8_t> zip = read_all(fixture("bare_state_dict.pth"));
  EXPECT_FALSE(is_legacy_torch_file(Bytes(zip.data(), zip.size())));
}

}  // namespace
}  // namespace waffle::io
