// Numeric mode for matrix products on the GPU: strict fp32 (the default, and what parity tests
// use) or TF32 tensor cores. Per thread, so concurrent models can choose independently.
#pragma once

namespace waffle {

enum class MatmulPrecision { Strict, TF32 };
MatmulPrecision matmul_precision();
void set_matmul_precision(MatmulPrecision p);

class MatmulPrecisionGuard {
 public:
  explicit MatmulPrecisionGuard(MatmulPrecision p) : prev_(matmul_precision()) { set_matmul_precision(p); }
  ~MatmulPrecisionGuard() { set_matmul_precision(prev_); }
  MatmulPrecisionGuard(const MatmulPrecisionGuard&) = delete;
  MatmulPrecisionGuard& operator=(const MatmulPrecisionGuard&) = delete;

 private:
  MatmulPrecision prev_;
};

}  // namespace waffle
