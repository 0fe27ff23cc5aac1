// Index range checks shared by the ops that read through an index (index_ops, fused_ops).
// CPU: a host scan. CUDA: the kernel records the first bad position in a device word
// (BadIndexWord), read back once per call.
#pragma once
#include "engine/ops/op_util.h"
#include "kernels/index.h"

namespace waffle::detail {

// "idx[1, 42] = -3 is outside [0, 100)": the flat position split as [b, rest].
[[noreturn]] inline void throw_bad_index(const char* op, const Tensor& idx, int64_t pos, int64_t limit,
                                  const char* what) {
  const int64_t per_batch = idx.numel() / std::max<int64_t>(1, idx.size(0));
  int32_t value = 0;
  const int32_t* p = idx.data<int32_t>() + pos;
  if (idx.is_cuda())
    kernels::cuda::memcpy_d2h(&value, p, sizeof value, stream());
  else
    value = *p;
  throw Error(str(op, ": idx[", pos / per_batch, ", ", pos % per_batch, "] = ", value, " is outside [0, ",
                  limit, ") (", what, "); idx is ", idx.describe(), ", fix the index or the ", what));
}

// Queues a check in the thread's DeferIndexChecks scope; false when none is open.
bool defer_index_check(const Tensor& word, const char* op, const Tensor& idx, int64_t limit, const char* what);

// The CUDA bad-index word: all ones until a kernel records a position. check() may be
// deferred (engine/deferred_checks.h) only where the op's output is plain values computed with
// a safe index in the bad one's place: never for an index that later kernels read themselves
// (a scatter plan's cells), which must be refused before they run.
struct BadIndexWord {
  Tensor word;
  BadIndexWord() : word(Tensor::empty({1}, DType::I64, Device::CUDA)) {
    kernels::cuda::memset_async(word.data_ptr(), 0xff, sizeof(uint64_t), stream());
  }
  uint64_t* ptr() const { return static_cast<uint64_t*>(word.data_ptr()); }
  void check(const char* op, const Tensor& idx, int64_t limit, const char* what, bool deferrable = false) const {
    if (deferrable && defer_index_check(word, op, idx, limit, what)) return;
    uint64_t pos = kernels::kNoBadIndex;
    kernels::cuda::memcpy_d2h(&pos, word.data_ptr(), sizeof pos, stream());
    if (pos != kernels::kNoBadIndex) throw_bad_index(op, idx, static_cast<int64_t>(pos), limit, what);
  }
};

inline void check_cpu_range(const char* op, const Tensor& idx, int64_t limit, const char* what) {
  const int64_t pos = kernels::cpu::index_first_out_of_range(idx.data<int32_t>(), idx.numel(), limit);
  if (pos >= 0) throw_bad_index(op, idx, pos, limit, what);
}

}  // namespace waffle::detail
