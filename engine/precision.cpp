// Per-thread matmul precision (see engine/precision.h).
#include "engine/precision.h"

namespace waffle {
namespace {
thread_local MatmulPrecision t_precision = MatmulPrecision::Strict;
}
MatmulPrecision matmul_precision() { return t_precision; }
void set_matmul_precision(MatmulPrecision p) { t_precision = p; }
}  // namespace waffle
