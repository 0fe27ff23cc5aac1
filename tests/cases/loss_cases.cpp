// Registry cases for softmax, log_softmax, cross_entropy, lovasz_softmax and adamw: odd shapes
// (B = 2, odd C and N, ignored labels, absent classes, every label ignored) and one case per
// op at the model's shape (19 classes over the 58,568 points of a scan; AdamW over a buffer
// the size of the L48 F256 model's 6.84 M parameters).
#include "tests/cases/model_shapes.h"
#include "tests/op_registry.h"

namespace waffle::test {
namespace {
using V = std::vector<Tensor>;

constexpr int64_t kModelParams = 6840000;

// AdamW mutates its state in place: work on copies (the registry runs the same inputs on
// both devices), take three steps, and return the updated param, m and v for comparison.
V adamw_steps(V& in) {
  Tensor p = in[0].clone(), m = in[2].clone(), v = in[3].clone();
  ops::AdamWParams hp;
  hp.lr = 2e-3;
  hp.weight_decay = 3e-3;
  for (int64_t t = 1; t <= 3; ++t) {
    hp.step = t;
    ops::adamw_update(p, in[1], m, v, hp);
  }
  return {p, m, v};
}

RegisterCases loss_cases({
    {"softmax", "softmax_odd", {normal({2, 5, 7})}, [](V& in) { return V{ops::softmax(in[0])}; }},
    {"softmax", "softmax_grid", {normal({2, 3, 4, 5})}, [](V& in) { return V{ops::softmax(in[0])}; }},
    {"softmax", "softmax_model", {normal({1, kClasses, kN})}, [](V& in) { return V{ops::softmax(in[0])}; },
     true, 1e-5, 1e-6, 3},
    {"log_softmax", "log_softmax_odd", {normal({2, 5, 7})}, [](V& in) { return V{ops::log_softmax(in[0])}; }},
    {"log_softmax", "log_softmax_single_class", {normal({3, 1, 4})},
     [](V& in) { return V{ops::log_softmax(in[0])}; }},
    {"log_softmax", "log_softmax_model", {normal({1, kClasses, kN})},
     [](V& in) { return V{ops::log_softmax(in[0])}; }, true, 1e-5, 1e-6, 3},
    {"cross_entropy", "cross_entropy_odd", {normal({2, 5, 7}), labels({2, 7}, 5, 0.2)},
     [](V& in) { return V{ops::cross_entropy(in[0], in[1])}; }},
    // labels drawn from [0, 4): classes 4 and 5 absent
    {"cross_entropy", "cross_entropy_absent_class", {normal({2, 6, 9}), labels({2, 9}, 4, 0.3)},
     [](V& in) { return V{ops::cross_entropy(in[0], in[1])}; }},
    {"cross_entropy", "cross_entropy_all_ignored", {normal({1, 3, 5}), labels({1, 5}, 3, 1.0)},
     [](V& in) { return V{ops::cross_entropy(in[0], in[1])}; }},
    {"cross_entropy", "cross_entropy_model", {normal({1, kClasses, kN}), labels({1, kN}, kClasses, 0.1)},
     [](V& in) { return V{ops::cross_entropy(in[0], in[1])}; }, true, 1e-5, 1e-6, 3},
    {"lovasz_softmax", "lovasz_odd", {uniform01({2, 5, 7}), labels({2, 7}, 5, 0.2)},
     [](V& in) { return V{ops::lovasz_softmax(in[0], in[1])}; }},
    {"lovasz_softmax", "lovasz_absent_class", {uniform01({2, 6, 9}), labels({2, 9}, 4, 0.3)},
     [](V& in) { return V{ops::lovasz_softmax(in[0], in[1])}; }},
    {"lovasz_softmax", "lovasz_after_softmax", {normal({2, 4, 11}), labels({2, 11}, 4, 0.1)},
     [](V& in) { return V{ops::lovasz_softmax(ops::softmax(in[0]), in[1])}; }},
    {"lovasz_softmax", "lovasz_all_ignored", {uniform01({1, 3, 5}), labels({1, 5}, 3, 1.0)},
     [](V& in) { return V{ops::lovasz_softmax(in[0], in[1])}; }},
    {"lovasz_softmax", "lovasz_model", {uniform01({1, kClasses, kN}), labels({1, kN}, kClasses, 0.1)},
     [](V& in) { return V{ops::lovasz_softmax(in[0], in[1])}; }, true, 1e-5, 1e-6, 3},
    {"adamw", "adamw_odd",
     {normal({3, 7}, false), normal({3, 7}, false), normal({3, 7}, false), positive({3, 7}, false)}, adamw_steps},
    {"adamw", "adamw_model",
     {normal({kModelParams}, false), normal({kModelParams}, false), normal({kModelParams}, false),
      positive({kModelParams}, false)},
     adamw_steps, true, 1e-5, 1e-6, 3},
});

}  // namespace
}  // namespace waffle::test
