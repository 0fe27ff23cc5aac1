// Stream-ordered device scratch for a kernel file's host code: allocated on the stream, freed
// in stream order when the scope ends (also when a launch check throws; a failing free then is
// dropped, so the first error is the one reported).
#pragma once
#include <cstddef>

#include "kernels/device.h"

namespace waffle::kernels::cuda {

struct Scratch {
  void* p = nullptr;
  Stream st;
  Scratch(size_t bytes, Stream s) : p(bytes ? malloc_async(bytes, s) : nullptr), st(s) {}  // 0 bytes: none
  ~Scratch() {
    if (!p) return;
    try {
      free_async(p, st);
    } catch (...) {
    }
  }
  Scratch(const Scratch&) = delete;
  Scratch& operator=(const Scratch&) = delete;
  template <class T> T* as() const { return static_cast<T*>(p); }
};

}  // namespace waffle::kernels::cuda
