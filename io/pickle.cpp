// The unpickling machine: one loop over the opcodes, a value stack with marks, and a memo.
// Allowed globals and what REDUCE/BUILD/BINPERSID make of them live in pickle_globals.cpp.
// Opcode reference: CPython Lib/pickletools.py (the opcode table with each argument's layout).
#include <cstdio>
#include <cstring>
#include <functional>
#include <string_view>

#include "engine/error.h"
#include "io/pickle_machine.h"

namespace waffle::io {
namespace {

// Names of opcodes we recognise but refuse, for the error message.
const char* refused_opcode_name(uint8_t op) {
  switch (op) {
    case 'i': return "INST";
    case 'o': return "OBJ";
    case 0x81: return "NEWOBJ";
    case 0x92: return "NEWOBJ_EX";
    case 0x82: case 0x83: case 0x84: return "EXT1/EXT2/EXT4";
    case 'P': return "PERSID";
    case 'I': return "INT";
    case 'L': return "LONG";
    case 'S': return "STRING";
    case 'V': return "UNICODE";
    case 'F': return "FLOAT";
    case 'g': return "GET";
    case 'p': return "PUT";
    case 0x8b: return "LONG4";
    case 0x8f: return "EMPTY_SET";
    case 0x90: return "ADDITEMS";
    case 0x91: return "FROZENSET";
    case 0x96: return "BYTEARRAY8";
    case 0x97: return "NEXT_BUFFER";
    case 0x98: return "READONLY_BUFFER";
    default: return nullptr;
  }
}

}  // namespace

const char* py_kind_name(PyKind k) {
  switch (k) {
    case PyKind::None: return "None";
    case PyKind::Bool: return "bool";
    case PyKind::Int: return "int";
    case PyKind::Float: return "float";
    case PyKind::Str: return "str";
    case PyKind::Bytes: return "bytes";
    case PyKind::Tuple: return "tuple";
    case PyKind::List: return "list";
    case PyKind::Dict: return "dict";
    case PyKind::Global: return "global";
    case PyKind::Storage: return "storage";
    case PyKind::Tensor: return "tensor";
    case PyKind::Device: return "torch.device";
    case PyKind::NumpyDtype: return "numpy.dtype";
  }
  return "?";
}

namespace {

// Python dict-key semantics for the key types a checkpoint uses: str, bytes, int, bool, None and
// float, where 1 == 1.0 == True. A key's identity is (tag, integer) or (tag, string).
enum KeyTag : uint64_t { kKeyStr = 1, kKeyBytes, kKeyInt, kKeyNone, kKeyFloat };

struct KeyId {
  uint64_t tag = 0;
  int64_t i = 0;
  const std::string* s = nullptr;
};

bool key_id(const PyValue* k, KeyId* out) {
  switch (k->kind) {
    case PyKind::Str: *out = {kKeyStr, 0, &k->s}; return true;
    case PyKind::Bytes: *out = {kKeyBytes, 0, &k->s}; return true;
    case PyKind::Int: *out = {kKeyInt, k->i, nullptr}; return true;
    case PyKind::Bool: *out = {kKeyInt, k->b ? 1 : 0, nullptr}; return true;
    case PyKind::None: *out = {kKeyNone, 0, nullptr}; return true;
    case PyKind::Float: {
      const double f = k->f;
      if (f == f && f >= -9.2e18 && f <= 9.2e18 && f == static_cast<double>(static_cast<int64_t>(f))) {
        *out = {kKeyInt, static_cast<int64_t>(f), nullptr};
      } else {
        int64_t bits;
        std::memcpy(&bits, &f, 8);
        *out = {kKeyFloat, bits, nullptr};
      }
      return true;
    }
    default: return false;
  }
}

uint64_t mix(uint64_t tag, uint64_t h) { return h ^ (tag * 0x9E3779B97F4A7C15ull); }

uint64_t text_hash(uint64_t tag, const std::string& s) {
  return mix(tag, std::hash<std::string_view>{}(std::string_view(s)));
}

uint64_t key_hash(const PyValue* k, const KeyId& id) {
  if (id.s == nullptr) return mix(id.tag, std::hash<int64_t>{}(id.i));
  if (!k->has_key_hash) {
    k->key_hash = text_hash(id.tag, *id.s);
    k->has_key_hash = true;
  }
  return k->key_hash;
}

bool key_equal(const KeyId& a, const KeyId& b) {
  if (a.tag != b.tag) return false;
  if (a.s == nullptr) return a.i == b.i;
  return a.s == b.s || *a.s == *b.s;
}

}  // namespace

const PyValue* PyValue::get(const std::string& key) const {
  if (kind != PyKind::Dict || !dict_index) return nullptr;
  auto [lo, hi] = dict_index->equal_range(text_hash(kKeyStr, key));
  for (auto it = lo; it != hi; ++it) {
    const PyValue* k = dict[it->second].first;
    if (k->kind == PyKind::Str && k->s == key) return dict[it->second].second;
  }
  return nullptr;
}

PickleMachine::PickleMachine(Bytes data, const std::string& name, const PickleLimits& limits)
    : data_(data), name_(name), limits_(limits) {}

void PickleMachine::fail(const std::string& what) const {
  throw Error(str(name_, ": pickle: ", what, " (at byte ", op_pos_, ")"));
}

PyValue* PickleMachine::make(PyKind kind) {
  if (out_.arena_.size() >= limits_.max_values)
    fail(str("more than ", limits_.max_values, " objects; refusing to build an unbounded pickle"));
  PyValue& v = out_.arena_.emplace_back();
  v.kind = kind;
  return &v;
}

const uint8_t* PickleMachine::take(uint64_t n) {
  if (n > data_.size() - pos_)
    fail(str("an argument of ", n, " bytes runs past the end of the data (", data_.size() - pos_,
             " left): the pickle is truncated"));
  const uint8_t* p = data_.data() + pos_;
  pos_ += n;
  return p;
}

uint64_t PickleMachine::take_uint(int bytes) {
  const uint8_t* p = take(bytes);
  uint64_t v = 0;
  for (int k = bytes - 1; k >= 0; --k) v = (v << 8) | p[k];
  return v;
}

std::string PickleMachine::take_line() {
  const size_t left = data_.size() - pos_;
  const uint8_t* p = data_.data() + pos_;
  const void* nl = std::memchr(p, '\n', left < 512 ? left : 512);
  if (nl == nullptr) fail("GLOBAL: no end of line within 512 bytes (truncated or hostile)");
  size_t n = static_cast<const uint8_t*>(nl) - p;
  pos_ += n + 1;
  return std::string(reinterpret_cast<const char*>(p), n);
}

size_t PickleMachine::floor() const { return marks_.empty() ? 0 : marks_.back(); }

PyValue* PickleMachine::pop() {
  if (stack_.size() <= floor()) fail("stack underflow (an opcode needs a value that is not there)");
  PyValue* v = stack_.back();
  stack_.pop_back();
  return v;
}

PyValue* PickleMachine::top() {
  if (stack_.size() <= floor()) fail("stack underflow (an opcode needs a value that is not there)");
  return stack_.back();
}

std::vector<PyValue*> PickleMachine::pop_mark() {
  if (marks_.empty()) fail("an opcode needs a MARK but none is set");
  const size_t m = marks_.back();
  marks_.pop_back();
  std::vector<PyValue*> items(stack_.begin() + static_cast<std::ptrdiff_t>(m), stack_.end());
  stack_.resize(m);
  return items;
}

void PickleMachine::push(PyValue* v) { stack_.push_back(v); }

PyValue* PickleMachine::make_str(PyKind kind, const uint8_t* p, uint64_t n) {
  PyValue* v = make(kind);
  v->s.assign(reinterpret_cast<const char*>(p), n);
  return v;
}

void PickleMachine::memo_put(uint64_t index, PyValue* v) {
  auto it = memo_.find(index);
  if (it != memo_.end()) {
    it->second = v;
    return;
  }
  if (memo_.size() >= limits_.max_memo) fail(str("more than ", limits_.max_memo, " memo entries"));
  memo_.emplace(index, v);
}

PyValue* PickleMachine::memo_get(uint64_t index) {
  auto it = memo_.find(index);
  if (it == memo_.end()) fail(str("memo entry ", index, " is read before it is written"));
  return it->second;
}

void PickleMachine::append(PyValue* list, const std::vector<PyValue*>& items) {
  if (list->kind != PyKind::List)
    fail(str("APPEND/APPENDS to a ", py_kind_name(list->kind), ", not a list"));
  list->items.insert(list->items.end(), items.begin(), items.end());
}

// A repeated key overwrites the value and keeps the first position, as in Python.
void PickleMachine::set_item(PyValue* d, PyValue* key, PyValue* value) {
  if (d->kind != PyKind::Dict) fail(str("SETITEM(S) on a ", py_kind_name(d->kind), ", not a dict"));
  KeyId id;
  if (!key_id(key, &id)) fail(str("a dict key of type ", py_kind_name(key->kind), " is not supported"));
  const uint64_t h = key_hash(key, id);
  if (!d->dict_index) d->dict_index = std::make_unique<std::unordered_multimap<uint64_t, size_t>>();
  auto [lo, hi] = d->dict_index->equal_range(h);
  for (auto it = lo; it != hi; ++it) {
    KeyId other;
    key_id(d->dict[it->second].first, &other);
    if (key_equal(id, other)) {
      d->dict[it->second].second = value;
      return;
    }
  }
  d->dict_index->emplace(h, d->dict.size());
  d->dict.emplace_back(key, value);
}

void PickleMachine::set_items(PyValue* d, const std::vector<PyValue*>& items) {
  if (items.size() % 2 != 0) fail("SETITEMS/DICT with an odd number of values after MARK");
  for (size_t k = 0; k < items.size(); k += 2) set_item(d, items[k], items[k + 1]);
}

PyValue* PickleMachine::make_tuple(std::vector<PyValue*> items) {
  PyValue* t = make(PyKind::Tuple);
  t->items = std::move(items);
  return t;
}

Unpickled PickleMachine::run() {
  while (true) {
    op_pos_ = pos_;
    if (pos_ >= data_.size()) fail("the data ends before STOP: the pickle is truncated");
    const uint8_t op = data_[pos_++];
    switch (op) {
      case 0x80: {  // PROTO
        const uint64_t proto = take_uint(1);
        if (proto < 2 || proto > 5) fail(str("pickle protocol ", proto, " is not supported (2..5)"));
        break;
      }
      case 0x95: take_uint(8); break;  // FRAME: a length hint only; data follows inline
      case '.': {  // STOP
        out_.root_ = pop();
        return std::move(out_);
      }
      case 'N': push(make(PyKind::None)); break;
      case 0x88: case 0x89: {  // NEWTRUE, NEWFALSE
        PyValue* v = make(PyKind::Bool);
        v->b = op == 0x88;
        push(v);
        break;
      }
      case 'J': {  // BININT: signed 32-bit
        PyValue* v = make(PyKind::Int);
        v->i = static_cast<int32_t>(static_cast<uint32_t>(take_uint(4)));
        push(v);
        break;
      }
      case 'K': case 'M': {  // BININT1, BININT2: unsigned
        PyValue* v = make(PyKind::Int);
        v->i = static_cast<int64_t>(take_uint(op == 'K' ? 1 : 2));
        push(v);
        break;
      }
      case 0x8a: {  // LONG1: n bytes of little-endian two's complement
        const uint64_t n = take_uint(1);
        if (n > 8) fail(str("LONG1 integer of ", n, " bytes does not fit in 64 bits"));
        const uint8_t* p = take(n);
        uint64_t u = 0;
        for (uint64_t k = n; k-- > 0;) u = (u << 8) | p[k];
        if (n > 0 && n < 8 && (p[n - 1] & 0x80)) u |= ~uint64_t{0} << (8 * n);  // sign-extend
        PyValue* v = make(PyKind::Int);
        v->i = static_cast<int64_t>(u);
        push(v);
        break;
      }
      case 'G': {  // BINFLOAT: big-endian IEEE double
        const uint8_t* p = take(8);
        uint64_t bits = 0;
        for (int k = 0; k < 8; ++k) bits = (bits << 8) | p[k];
        PyValue* v = make(PyKind::Float);
        std::memcpy(&v->f, &bits, 8);
        push(v);
        break;
      }
      case 'X': { const uint64_t n = take_uint(4); push(make_str(PyKind::Str, take(n), n)); break; }
      case 0x8c: { const uint64_t n = take_uint(1); push(make_str(PyKind::Str, take(n), n)); break; }
      case 0x8d: { const uint64_t n = take_uint(8); push(make_str(PyKind::Str, take(n), n)); break; }
      case 'T': {  // BINSTRING: signed 32-bit length; Python 3 decodes it to str
        const int64_t n = static_cast<int32_t>(static_cast<uint32_t>(take_uint(4)));
        if (n < 0) fail("BINSTRING with a negative length");
        push(make_str(PyKind::Str, take(n), n));
        break;
      }
      case 'U': { const uint64_t n = take_uint(1); push(make_str(PyKind::Str, take(n), n)); break; }
      case 'B': { const uint64_t n = take_uint(4); push(make_str(PyKind::Bytes, take(n), n)); break; }
      case 'C': { const uint64_t n = take_uint(1); push(make_str(PyKind::Bytes, take(n), n)); break; }
      case 0x8e: { const uint64_t n = take_uint(8); push(make_str(PyKind::Bytes, take(n), n)); break; }
      case '}': push(make(PyKind::Dict)); break;
      case ']': push(make(PyKind::List)); break;
      case ')': push(make(PyKind::Tuple)); break;
      case '(':  // MARK
        if (marks_.size() >= limits_.max_values) fail("too many MARKs");
        marks_.push_back(stack_.size());
        break;
      case 't': push(make_tuple(pop_mark())); break;
      case 0x85: case 0x86: case 0x87: {  // TUPLE1..3
        const size_t n = op - 0x84;
        std::vector<PyValue*> items(n);
        for (size_t k = n; k-- > 0;) items[k] = pop();
        push(make_tuple(std::move(items)));
        break;
      }
      case 'l': { PyValue* l = make(PyKind::List); l->items = pop_mark(); push(l); break; }
      case 'a': { PyValue* v = pop(); append(top(), {v}); break; }
      case 'e': { std::vector<PyValue*> items = pop_mark(); append(top(), items); break; }
      case 'd': { std::vector<PyValue*> items = pop_mark(); PyValue* d = make(PyKind::Dict); set_items(d, items); push(d); break; }
      case 's': { PyValue* v = pop(); PyValue* k = pop(); set_item(top(), k, v); break; }
      case 'u': { std::vector<PyValue*> items = pop_mark(); set_items(top(), items); break; }
      case 'q': memo_put(take_uint(1), top()); break;  // BINPUT
      case 'r': memo_put(take_uint(4), top()); break;  // LONG_BINPUT
      case 0x94: memo_put(memo_.size(), top()); break;  // MEMOIZE
      case 'h': push(memo_get(take_uint(1))); break;  // BINGET
      case 'j': push(memo_get(take_uint(4))); break;  // LONG_BINGET
      case '0': pop(); break;  // POP
      case '1': pop_mark(); break;  // POP_MARK
      case '2': push(top()); break;  // DUP
      case 'c': {  // GLOBAL "module\nname\n"
        std::string module = take_line();
        std::string qualname = take_line();
        push(resolve_global(module, qualname));
        break;
      }
      case 0x93: {  // STACK_GLOBAL
        PyValue* qualname = pop();
        PyValue* module = pop();
        if (module->kind != PyKind::Str || qualname->kind != PyKind::Str)
          fail("STACK_GLOBAL needs two strings");
        push(resolve_global(module->s, qualname->s));
        break;
      }
      case 'R': {  // REDUCE
        PyValue* args = pop();
        PyValue* callable = pop();
        push(reduce(callable, args));
        break;
      }
      case 'b': {  // BUILD
        PyValue* state = pop();
        build(top(), state);
        break;
      }
      case 'Q': push(persistent_load(pop())); break;  // BINPERSID
      default: {
        const char* name = refused_opcode_name(op);
        char hex[8];
        std::snprintf(hex, sizeof hex, "0x%02x", op);
        if (name != nullptr)
          fail(str("opcode ", name, " (", hex, ") is not allowed in a checkpoint"));
        fail(str("unknown opcode ", hex));
      }
    }
  }
}

Unpickled unpickle(Bytes data, const std::string& name, const PickleLimits& limits) {
  PickleMachine m(data, name, limits);
  return m.run();
}

}  // namespace waffle::io

namespace waffle::io {

std::string py_describe(const PyValue* v) {
  switch (v->kind) {
    case PyKind::None: return "None";
    case PyKind::Bool: return v->b ? "True" : "False";
    case PyKind::Int: return str("int ", v->i);
    case PyKind::Float: return str("float ", v->f);
    case PyKind::Str: return v->s.size() <= 40 ? str("str '", v->s, "'") : str("str of ", v->s.size(), " bytes");
    case PyKind::Bytes: return str("bytes of length ", v->s.size());
    case PyKind::Tuple: return str("tuple of ", v->items.size());
    case PyKind::List: return str("list of ", v->items.size());
    case PyKind::Dict: return str("dict of ", v->dict.size());
    case PyKind::Global: return str("global ", v->s);
    case PyKind::Storage: return str("storage ", v->storage->storage_class, "[", v->storage->numel, "]");
    case PyKind::Tensor: {
      std::string s = str("tensor ", v->tensor->storage->storage->storage_class, " [");
      for (size_t d = 0; d < v->tensor->size.size(); ++d) s += str(d ? ", " : "", v->tensor->size[d]);
      return s + "]";
    }
    case PyKind::Device: return str("device ", v->s);
    case PyKind::NumpyDtype: return str("numpy.dtype ", v->s);
  }
  return "?";
}

}  // namespace waffle::io
