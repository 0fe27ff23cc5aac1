// Deferred index-range checks on CUDA. An op that reads through an index has its kernel flag
// the first bad position in a device word and reads that word back, which waits for every op
// queued before it: the host cannot run ahead of the GPU. Inside a DeferIndexChecks scope (this
// thread) the ops whose output is only values (edge_conv_max, gather: their kernels read a safe
// index in a bad one's place and flag it) queue their word instead, and check() reads them all
// once the results are wanted, throwing the first op's error: a bad input costs only the time
// of the ops after it. Scatter plans still check at once (later kernels read their cells
// directly); CPU checks are immediate.
#pragma once
#include <memory>

namespace waffle {

class DeferIndexChecks {
 public:
  DeferIndexChecks();
  ~DeferIndexChecks();  // drops checks never run (an exception is on its way): never throws
  DeferIndexChecks(const DeferIndexChecks&) = delete;
  DeferIndexChecks& operator=(const DeferIndexChecks&) = delete;
  // Runs the queued checks in order (one wait for the GPU) and throws the first failure's error.
  void check();
  struct Pending;

 private:
  friend struct DeferIndexChecksAccess;
  std::unique_ptr<Pending> pending_;
  DeferIndexChecks* outer_;
};

}  // namespace waffle
