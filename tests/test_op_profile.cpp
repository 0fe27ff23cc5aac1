// The op profiler counts each outermost op once: forward dispatches by op name, backward nodes as
// "backward of <op>", and nothing inside a backward node on its own (its ops are its time).
#include <gtest/gtest.h>

#include <map>

#include "engine/autograd.h"
#include "engine/op_profile.h"
#include "engine/ops.h"
#include "tests/test_util.h"

namespace waffle {
namespace {

std::map<std::string, int64_t> calls_by_name() {
  std::map<std::string, int64_t> m;
  for (const auto& s : op_profile::snapshot()) m[s.name] = s.calls;
  return m;
}

// Three conv1x1 -> relu layers and a sum, forward and backward, on the CPU.
void run_layers() {
  Tensor x = test::randn_cpu({1, 8, 50}, 1).set_requires_grad();
  Tensor w = test::randn_cpu({8, 8}, 2).set_requires_grad(), b = test::randn_cpu({8}, 3).set_requires_grad();
  Tensor h = x;
  for (int i = 0; i < 3; ++i) h = ops::relu(ops::conv1x1(h, w, b));
  ops::sum(h).backward();
}

struct ProfileOn {
  ProfileOn() { op_profile::reset(), op_profile::enable(true); }
  ~ProfileOn() { op_profile::enable(false), op_profile::reset(); }
};

TEST(OpProfile, CountsEachOutermostOpOnce) {
  ProfileOn on;
  run_layers();
  auto m = calls_by_name();
  EXPECT_EQ(m["conv1x1"], 3);  // the backward's products run inside "backward of conv1x1"
  EXPECT_EQ(m["relu"], 3);
  EXPECT_EQ(m["backward of conv1x1"], 3);
  EXPECT_EQ(m["backward of relu"], 3);
  const std::string table = op_profile::report();
  EXPECT_NE(table.find("backward of conv1x1"), std::string::npos) << table;
  EXPECT_NE(table.find("timed total"), std::string::npos) << table;
  double total = 0;
  for (const auto& s : op_profile::snapshot()) {
    EXPECT_GE(s.ms, 0.0) << s.name;
    total += s.ms;
  }
  EXPECT_GT(total, 0.0);
}

TEST(OpProfile, RecordsNothingWhenOffAndForgetsOnReset) {
  op_profile::reset();
  run_layers();
  EXPECT_TRUE(op_profile::snapshot().empty());
  {
    ProfileOn on;
    run_layers();
    EXPECT_FALSE(op_profile::snapshot().empty());
    op_profile::reset();
    EXPECT_TRUE(op_profile::snapshot().empty());
  }
}

}  // namespace
}  // namespace waffle
