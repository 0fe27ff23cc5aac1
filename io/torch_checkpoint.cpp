// parse_torch_checkpoint: zip -> pickle -> state dict views and a summary of the rest.
// Tensors are checked against their storages here (extent, element count, dtype), so that
// materializing them later is a plain bounded copy. See torch_checkpoint.h.
#include "io/torch_checkpoint.h"

#include <cstring>
#include <sstream>
#include <unordered_set>

#include "engine/error.h"
#include "io/pickle.h"
#include "io/zip_reader.h"

namespace waffle::io {
namespace {

// Materialized bytes may exceed the file (shared storages) but not without bound.
constexpr uint64_t kMaterializeSlackBytes = uint64_t{64} << 20;
constexpr uint64_t kMaterializeFileFactor = 4;

std::string join_shape(const std::vector<int64_t>& s) {
  std::string out = "[";
  for (size_t d = 0; d < s.size(); ++d) out += str(d ? ", " : "", s[d]);
  return out + "]";
}

std::string short_number(double x) {
  std::ostringstream os;
  os.precision(6);
  os << x;
  return os.str();
}

class Parser {
 public:
  Parser(Bytes file, const std::string& name, const TorchReadOptions& options)
      : file_(file), name_(name), zip_(file, name, ZipOptions{options.verify_crc}) {}

  TorchCheckpointInfo run();

 private:
  [[noreturn]] void fail(const std::string& what) const { throw Error(str(name_, ": ", what)); }
  void find_prefix();
  void check_byteorder();
  Bytes storage_bytes(const StorageRef& s);
  TorchTensor make_tensor(const std::string& key, const TensorRef& t);
  void read_state_dict(const PyValue* sd);
  CheckpointEntry describe_entry(const std::string& key, const PyValue* v);
  std::string entry_path(const std::string& rel) const {
    return prefix_.empty() ? rel : prefix_ + "/" + rel;
  }

  Bytes file_;
  std::string name_;
  ZipReader zip_;
  std::string prefix_;
  TorchCheckpointInfo out_;
};

void Parser::find_prefix() {
  const ZipEntry* pkl = nullptr;
  for (const ZipEntry& e : zip_.entries()) {
    const std::string& n = e.name;
    const bool top = n == "data.pkl";
    const bool nested = n.size() > 9 && n.ends_with("/data.pkl") &&
                        n.find('/') == n.size() - 9;
    if (!top && !nested) continue;
    if (pkl != nullptr)
      fail(str("archive holds two pickles ('", pkl->name, "' and '", n,
               "'); a torch.save file has one <prefix>/data.pkl"));
    pkl = &e;
  }
  if (pkl == nullptr) {
    std::string names;
    for (size_t k = 0; k < zip_.entries().size() && k < 5; ++k)
      names += str(k ? ", " : "", "'", zip_.entries()[k].name, "'");
    fail(str("a zip archive without '<prefix>/data.pkl', so not a torch.save checkpoint (",
             zip_.entries().size(), " entries", names.empty() ? "" : ": ", names,
             zip_.entries().size() > 5 ? ", ..." : "", ")"));
  }
  prefix_ = pkl->name.size() > 9 ? pkl->name.substr(0, pkl->name.size() - 9) : "";
  out_.archive_prefix = prefix_;
}

void Parser::check_byteorder() {
  const ZipEntry* e = zip_.find(entry_path("byteorder"));
  if (e == nullptr) return;  // torch before 1.10 did not write it; those files are little-endian
  Bytes b = zip_.read(*e);
  std::string order(reinterpret_cast<const char*>(b.data()), b.size());
  while (!order.empty() && (order.back() == '\n' || order.back() == ' ')) order.pop_back();
  if (order == "little") return;
  if (order == "big")
    fail("the checkpoint was saved on a big-endian machine (byteorder 'big'); waffle reads "
         "little-endian storages only: load it with torch on a little-endian machine and "
         "torch.save it again");
  fail(str("unknown byteorder '", order.substr(0, 16), "' in ", e->name));
}

Bytes Parser::storage_bytes(const StorageRef& s) {
  const std::string entry = entry_path("data/" + s.key);
  const ZipEntry* e = zip_.find(entry);
  if (e == nullptr) fail(str("storage '", s.key, "' is missing: no entry '", entry, "'"));
  Bytes b = zip_.read(*e);
  const uint64_t want = static_cast<uint64_t>(s.numel) * s.element_size;
  if (b.size() != want)
    fail(str("storage '", entry, "' has ", b.size(), " bytes but the pickle declares ", s.numel,
             " elements of ", s.storage_class, " (", want, " bytes): the file is truncated or "
             "corrupt"));
  return b;
}

TorchTensor Parser::make_tensor(const std::string& key, const TensorRef& t) {
  const StorageRef& s = *t.storage->storage;
  TorchTensor out;
  out.dtype = s.dtype;
  out.storage_class = s.storage_class;
  out.shape = t.size;
  out.strides = t.stride;
  out.offset = t.offset;
  out.storage_key = s.key;
  out.location = s.location;
  out.element_size = s.element_size;
  out.storage = storage_bytes(s);
  // Extent: the last element the view touches must lie inside the storage.
  int64_t numel = 1, last = t.offset;
  bool overflow = false;
  for (size_t d = 0; d < t.size.size(); ++d) {
    overflow |= __builtin_mul_overflow(numel, t.size[d], &numel);
    int64_t span = 0;
    if (t.size[d] > 0) {
      overflow |= __builtin_mul_overflow(t.size[d] - 1, t.stride[d], &span);
      overflow |= __builtin_add_overflow(last, span, &last);
    }
  }
  if (overflow) fail(str("tensor '", key, "' has a shape/stride whose extent overflows"));
  const std::string where = str("tensor '", key, "' (shape ", join_shape(t.size), ", stride ",
                                join_shape(t.stride), ", offset ", t.offset, ")");
  if (numel > 0 && last >= s.numel)
    fail(str(where, " reaches element ", last, " but its storage '", s.key, "' holds only ",
             s.numel, " elements: the storage is shorter than its tensor"));
  if (numel == 0 && t.offset > s.numel)
    fail(str(where, " starts past the end of its storage of ", s.numel, " elements"));
  if (numel > s.numel)
    fail(str(where, " has more elements than its storage (", s.numel,
             "): a broadcast view; save tensor.contiguous() instead"));
  return out;
}

void Parser::read_state_dict(const PyValue* sd) {
  const std::string what = out_.state_dict_key.empty() ? "the state dict"
                                                       : str("'", out_.state_dict_key, "'");
  if (sd->kind != PyKind::Dict) fail(str(what, " is a ", py_describe(sd), ", not a dict"));
  bool any_prefix = false;
  for (const auto& [k, v] : sd->dict) any_prefix |= k->kind == PyKind::Str && k->s.starts_with("module.");
  std::unordered_set<std::string> seen;
  uint64_t total = 0;
  const uint64_t budget = kMaterializeFileFactor * file_.size() + kMaterializeSlackBytes;
  for (const auto& [k, v] : sd->dict) {
    if (k->kind != PyKind::Str) fail(str(what, " has a key that is a ", py_describe(k), ", not a str"));
    if (v->kind != PyKind::Tensor)
      fail(str(what, " entry '", k->s, "' is a ", py_describe(v), ", not a tensor"));
    std::string key = k->s;
    if (any_prefix && key.starts_with("module.")) key = key.substr(7);
    if (!seen.insert(key).second)
      fail(str(what, " has the key '", key, "' both with and without the 'module.' prefix"));
    TorchTensor t = make_tensor(key, *v->tensor);
    total += t.nbytes();
    if (total > budget)
      fail(str(what, " would take more than ", budget, " bytes in memory from a file of ",
               file_.size(), " bytes (many tensors share one storage); refusing"));
    out_.tensors.emplace_back(std::move(key), std::move(t));
  }
  out_.stripped_module_prefix = any_prefix;
}

CheckpointEntry Parser::describe_entry(const std::string& key, const PyValue* v) {
  CheckpointEntry e;
  e.name = key;
  if (v->is_number()) {
    e.number = v->number();
    e.description = py_describe(v);
    if (v->kind == PyKind::Float) e.description = "float " + short_number(v->f);
    return e;
  }
  if (v->kind == PyKind::Tensor) {
    TorchTensor t = make_tensor(key, *v->tensor);
    e.description = str("tensor ", t.storage_class, " ", join_shape(t.shape));
    if (t.numel() == 1 && (t.dtype == DType::F32 || t.dtype == DType::F64)) {
      const uint8_t* p = t.storage.data() + t.offset * t.element_size;
      if (t.dtype == DType::F32) {
        float x;
        std::memcpy(&x, p, 4);
        e.number = x;
      } else {
        double x;
        std::memcpy(&x, p, 8);
        e.number = x;
      }
      e.description += " = " + short_number(*e.number);
    }
    return e;
  }
  if (v->kind != PyKind::Dict) {
    e.description = py_describe(v);
    return e;
  }
  const PyValue* state = v->get("state");
  const PyValue* groups = v->get("param_groups");
  if (state != nullptr && groups != nullptr && state->kind == PyKind::Dict && groups->kind == PyKind::List) {
    std::string d = str("optimizer state: ", groups->items.size(), " param group(s)");
    if (!groups->items.empty()) {
      const PyValue* g = groups->items[0];
      std::string hp;
      for (const char* name : {"lr", "weight_decay", "eps"}) {
        const PyValue* x = g->get(name);
        if (x != nullptr && x->is_number()) hp += str(hp.empty() ? "" : ", ", name, "=", short_number(x->number()));
      }
      if (!hp.empty()) d += " (" + hp + ")";
    }
    d += str(", state for ", state->dict.size(), " parameter(s)");
    e.description = d;
    return e;
  }
  if (v->get("last_epoch") != nullptr || v->get("base_lrs") != nullptr) {
    std::string d = "scheduler state";
    const PyValue* le = v->get("last_epoch");
    if (le != nullptr && le->is_number()) d += str(": last_epoch=", short_number(le->number()));
    const PyValue* lr = v->get("_last_lr");
    if (lr != nullptr && lr->kind == PyKind::List && !lr->items.empty() && lr->items[0]->is_number())
      d += str(", last lr=", short_number(lr->items[0]->number()));
    e.description = d;
    return e;
  }
  if (const PyValue* scale = v->get("scale"); scale != nullptr && scale->is_number()) {
    e.description = str("grad scaler state: scale=", short_number(scale->number()));
    return e;
  }
  e.description = v->dict.empty() ? "empty dict" : str("dict of ", v->dict.size(), " entries");
  return e;
}

TorchCheckpointInfo Parser::run() {
  find_prefix();
  check_byteorder();
  const ZipEntry* pkl = zip_.find(entry_path("data.pkl"));
  const Unpickled pickled = unpickle(zip_.read(*pkl), str(name_, ": ", pkl->name));
  const PyValue* root = pickled.root();
  if (root->kind != PyKind::Dict)
    fail(str("the checkpoint is a ", py_describe(root), ", not a dict (a state dict or the "
             "authors' {'net': ..., 'epoch': ...})"));

  const PyValue* sd = nullptr;
  for (const char* k : {"net", "state_dict", "model"}) {
    const PyValue* v = root->get(k);
    if (v != nullptr && v->kind == PyKind::Dict) {
      sd = v;
      out_.state_dict_key = k;
      break;
    }
  }
  if (sd == nullptr) {
    bool all_tensors = true;
    for (const auto& [k, v] : root->dict) all_tensors &= v->kind == PyKind::Tensor;
    if (!all_tensors) {
      std::string keys;
      for (size_t i = 0; i < root->dict.size() && i < 12; ++i) {
        const PyValue* k = root->dict[i].first;
        keys += str(i ? ", " : "", k->kind == PyKind::Str ? "'" + k->s + "'" : py_describe(k));
      }
      fail(str("no state dict found: the top-level keys are ", keys.empty() ? "(none)" : keys,
               "; expected the authors' checkpoint {'net': state_dict, 'epoch', ...} or a bare "
               "state dict of tensors"));
    }
    sd = root;
  }
  read_state_dict(sd);
  if (sd == root) return std::move(out_);

  for (const auto& [k, v] : root->dict) {
    if (v == sd) continue;
    const std::string key = k->kind == PyKind::Str ? k->s : py_describe(k);
    CheckpointEntry e = describe_entry(key, v);
    if (key == "epoch" && v->kind == PyKind::Int) out_.epoch = v->i;
    if (key == "best_miou" && e.number) out_.best_miou = e.number;
    out_.entries.push_back(std::move(e));
  }
  return std::move(out_);
}

}  // namespace

int64_t TorchTensor::numel() const {
  int64_t n = 1;
  for (int64_t s : shape) n *= s;
  return n;
}

bool TorchTensor::is_contiguous() const {
  int64_t expect = 1;
  for (size_t d = shape.size(); d-- > 0;) {
    if (shape[d] != 1 && strides[d] != expect) return false;
    expect *= shape[d];
  }
  return true;
}

void copy_contiguous(const TorchTensor& t, void* dst) {
  const size_t es = t.element_size;
  const uint8_t* src = t.storage.data() + static_cast<size_t>(t.offset) * es;
  uint8_t* out = static_cast<uint8_t*>(dst);
  const int64_t n = t.numel();
  if (n == 0) return;
  if (t.is_contiguous()) {
    std::memcpy(out, src, static_cast<size_t>(n) * es);
    return;
  }
  // Odometer over all dims but the last; the last dim is a strided row copy.
  const size_t nd = t.shape.size();
  const int64_t inner = t.shape[nd - 1], inner_stride = t.strides[nd - 1];
  std::vector<int64_t> idx(nd, 0);
  int64_t base = 0;  // element offset of the current row
  for (int64_t done = 0; done < n; done += inner) {
    for (int64_t j = 0; j < inner; ++j) {
      std::memcpy(out, src + static_cast<size_t>(base + j * inner_stride) * es, es);
      out += es;
    }
    for (size_t d = nd - 1; d-- > 0;) {
      base += t.strides[d];
      if (++idx[d] < t.shape[d]) break;
      base -= t.strides[d] * t.shape[d];
      idx[d] = 0;
    }
  }
}

bool is_legacy_torch_file(Bytes f) {
  // The legacy format is a sequence of pickles: PROTO 2, then torch's magic number
  // 0x1950a86a20f9469cfc6c as a LONG1. Any file that starts with a pickle PROTO opcode is
  // treated alike: a zip archive never starts that way.
  if (f.size() >= 2 && f[0] == 0x80 && f[1] >= 2 && f[1] <= 5) return true;
  // Torch 0.1-0.3 wrote a tar archive ("ustar" at offset 257).
  return f.size() >= 262 && std::memcmp(f.data() + 257, "ustar", 5) == 0;
}

TorchCheckpointInfo parse_torch_checkpoint(Bytes file, const std::string& name,
                                           const TorchReadOptions& options) {
  if (is_legacy_torch_file(file))
    throw Error(str(name, ": this is the legacy torch.save format (PyTorch < 1.6, or saved with "
                    "_use_new_zipfile_serialization=False) or a bare pickle, which waffle does not "
                    "read. Re-save it "
                    "in the zip format: in PyTorch >= 1.6 run torch.save(torch.load(\"", name,
                    "\", map_location=\"cpu\"), \"new.pth\")"));
  Parser p(file, name, options);
  return p.run();
}

}  // namespace waffle::io
