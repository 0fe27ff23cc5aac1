// The allow-list of the unpickler, and what REDUCE, BUILD and BINPERSID make of allowed names.
// Every result is plain data built here (a dict, a TensorRef, a number); nothing the file names
// is ever called. Anything outside the list is refused with an error that names it.
#include <cmath>
#include <cstring>

#include "engine/error.h"
#include "io/pickle_machine.h"

namespace waffle::io {
namespace {

enum GlobalId : int64_t {
  kOrderedDict,
  kRebuildTensorV2,
  kRebuildParameter,
  kRebuildParameterWithState,
  kStorageClass,
  kDevice,
  kNumpyScalar,
  kNumpyDtype,
  kCodecsEncode,
};

struct StorageClass {
  const char* name;
  DType dtype;
  size_t element_size;
};
constexpr StorageClass kStorageClasses[] = {
    {"FloatStorage", DType::F32, 4}, {"DoubleStorage", DType::F64, 8},
    {"HalfStorage", DType::F16, 2},  {"BFloat16Storage", DType::BF16, 2},
    {"LongStorage", DType::I64, 8},  {"IntStorage", DType::I32, 4},
    {"ByteStorage", DType::U8, 1},   {"BoolStorage", DType::U8, 1},
};

const StorageClass* find_storage_class(const std::string& qualname) {  // "torch.FloatStorage"
  for (const StorageClass& c : kStorageClasses)
    if (qualname == str("torch.", c.name)) return &c;
  return nullptr;
}

constexpr int kMaxDims = 64;  // torch's own limit

float half_to_float(uint16_t h) {
  const int exp = (h >> 10) & 0x1F, mant = h & 0x3FF;
  const float sign = (h & 0x8000) ? -1.0f : 1.0f;
  if (exp == 0) return sign * std::ldexp(static_cast<float>(mant), -24);
  if (exp == 31) return mant ? NAN : sign * INFINITY;
  return sign * std::ldexp(static_cast<float>(mant | 0x400), exp - 25);
}

}  // namespace

PyValue* PickleMachine::resolve_global(const std::string& module, const std::string& name) {
  const std::string full = module + "." + name;
  int64_t id = -1;
  if (full == "collections.OrderedDict") id = kOrderedDict;
  else if (full == "torch._utils._rebuild_tensor_v2") id = kRebuildTensorV2;
  else if (full == "torch._utils._rebuild_parameter") id = kRebuildParameter;
  else if (full == "torch._utils._rebuild_parameter_with_state") id = kRebuildParameterWithState;
  else if (full == "torch.device") id = kDevice;
  else if (full == "numpy.core.multiarray.scalar" || full == "numpy._core.multiarray.scalar") id = kNumpyScalar;
  else if (full == "numpy.dtype") id = kNumpyDtype;
  else if (full == "_codecs.encode") id = kCodecsEncode;
  else if (find_storage_class(full) != nullptr) id = kStorageClass;
  if (id < 0) {
    if (module == "torch" && name.size() > 7 && name.ends_with("Storage"))
      fail(str("storage type '", full, "' has no waffle dtype (supported: float32, float64, "
               "float16, bfloat16, int64, int32, uint8, bool); convert the tensor before saving"));
    fail(str("global '", full, "' is not allowed: a checkpoint may reference only what a state "
             "dict needs (collections.OrderedDict, torch._utils._rebuild_tensor_v2, "
             "torch._utils._rebuild_parameter, torch.<Type>Storage, torch.device, numpy "
             "scalars); nothing in the file is ever run"));
  }
  PyValue* v = make(PyKind::Global);
  v->s = full;
  v->i = id;
  return v;
}

PyValue* PickleMachine::reduce(PyValue* callable, PyValue* args) {
  if (callable->kind != PyKind::Global)
    fail(str("REDUCE calls a ", py_kind_name(callable->kind), ", not an allowed global"));
  if (args->kind != PyKind::Tuple)
    fail(str("REDUCE of ", callable->s, " with ", py_kind_name(args->kind), " arguments, not a tuple"));
  const std::vector<PyValue*>& a = args->items;
  auto bad_args = [&]() { fail(str("unexpected arguments to ", callable->s, " (", a.size(), " given)")); };
  switch (callable->i) {
    case kOrderedDict:
      if (!a.empty()) bad_args();  // torch pickles OrderedDict() then SETITEMS
      return make(PyKind::Dict);
    case kRebuildTensorV2: return rebuild_tensor(a);
    case kRebuildParameter:
    case kRebuildParameterWithState: {
      const size_t n = callable->i == kRebuildParameter ? 3 : 4;
      if (a.size() != n || a[0]->kind != PyKind::Tensor || a[1]->kind != PyKind::Bool) bad_args();
      PyValue* t = make(PyKind::Tensor);
      t->tensor = std::make_unique<TensorRef>(*a[0]->tensor);
      t->tensor->requires_grad = a[1]->b;
      t->tensor->is_parameter = true;
      return t;
    }
    case kDevice: {
      if (a.empty() || a.size() > 2 || a[0]->kind != PyKind::Str) bad_args();
      PyValue* d = make(PyKind::Device);
      d->s = a[0]->s;
      if (a.size() == 2) {
        if (a[1]->kind == PyKind::Int) {
          d->s.push_back(':');
          d->s.append(std::to_string(a[1]->i));
        } else if (a[1]->kind != PyKind::None) {
          bad_args();
        }
      }
      return d;
    }
    case kNumpyDtype: {
      if (a.empty() || a[0]->kind != PyKind::Str) bad_args();
      PyValue* d = make(PyKind::NumpyDtype);
      d->s = a[0]->s;
      return d;
    }
    case kNumpyScalar: return numpy_scalar(a);
    case kCodecsEncode: {
      // Protocol 2 writes bytes b as _codecs.encode(b.decode('latin1'), 'latin1').
      if (a.size() != 2 || a[0]->kind != PyKind::Str || a[1]->kind != PyKind::Str) bad_args();
      if (a[1]->s != "latin1" && a[1]->s != "latin-1")
        fail(str("_codecs.encode with encoding '", a[1]->s, "' (only latin1 is used by pickle)"));
      PyValue* b = make(PyKind::Bytes);
      const std::string& u = a[0]->s;  // UTF-8; every code point must be < 256
      for (size_t k = 0; k < u.size(); ++k) {
        const uint8_t c = static_cast<uint8_t>(u[k]);
        if (c < 0x80) {
          b->s.push_back(static_cast<char>(c));
        } else if ((c & 0xE0) == 0xC0 && c <= 0xC3 && k + 1 < u.size() &&
                   (static_cast<uint8_t>(u[k + 1]) & 0xC0) == 0x80) {
          b->s.push_back(static_cast<char>(((c & 0x1F) << 6) | (static_cast<uint8_t>(u[k + 1]) & 0x3F)));
          ++k;
        } else {
          fail("_codecs.encode: the string is not latin1-encodable UTF-8");
        }
      }
      return b;
    }
    default:
      fail(str("'", callable->s, "' cannot be called (it is only valid as a storage type)"));
  }
}

// _rebuild_tensor_v2(storage, storage_offset, size, stride, requires_grad, backward_hooks[,
// metadata]). Only the structure is checked here; extents against the storage are checked by
// the checkpoint reader, which knows the storage's bytes.
PyValue* PickleMachine::rebuild_tensor(const std::vector<PyValue*>& a) {
  if (a.size() != 6 && a.size() != 7)
    fail(str("torch._utils._rebuild_tensor_v2 takes 6 or 7 arguments, got ", a.size()));
  if (a[0]->kind != PyKind::Storage)
    fail(str("_rebuild_tensor_v2: argument 1 is a ", py_kind_name(a[0]->kind), ", not a storage"));
  if (a[1]->kind != PyKind::Int || a[1]->i < 0)
    fail("_rebuild_tensor_v2: the storage offset is not a non-negative int");
  if (a[2]->kind != PyKind::Tuple || a[3]->kind != PyKind::Tuple ||
      a[2]->items.size() != a[3]->items.size())
    fail("_rebuild_tensor_v2: size and stride must be tuples of the same length");
  if (a[2]->items.size() > kMaxDims) fail(str("_rebuild_tensor_v2: more than ", kMaxDims, " dims"));
  if (a[4]->kind != PyKind::Bool) fail("_rebuild_tensor_v2: requires_grad is not a bool");
  if (a[5]->kind != PyKind::Dict && a[5]->kind != PyKind::None)
    fail("_rebuild_tensor_v2: backward_hooks is not a dict");
  if (a.size() == 7 && a[6]->kind != PyKind::Dict && a[6]->kind != PyKind::None)
    fail("_rebuild_tensor_v2: metadata is not a dict");
  auto t = std::make_unique<TensorRef>();
  t->storage = a[0];
  t->offset = a[1]->i;
  for (size_t d = 0; d < a[2]->items.size(); ++d) {
    const PyValue* sz = a[2]->items[d];
    const PyValue* st = a[3]->items[d];
    if (sz->kind != PyKind::Int || sz->i < 0 || st->kind != PyKind::Int || st->i < 0)
      fail(str("_rebuild_tensor_v2: size/stride of dim ", d, " is not a non-negative int"));
    t->size.push_back(sz->i);
    t->stride.push_back(st->i);
  }
  t->requires_grad = a[4]->b;
  PyValue* v = make(PyKind::Tensor);
  v->tensor = std::move(t);
  return v;
}

// numpy.core.multiarray.scalar(dtype, raw bytes): a numpy number such as best_miou.
PyValue* PickleMachine::numpy_scalar(const std::vector<PyValue*>& a) {
  if (a.size() != 2 || a[0]->kind != PyKind::NumpyDtype || a[1]->kind != PyKind::Bytes)
    fail("numpy scalar: expected (numpy.dtype, bytes)");
  const std::string& code = a[0]->s;
  const std::string& raw = a[1]->s;
  if (code.size() != 2 || std::strchr("fiub", code[0]) == nullptr || code[1] < '1' || code[1] > '8')
    fail(str("numpy scalar of dtype '", code, "' is not supported (only numbers)"));
  const size_t n = static_cast<size_t>(code[1] - '0');
  if (raw.size() != n || (n & (n - 1)) != 0)
    fail(str("numpy scalar of dtype '", code, "' with ", raw.size(), " bytes"));
  uint64_t u = 0;  // assemble as little-endian unless the dtype said '>'
  for (size_t k = 0; k < n; ++k) {
    const size_t src = a[0]->b ? k : n - 1 - k;
    u = (u << 8) | static_cast<uint8_t>(raw[src]);
  }
  PyValue* v = nullptr;
  switch (code[0]) {
    case 'b':
      v = make(PyKind::Bool);
      v->b = u != 0;
      break;
    case 'u':
      v = make(PyKind::Int);
      v->i = static_cast<int64_t>(u);  // values above 2^63 wrap; no checkpoint stores them
      break;
    case 'i':
      v = make(PyKind::Int);
      if (n < 8 && (u >> (8 * n - 1)) & 1) u |= ~uint64_t{0} << (8 * n);
      v->i = static_cast<int64_t>(u);
      break;
    default: {
      v = make(PyKind::Float);
      if (n == 8) {
        std::memcpy(&v->f, &u, 8);
      } else if (n == 4) {
        const uint32_t w = static_cast<uint32_t>(u);
        float x;
        std::memcpy(&x, &w, 4);
        v->f = x;
      } else if (n == 2) {
        v->f = half_to_float(static_cast<uint16_t>(u));
      } else {
        fail(str("numpy scalar of dtype '", code, "' is not supported"));
      }
    }
  }
  return v;
}

void PickleMachine::build(PyValue* obj, PyValue* state) {
  if (obj->kind == PyKind::Dict) {  // OrderedDict instance attributes, e.g. _metadata
    if (state->kind == PyKind::Tuple && !state->items.empty()) state = state->items[0];
    if (state->kind != PyKind::Dict && state->kind != PyKind::None)
      fail(str("BUILD of a dict with a ", py_kind_name(state->kind), " state"));
    obj->attrs = state;
    return;
  }
  if (obj->kind == PyKind::NumpyDtype) {  // (version, byteorder, ...)
    if (state->kind != PyKind::Tuple || state->items.size() < 2 || state->items[1]->kind != PyKind::Str)
      fail("BUILD of a numpy.dtype with an unexpected state");
    obj->b = state->items[1]->s == ">";
    return;
  }
  fail(str("BUILD on a ", py_kind_name(obj->kind), " is not supported"));
}

// ('storage', torch.<Type>Storage, key, location, numel): the storage lives in the archive at
// "<prefix>/data/<key>". A key seen before returns the same storage (shared storages).
PyValue* PickleMachine::persistent_load(PyValue* pid) {
  const std::vector<PyValue*>& a = pid->items;
  if (pid->kind != PyKind::Tuple || a.size() != 5 || a[0]->kind != PyKind::Str || a[0]->s != "storage")
    fail("persistent id is not ('storage', type, key, location, numel)");
  if (a[1]->kind != PyKind::Global || a[1]->i != kStorageClass)
    fail(str("persistent id names a ", py_kind_name(a[1]->kind), ", not a storage type"));
  if (a[2]->kind != PyKind::Str || a[3]->kind != PyKind::Str || a[4]->kind != PyKind::Int || a[4]->i < 0)
    fail("persistent id: key and location must be strings and numel a non-negative int");
  const StorageClass* cls = find_storage_class(a[1]->s);
  if (a[4]->i > (int64_t{1} << 62) / static_cast<int64_t>(cls->element_size))
    fail(str("storage '", a[2]->s, "' claims ", a[4]->i, " elements"));
  auto it = storages_by_key_.find(a[2]->s);
  if (it != storages_by_key_.end()) {
    const StorageRef& s = *it->second->storage;
    if (s.storage_class != a[1]->s || s.numel != a[4]->i)
      fail(str("storage '", a[2]->s, "' is referenced as both ", s.storage_class, "[", s.numel,
               "] and ", a[1]->s, "[", a[4]->i, "]"));
    return it->second;
  }
  PyValue* v = make(PyKind::Storage);
  v->storage = std::make_unique<StorageRef>();
  StorageRef& s = *v->storage;
  s.storage_class = a[1]->s;
  s.dtype = cls->dtype;
  s.element_size = cls->element_size;
  s.key = a[2]->s;
  s.location = a[3]->s;
  s.numel = a[4]->i;
  storages_by_key_.emplace(s.key, v);
  out_.storages_.push_back(v);
  return v;
}

}  // namespace waffle::io
