// Every op of engine/op_list.h has at least one registry case, and every case names a real op.
#include <gtest/gtest.h>

#include <set>

#include "engine/op_list.h"
#include "tests/op_registry.h"

namespace waffle::test {

TEST(OpCoverage, EveryOpHasACase) {
  std::set<std::string> covered;
  for (const auto& c : op_registry()) covered.insert(c.op);
  for (auto name : kOpNames)
    EXPECT_TRUE(covered.count(std::string(name))) << "op '" << name << "' has no case in tests/cases/";
}

TEST(OpCoverage, EveryCaseNamesAnOpAndIsUnique) {
  std::set<std::string> ops(kOpNames.begin(), kOpNames.end()), names;
  for (const auto& c : op_registry()) {
    EXPECT_TRUE(ops.count(c.op)) << "case " << c.name << " names unknown op " << c.op;
    EXPECT_TRUE(names.insert(c.name).second) << "duplicate case name " << c.name;
  }
}

TEST(OpCoverage, EveryOpHasAModelShapeCase) {
  std::set<std::string> big;
  for (const auto& c : op_registry())
    if (c.model_shape) big.insert(c.op);
  for (auto name : kOpNames)
    EXPECT_TRUE(big.count(std::string(name))) << "op '" << name << "' has no case at the model's shape";
}

}  // namespace waffle::test
