// Reader for the plain-text reference fixtures written by tools/reference/fixture_text.py:
//   case <name> / param <key> <value> / tensor <name> <ndim> <dims...> + a line of values / end
// Values are float64 as printed by Python's repr (round-trips exactly).
#pragma once
#include <fstream>
#include <map>
#include <string>
#include <vector>

#include "engine/error.h"
#include "engine/tensor.h"

namespace waffle::test {

struct FixtureCase {
  std::string name;
  std::map<std::string, double> params;
  std::map<std::string, std::pair<Shape, std::vector<double>>> tensors;

  bool has(const std::string& t) const { return tensors.count(t) > 0; }
  double param(const std::string& k) const {
    auto it = params.find(k);
    WAFFLE_CHECK(it != params.end(), "fixture case ", name, ": no param '", k, "'");
    return it->second;
  }
  // The tensor as `dtype` on the CPU; undefined if absent and !required.
  Tensor tensor(const std::string& t, DType dtype, bool required = true) const {
    auto it = tensors.find(t);
    if (it == tensors.end()) {
      WAFFLE_CHECK(!required, "fixture case ", name, ": no tensor '", t, "'");
      return Tensor();
    }
    return Tensor::from_vector(it->second.second, it->second.first).to(dtype);
  }
};

inline std::vector<FixtureCase> read_fixture(const std::string& path) {
  std::ifstream in(path);
  WAFFLE_CHECK(in.good(), "cannot open fixture ", path, " (regenerate it with tools/reference/*_fixtures.py)");
  std::vector<FixtureCase> cases;
  std::string word;
  while (in >> word) {
    if (word == "case") {
      cases.emplace_back();
      in >> cases.back().name;
    } else if (word == "param") {
      WAFFLE_CHECK(!cases.empty(), path, ": 'param' before any 'case'");
      std::string k;
      double v;
      in >> k >> v;
      cases.back().params[k] = v;
    } else if (word == "tensor") {
      WAFFLE_CHECK(!cases.empty(), path, ": 'tensor' before any 'case'");
      std::string k;
      int ndim = 0;
      in >> k >> ndim;
      Shape shape(ndim);
      for (auto& d : shape) in >> d;
      std::vector<double> v(shape_numel(shape));
      for (auto& e : v) in >> e;
      WAFFLE_CHECK(!in.fail(), path, ": truncated tensor ", k, " in case ", cases.back().name);
      cases.back().tensors[k] = {shape, std::move(v)};
    } else if (word != "end") {
      throw Error(str(path, ": unexpected token '", word, "'"));
    }
  }
  WAFFLE_CHECK(!cases.empty(), path, " holds no cases");
  return cases;
}

}  // namespace waffle::test
