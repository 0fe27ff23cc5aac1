// Module bookkeeping: state dicts, strict loading with a full report of what did not fit.
#include "layers/module.h"

#include <map>
#include <set>

#include "engine/autograd.h"

namespace waffle {

Tensor& Module::param(const std::string& name, Tensor t) {
  params_.emplace_back(name, std::make_unique<Tensor>(std::move(t)));
  return *params_.back().second;
}
Tensor& Module::buffer(const std::string& name, Tensor t) {
  buffers_.emplace_back(name, std::make_unique<Tensor>(std::move(t)));
  return *buffers_.back().second;
}

void Module::collect(const std::string& prefix, StateDict& out) const {
  for (auto& [n, t] : params_) out.emplace_back(prefix + n, *t);
  for (auto& [n, t] : buffers_) out.emplace_back(prefix + n, *t);
  collect_extra(prefix, out);
  for (auto& [n, m] : children_) m->collect(prefix + n + ".", out);
}
StateDict Module::state_dict() const {
  StateDict sd;
  collect("", sd);
  return sd;
}

void Module::collect_ptrs(const std::string& prefix, bool params,
                          std::vector<std::pair<std::string, Tensor*>>& out) {
  for (auto& [n, t] : params ? params_ : buffers_) out.emplace_back(prefix + n, t.get());
  for (auto& [n, m] : children_) m->collect_ptrs(prefix + n + ".", params, out);
}
std::vector<std::pair<std::string, Tensor*>> Module::named_parameters() {
  std::vector<std::pair<std::string, Tensor*>> r;
  collect_ptrs("", true, r);
  return r;
}
std::vector<std::pair<std::string, Tensor*>> Module::named_buffers() {
  std::vector<std::pair<std::string, Tensor*>> r;
  collect_ptrs("", false, r);
  return r;
}
int64_t Module::parameter_count() const {
  int64_t n = 0;
  for (auto& [name, t] : const_cast<Module*>(this)->named_parameters()) n += t->numel();
  return n;
}

void Module::collect_extra_keys(const std::string& prefix,
                                std::vector<std::pair<std::string, Module*>>& out) {
  out.emplace_back(prefix, this);
  for (auto& [n, m] : children_) m->collect_extra_keys(prefix + n + ".", out);
}

void Module::load_state_dict(const StateDict& sd, const std::string& source) {
  auto targets = named_parameters();
  for (auto& b : named_buffers()) targets.push_back(b);
  std::vector<std::pair<std::string, Module*>> modules;
  collect_extra_keys("", modules);
  std::map<std::string, const Tensor*> by_name;
  std::vector<std::string> duplicates;
  for (auto& [key, value] : sd)
    if (!by_name.emplace(key, &value).second) duplicates.push_back(key);
  std::set<std::string> used;
  std::vector<std::string> missing, mismatched;
  for (auto& [name, t] : targets) {
    auto it = by_name.find(name);
    if (it == by_name.end()) {
      missing.push_back(name);
      continue;
    }
    used.insert(name);
    if (it->second->shape() != t->shape())
      mismatched.push_back(name + ": file " + shape_str(it->second->shape()) + ", model " + shape_str(t->shape()));
  }
  // Keys handled by a module itself (e.g. num_batches_tracked).
  for (auto& [key, value] : sd) {
    if (used.count(key)) continue;
    for (auto& [prefix, m] : modules)
      if (key.compare(0, prefix.size(), prefix) == 0 && key.find('.', prefix.size()) == std::string::npos &&
          m->load_extra(key.substr(prefix.size()), value)) {
        used.insert(key);
        break;
      }
  }
  std::vector<std::string> unexpected;
  for (auto& [key, value] : sd)
    if (!used.count(key)) unexpected.push_back(key);
  if (!missing.empty() || !unexpected.empty() || !mismatched.empty() || !duplicates.empty()) {
    std::string msg = source + " does not fit the model (check that the config matches the weights: "
                               "channels, depth, classes, projections)";
    auto list = [&](const char* what, const std::vector<std::string>& v) {
      if (v.empty()) return;
      msg += str("\n  ", what, " (", v.size(), "):");
      for (size_t i = 0; i < v.size() && i < 20; ++i) msg += "\n    " + v[i];
      if (v.size() > 20) msg += str("\n    ... and ", v.size() - 20, " more");
    };
    list("missing keys", missing);
    list("unexpected keys", unexpected);
    list("shape mismatches", mismatched);
    list("duplicate keys", duplicates);
    throw Error(msg);
  }
  NoGradGuard ng;
  for (auto& [name, t] : targets) {
    const Tensor& src = *by_name.at(name);
    Tensor v = src.dtype() == t->dtype() ? src : src.to(t->dtype());
    t->copy_(v.to(t->device()));
  }
}

void Module::train(bool on) {
  training_ = on;
  on_train(on);
  for (auto& [n, m] : children_) m->train(on);
}

void Module::to(Device d) {
  for (auto* list : {&params_, &buffers_})
    for (auto& [n, t] : *list) {
      bool rg = t->requires_grad();
      Tensor moved = t->detach().to(d);
      if (rg) moved.set_requires_grad(true);
      *t = moved;
    }
  on_to(d);
  for (auto& [n, m] : children_) m->to(d);
}

void Module::set_requires_grad(bool on) {
  for (auto& [n, t] : named_parameters()) t->set_requires_grad(on);
}

}  // namespace waffle
