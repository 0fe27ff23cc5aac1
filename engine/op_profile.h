// Opt-in time per op ("where does the step go"): while enabled, every op's kernel dispatch, every
// backward node and every strided copy is timed, the device synchronized before and after so that
// a CUDA kernel's time lands on its own op. Only the outermost scope of a thread counts: the ops
// a backward node runs inside it are its time, not theirs. Disabled (the default) a scope costs
// one relaxed atomic load. Synchronizing slows the run a little: the shares are what to read.
#pragma once
#include <cstdint>
#include <string>
#include <vector>

#include "engine/dtype.h"

namespace waffle::op_profile {

void enable(bool on);
bool enabled();
void reset();

struct OpStat {
  std::string name;  // "conv1x1", "backward of conv1x1", "copy"
  int64_t calls = 0;
  double ms = 0;
};
// Every op seen since the last reset, the most time first.
std::vector<OpStat> snapshot();
// A table of the `top` largest: name, calls, total and mean ms, share of the timed total.
std::string report(size_t top = 30);

class Scope {
 public:
  // prefix and op must outlive the scope (string literals, a node's op name).
  Scope(const char* prefix, const char* op, Device device);
  ~Scope();
  Scope(const Scope&) = delete;
  Scope& operator=(const Scope&) = delete;

 private:
  const char* prefix_ = nullptr;
  const char* op_ = nullptr;
  Device device_ = Device::CPU;
  bool counted_ = false;  // this scope raised the thread's depth
  bool active_ = false;   // the outermost: it times
  double start_ms_ = 0;
};

}  // namespace waffle::op_profile
