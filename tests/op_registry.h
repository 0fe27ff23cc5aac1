// The op test registry: every op's cases in one list, which drives the float64
// finite-difference gradient check, the CUDA-vs-CPU check (forward and every input gradient
// under a random upstream gradient), the CUDA determinism check and the coverage check.
// Cases live in tests/cases/<family>_cases.cpp and register with a static RegisterCases.
#pragma once
#include <functional>
#include <string>
#include <vector>

#include "engine/ops.h"
#include "engine/tensor.h"

namespace waffle::test {

struct InputSpec {
  enum Kind {
    Normal,     // N(0, 1)
    Uniform01,  // U(0.02, 0.98): probabilities
    Positive,   // U(0.5, 2): variances, scales
    Index,      // int32 in [0, range)
    Labels,     // int32 in [0, range), a fraction `ignore_frac` set to 255
  };
  Kind kind = Normal;
  Shape shape;
  bool grad = true;  // differentiated (floating kinds only)
  int64_t range = 0;
  double ignore_frac = 0.0;
};

inline InputSpec normal(Shape s, bool grad = true) { return {InputSpec::Normal, std::move(s), grad}; }
inline InputSpec uniform01(Shape s, bool grad = true) { return {InputSpec::Uniform01, std::move(s), grad}; }
inline InputSpec positive(Shape s, bool grad = true) { return {InputSpec::Positive, std::move(s), grad}; }
inline InputSpec index(Shape s, int64_t range) { return {InputSpec::Index, std::move(s), false, range}; }
inline InputSpec labels(Shape s, int64_t classes, double ignore_frac = 0.1) {
  return {InputSpec::Labels, std::move(s), false, classes, ignore_frac};
}

struct OpCase {
  std::string op;    // a name from engine/op_list.h
  std::string name;  // unique label, e.g. "conv1x1_odd"
  std::vector<InputSpec> inputs;
  // Runs the op; may mutate its inputs (e.g. running statistics). Every returned tensor is
  // compared across devices; those that require grad get a random upstream gradient.
  std::function<std::vector<Tensor>(std::vector<Tensor>&)> fn;
  bool model_shape = false;  // at the network's real shape: few finite-difference samples
  double cuda_tol = 1e-5;    // relative L2 error allowed between CUDA f32 and CPU f32
  double fd_tol = 1e-6;      // finite differences vs backward, relative (float64)
  int fd_samples = 24;       // elements perturbed per input (all if fewer)
  double fd_eps = 1e-6;      // step; larger only for ops that round (casts to f16/bf16) or
                             // outputs so many that their roundings blur a smaller step
  bool cuda = true;          // false only for ops that have no CUDA path (none today)
};

std::vector<OpCase>& op_registry();
struct RegisterCases {
  explicit RegisterCases(std::vector<OpCase> cases);
};

// Deterministic inputs for a case, on the CPU, floating kinds in `dtype`.
std::vector<Tensor> make_inputs(const OpCase& c, DType dtype, uint64_t seed);
const OpCase& find_case(const std::string& name);
std::vector<std::string> case_names();

// ||a - b|| / max(||b||, tiny) over all elements, in double.
double rel_l2(const Tensor& a, const Tensor& b);
bool bitwise_equal(const Tensor& a, const Tensor& b);
bool have_cuda();
// Whether the wgmma kernels must serve here: a compute capability 9.0 device and a build that
// holds their sm_90a code.
bool wgmma_expected();

}  // namespace waffle::test
