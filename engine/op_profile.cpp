#include "engine/op_profile.h"

#include <algorithm>
#include <atomic>
#include <chrono>
#include <cstdio>
#include <map>
#include <mutex>

#include "engine/error.h"
#include "kernels/device.h"

namespace waffle::op_profile {
namespace {

std::atomic<bool> g_enabled{false};
std::mutex g_mutex;
std::map<std::string, OpStat>& table() {
  static std::map<std::string, OpStat> t;
  return t;
}
thread_local int t_depth = 0;

double now_ms() {
  return std::chrono::duration<double, std::milli>(std::chrono::steady_clock::now().time_since_epoch()).count();
}
void wait_for(Device d) {
  if (d == Device::CUDA) WAFFLE_CUDA_ONLY(kernels::cuda::synchronize(kernels::cuda::current_stream()));
}

}  // namespace

void enable(bool on) { g_enabled.store(on, std::memory_order_relaxed); }
bool enabled() { return g_enabled.load(std::memory_order_relaxed); }
void reset() {
  std::lock_guard<std::mutex> lock(g_mutex);
  table().clear();
}

std::vector<OpStat> snapshot() {
  std::vector<OpStat> v;
  {
    std::lock_guard<std::mutex> lock(g_mutex);
    for (const auto& [name, s] : table()) v.push_back(s);
  }
  std::stable_sort(v.begin(), v.end(), [](const OpStat& a, const OpStat& b) { return a.ms > b.ms; });
  return v;
}

std::string report(size_t top) {
  const std::vector<OpStat> v = snapshot();
  double total = 0;
  for (const OpStat& s : v) total += s.ms;
  std::string out = "time per op (device synchronized around each; outermost ops only)\n";
  char line[160];
  std::snprintf(line, sizeof line, "  %-36s %8s %11s %9s %7s\n", "op", "calls", "total ms", "mean ms", "share");
  out += line;
  for (size_t i = 0; i < v.size() && i < top; ++i) {
    std::snprintf(line, sizeof line, "  %-36s %8lld %11.2f %9.3f %6.1f%%\n", v[i].name.c_str(),
                  (long long)v[i].calls, v[i].ms, v[i].ms / double(std::max<int64_t>(1, v[i].calls)),
                  total > 0 ? 100.0 * v[i].ms / total : 0.0);
    out += line;
  }
  if (v.size() > top) {
    double rest = 0;
    for (size_t i = top; i < v.size(); ++i) rest += v[i].ms;
    std::snprintf(line, sizeof line, "  %-36s %8s %11.2f %9s %6.1f%%\n", "(the other ops)", "", rest, "",
                  total > 0 ? 100.0 * rest / total : 0.0);
    out += line;
  }
  std::snprintf(line, sizeof line, "  %-36s %8s %11.2f\n", "timed total", "", total);
  out += line;
  return out;
}

Scope::Scope(const char* prefix, const char* op, Device device) : prefix_(prefix), op_(op), device_(device) {
  if (!enabled()) return;
  counted_ = true;
  if (t_depth++ > 0) return;  // inside another op: its time
  active_ = true;
  wait_for(device_);  // earlier work is not this op's
  start_ms_ = now_ms();
}

Scope::~Scope() {
  if (counted_) --t_depth;
  if (!active_) return;
  try {
    wait_for(device_);
  } catch (...) {  // a failed kernel reports itself at the next checked call; a destructor must not throw
  }
  const double ms = now_ms() - start_ms_;
  std::string name = std::string(prefix_) + op_;
  std::lock_guard<std::mutex> lock(g_mutex);
  OpStat& s = table()[name];
  s.name = std::move(name);
  ++s.calls;
  s.ms += ms;
}

}  // namespace waffle::op_profile
