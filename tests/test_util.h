// Small helpers shared by test files.
#pragma once
#include <gtest/gtest.h>

#include <functional>
#include <string>

#include "engine/error.h"

namespace waffle::test {

// The message of the waffle::Error that fn throws; a test failure if it throws nothing.
inline std::string error_of(const std::function<void()>& fn) {
  try {
    fn();
  } catch (const Error& e) {
    return e.what();
  }
  ADD_FAILURE() << "expected a waffle::Error";
  return "";
}

// A file of tests/fixtures/pth (the torch.save fixtures).
inline std::string pth_fixture(const std::string& name) {
  return std::string(WAFFLE_SOURCE_DIR) + "/tests/fixtures/pth/" + name;
}

}  // namespace waffle::test
