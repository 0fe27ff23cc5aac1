// Internal to io/pickle*.cpp: the unpickling machine's state. pickle.cpp runs the opcodes;
// pickle_globals.cpp holds the allow-list and what REDUCE, BUILD and BINPERSID build.
#pragma once
#include <string>
#include <unordered_map>
#include <vector>

#include "io/pickle.h"

namespace waffle::io {

class PickleMachine {
 public:
  PickleMachine(Bytes data, const std::string& name, const PickleLimits& limits);
  Unpickled run();

 private:
  [[noreturn]] void fail(const std::string& what) const;
  PyValue* make(PyKind kind);
  PyValue* make_str(PyKind kind, const uint8_t* p, uint64_t n);
  PyValue* make_tuple(std::vector<PyValue*> items);
  const uint8_t* take(uint64_t n);
  uint64_t take_uint(int bytes);  // little-endian
  std::string take_line();
  size_t floor() const;  // stack index of the innermost MARK
  PyValue* pop();
  PyValue* top();
  std::vector<PyValue*> pop_mark();
  void push(PyValue* v);
  void memo_put(uint64_t index, PyValue* v);
  PyValue* memo_get(uint64_t index);
  void append(PyValue* list, const std::vector<PyValue*>& items);
  void set_item(PyValue* dict, PyValue* key, PyValue* value);
  void set_items(PyValue* dict, const std::vector<PyValue*>& items);

  // pickle_globals.cpp
  PyValue* resolve_global(const std::string& module, const std::string& name);
  PyValue* reduce(PyValue* callable, PyValue* args);
  void build(PyValue* obj, PyValue* state);
  PyValue* persistent_load(PyValue* pid);
  PyValue* rebuild_tensor(const std::vector<PyValue*>& a);
  PyValue* numpy_scalar(const std::vector<PyValue*>& a);

  Bytes data_;
  std::string name_;
  PickleLimits limits_;
  size_t pos_ = 0;
  size_t op_pos_ = 0;  // where the current opcode starts, for messages
  std::vector<PyValue*> stack_;
  std::vector<size_t> marks_;
  std::unordered_map<uint64_t, PyValue*> memo_;
  std::unordered_map<std::string, PyValue*> storages_by_key_;
  Unpickled out_;
};

}  // namespace waffle::io
