// A safe unpickler for the pickles torch.save writes (protocol 2; protocols 3-5 opcodes that
// only build data are accepted too). It is a data parser, not an interpreter: no opcode can
// run code. GLOBAL/STACK_GLOBAL resolve only an allow-list of names (collections.OrderedDict,
// torch._utils._rebuild_tensor_v2 / _rebuild_parameter, the typed storage classes, torch.device,
// numpy scalars via numpy.core.multiarray.scalar + numpy.dtype + _codecs.encode), and REDUCE on
// an allowed name builds a data value (a dict, a TensorRef, a number) by our own code. Any other
// global, opcode or structure throws waffle::Error naming it, e.g. "global 'os.system' is not
// allowed".
// Memory and time are bounded: values live in one arena (cycles cannot leak or recurse), the
// machine is a loop over the input (no recursion), and value/memo counts are capped.
#pragma once
#include <cstdint>
#include <deque>
#include <memory>
#include <string>
#include <unordered_map>
#include <utility>
#include <vector>

#include "engine/dtype.h"
#include "io/mapped_file.h"

namespace waffle::io {

enum class PyKind : uint8_t {
  None, Bool, Int, Float, Str, Bytes, Tuple, List, Dict,
  Global,      // an allow-listed global (callable or storage class); s = "module.name"
  Storage,     // a persistent-id storage reference (BINPERSID)
  Tensor,      // the result of _rebuild_tensor_v2 / _rebuild_parameter
  Device,      // torch.device; s = "cuda:0"
  NumpyDtype,  // numpy.dtype; s = "f8", b = big-endian
};
const char* py_kind_name(PyKind k);

// The typed storage a tensor views: ('storage', torch.FloatStorage, key, location, numel).
struct StorageRef {
  std::string storage_class;  // "torch.FloatStorage"
  DType dtype = DType::F32;   // torch.BoolStorage reads as U8 (0/1)
  size_t element_size = 4;
  std::string key;       // the archive entry is "<prefix>/data/<key>"
  std::string location;  // "cpu", "cuda:0", ...
  int64_t numel = 0;
};

struct TensorRef {
  const struct PyValue* storage = nullptr;  // kind Storage
  int64_t offset = 0;                       // in elements
  std::vector<int64_t> size, stride;
  bool requires_grad = false;
  bool is_parameter = false;
};

struct PyValue {
  PyKind kind = PyKind::None;
  bool b = false;
  int64_t i = 0;   // Int; for Global, which allow-listed name it is (internal)
  double f = 0.0;  // Float
  std::string s;   // Str, Bytes, Global, Device, NumpyDtype
  std::vector<PyValue*> items;                       // Tuple, List
  std::vector<std::pair<PyValue*, PyValue*>> dict;   // Dict, insertion order
  const PyValue* attrs = nullptr;                    // Dict: state set by BUILD (e.g. _metadata)
  // Dict: key hash -> position in `dict`. Hashes of str/bytes keys are cached in the key value,
  // so re-inserting one long key (via the memo) costs O(1), not O(length).
  std::unique_ptr<std::unordered_multimap<uint64_t, size_t>> dict_index;
  mutable uint64_t key_hash = 0;
  mutable bool has_key_hash = false;
  std::unique_ptr<StorageRef> storage;
  std::unique_ptr<TensorRef> tensor;

  bool is_number() const { return kind == PyKind::Int || kind == PyKind::Float || kind == PyKind::Bool; }
  double number() const { return kind == PyKind::Float ? f : kind == PyKind::Bool ? b : double(i); }
  // Dict lookup of a str key; nullptr when absent or not a dict.
  const PyValue* get(const std::string& key) const;
};

struct PickleLimits {
  size_t max_values = size_t{1} << 21;  // ~2M objects: a state dict of 10k tensors needs ~200k
  size_t max_memo = size_t{1} << 21;
};

// The result of one unpickling; owns every value it made.
class Unpickled {
 public:
  const PyValue* root() const { return root_; }
  // Every distinct storage the pickle referenced, in first-use order.
  const std::vector<const PyValue*>& storages() const { return storages_; }

 private:
  friend class PickleMachine;
  std::deque<PyValue> arena_;
  const PyValue* root_ = nullptr;
  std::vector<const PyValue*> storages_;
};

// `name` ("ckpt.pth: archive/data.pkl") prefixes every error message.
Unpickled unpickle(Bytes data, const std::string& name, const PickleLimits& limits = {});

// A short human description of a value's type: "dict of 3", "tensor f32 [8, 5, 1]", "int 7".
std::string py_describe(const PyValue* v);

}  // namespace waffle::io
