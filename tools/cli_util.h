// Small helpers shared by the subcommands: flag parsing and a terminal progress bar.
#pragma once
#include <cctype>
#include <chrono>
#include <cstdio>
#include <map>
#include <string>
#include <vector>

#include "engine/error.h"

namespace waffle {

// --name value / --flag options; everything else is positional. `known` maps option names to
// whether they take a value; anything else is a usage error naming the command.
struct ParsedArgs {
  std::map<std::string, std::string> opts;
  std::vector<std::string> positional;
  bool has(const std::string& k) const { return opts.count(k) > 0; }
  std::string get(const std::string& k, const std::string& def = "") const {
    auto it = opts.find(k);
    return it == opts.end() ? def : it->second;
  }
};

inline ParsedArgs parse_args(const std::vector<std::string>& args, const std::map<std::string, bool>& known,
                             const char* command) {
  ParsedArgs p;
  for (size_t i = 0; i < args.size(); ++i) {
    const std::string& a = args[i];
    const bool short_opt = a.size() == 2 && a[0] == '-' && std::isalpha(static_cast<unsigned char>(a[1]));
    if ((a.rfind("--", 0) != 0 || a == "--") && !short_opt) {
      p.positional.push_back(a);
      continue;
    }
    std::string name = a.substr(short_opt ? 1 : 2), value;
    if (auto eq = name.find('='); eq != std::string::npos) {
      value = name.substr(eq + 1);
      name = name.substr(0, eq);
    }
    auto it = known.find(name);
    WAFFLE_CHECK(it != known.end(), command, ": unknown option --", name, " (see waffle ", command, " --help)");
    if (it->second && value.empty()) {
      WAFFLE_CHECK(i + 1 < args.size(), command, ": option --", name, " needs a value");
      value = args[++i];
    }
    p.opts[name] = value;
  }
  return p;
}

// "[=====>    ] 12/40  3.1 scans/s  ETA 9 s" on stderr, redrawn in place.
class ProgressBar {
 public:
  ProgressBar(size_t total, const char* unit) : total_(total), unit_(unit), t0_(std::chrono::steady_clock::now()) {}
  void update(size_t done) {
    const double s = std::chrono::duration<double>(std::chrono::steady_clock::now() - t0_).count();
    const int width = 30, fill = total_ ? int(width * done / total_) : width;
    const double rate = s > 0 ? done / s : 0;
    std::fprintf(stderr, "\r[%s%s] %zu/%zu  %.1f %s/s  ETA %.0f s   ", std::string(fill, '=').c_str(),
                 std::string(width - fill, ' ').c_str(), done, total_, rate, unit_,
                 rate > 0 ? (total_ - done) / rate : 0.0);
    if (done == total_) std::fprintf(stderr, "\n");
    std::fflush(stderr);
  }

 private:
  size_t total_;
  const char* unit_;
  std::chrono::steady_clock::time_point t0_;
};

}  // namespace waffle
