// Module: a layer that owns named parameters (trainable) and buffers (running statistics),
// and child modules, named exactly like the PyTorch state dict ("embed.conv2.1.weight").
// Functions (engine/ops.h) own the math; modules own the tensors. Modules are neither copied
// nor moved (their tensors are registered by address).
#pragma once
#include <memory>
#include <string>
#include <vector>

#include "engine/state_dict.h"
#include "engine/tensor.h"

namespace waffle {

class Module {
 public:
  Module() = default;
  virtual ~Module() = default;
  Module(const Module&) = delete;
  Module& operator=(const Module&) = delete;

  // Every parameter and buffer under this module, keyed by its state-dict name.
  StateDict state_dict() const;
  std::vector<std::pair<std::string, Tensor*>> named_parameters();
  std::vector<std::pair<std::string, Tensor*>> named_buffers();
  int64_t parameter_count() const;

  // Copies values in; every key must be used and every tensor filled, with matching shapes,
  // else one Error lists the missing keys, the unexpected keys and each shape mismatch.
  // `source` names the file in messages.
  void load_state_dict(const StateDict& sd, const std::string& source = "state dict");

  void train(bool on = true);
  bool training() const { return training_; }
  void to(Device d);  // moves every tensor
  void set_requires_grad(bool on);

 protected:
  Tensor& param(const std::string& name, Tensor t);
  Tensor& buffer(const std::string& name, Tensor t);
  template <class M>
  M& child(const std::string& name, std::unique_ptr<M> m) {
    M& ref = *m;
    children_.emplace_back(name, std::move(m));
    return ref;
  }
  // Hook for modules whose state is not a plain tensor (BatchNorm's batch counter).
  virtual void on_train(bool) {}
  virtual void on_to(Device) {}  // for tensors a module keeps outside its parameters
  virtual void collect_extra(const std::string& prefix, StateDict& out) const { (void)prefix; (void)out; }
  virtual bool load_extra(const std::string& key, const Tensor& t) { (void)key; (void)t; return false; }

 private:
  void collect(const std::string& prefix, StateDict& out) const;
  void collect_ptrs(const std::string& prefix, bool params,
                    std::vector<std::pair<std::string, Tensor*>>& out);
  void collect_extra_keys(const std::string& prefix, std::vector<std::pair<std::string, Module*>>& out);

  // std::map would reorder; keep registration order (the state dict's order).
  std::vector<std::pair<std::string, std::unique_ptr<Tensor>>> params_, buffers_;
  std::vector<std::pair<std::string, std::unique_ptr<Module>>> children_;
  bool training_ = false;
};

}  // namespace waffle
