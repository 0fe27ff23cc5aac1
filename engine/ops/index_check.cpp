// DeferIndexChecks (engine/deferred_checks.h): a thread's queue of CUDA bad-index words.
#include "engine/ops/index_check.h"

#include <string>
#include <vector>

#include "engine/deferred_checks.h"

namespace waffle {
namespace {
thread_local DeferIndexChecks* t_scope = nullptr;
}

using Pending = DeferIndexChecks::Pending;

struct DeferIndexChecks::Pending {
  struct Entry {
    Tensor word, idx;  // kept alive until checked
    std::string op, what;
    int64_t limit;
  };
  std::vector<Entry> entries;
};

DeferIndexChecks::DeferIndexChecks() : pending_(std::make_unique<Pending>()), outer_(t_scope) { t_scope = this; }
DeferIndexChecks::~DeferIndexChecks() { t_scope = outer_; }

void DeferIndexChecks::check() {
  std::vector<Pending::Entry> entries = std::move(pending_->entries);
  pending_->entries.clear();
  for (const Pending::Entry& e : entries) {
    uint64_t pos = kernels::kNoBadIndex;
    kernels::cuda::memcpy_d2h(&pos, e.word.data_ptr(), sizeof pos, detail::stream());
    if (pos != kernels::kNoBadIndex)
      detail::throw_bad_index(e.op.c_str(), e.idx, static_cast<int64_t>(pos), e.limit, e.what.c_str());
  }
}

struct DeferIndexChecksAccess {
  static void add(DeferIndexChecks& s, Pending::Entry e) { s.pending_->entries.push_back(std::move(e)); }
};

namespace detail {
bool defer_index_check(const Tensor& word, const char* op, const Tensor& idx, int64_t limit, const char* what) {
  if (!t_scope) return false;
  DeferIndexChecksAccess::add(*t_scope, {word, idx, op, what, limit});
  return true;
}
}  // namespace detail

}  // namespace waffle
