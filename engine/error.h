// The one error type of waffle, and the checks that throw it.
// Library code never exits the process: every failure is a waffle::Error whose message names
// the op (or file), what was given and what was expected, so the caller can fix it.
#pragma once
#include <sstream>
#include <stdexcept>
#include <string>
#include <utility>

namespace waffle {

class Error : public std::runtime_error {
 public:
  explicit Error(const std::string& what) : std::runtime_error(what) {}
};

// Concatenate anything streamable into one string: str("got ", n, " points").
template <class... Args>
std::string str(Args&&... args) {
  std::ostringstream os;
  (os << ... << std::forward<Args>(args));
  return os.str();
}

[[noreturn]] void throw_no_cuda(const char* what);

}  // namespace waffle

// WAFFLE_CHECK(cond, "op: message parts", ...): throws waffle::Error when cond is false.
#define WAFFLE_CHECK(cond, ...)                          \
  do {                                                   \
    if (!(cond)) throw ::waffle::Error(::waffle::str(__VA_ARGS__)); \
  } while (0)

// Calls into kernels/cuda compile only when CUDA is built; otherwise they throw a clear error.
#ifdef WAFFLE_WITH_CUDA
#define WAFFLE_CUDA_ONLY(...) __VA_ARGS__
#else
#define WAFFLE_CUDA_ONLY(...) ::waffle::throw_no_cuda(__func__)
#endif
