// `waffle <command> ...`: segment, eval, convert, inspect. Errors print one clear message and
// exit 1; usage errors exit 2.
#include <cstdio>
#include <cstring>
#include <exception>

#include "engine/error.h"
#include "tools/commands.h"

namespace {
struct Command {
  const char* name;
  int (*run)(const waffle::Args&);
  const char* help;
};
const Command kCommands[] = {
    {"segment", waffle::cmd_segment, "label every point of a scan, a folder or a sequence"},
    {"eval", waffle::cmd_eval, "per-class IoU and mIoU of predictions against labels"},
    {"convert", waffle::cmd_convert, "PyTorch checkpoint (.pth) -> our .safetensors weights"},
    {"inspect", waffle::cmd_inspect, "list the tensors and entries of a .pth or .safetensors"},
    {"init", waffle::cmd_init, "fresh (untrained) weights for a config"},
};

int usage(FILE* out) {
  std::fprintf(out, "usage: waffle <command> [options]   (waffle <command> --help for its options)\n\n");
  for (const auto& c : kCommands) std::fprintf(out, "  %-9s %s\n", c.name, c.help);
  return out == stdout ? 0 : 2;
}
}  // namespace

int main(int argc, char** argv) {
  if (argc < 2) return usage(stderr);
  if (!std::strcmp(argv[1], "--help") || !std::strcmp(argv[1], "-h")) return usage(stdout);
  for (const auto& c : kCommands) {
    if (std::strcmp(argv[1], c.name) != 0) continue;
    try {
      return c.run(waffle::Args(argv + 2, argv + argc));
    } catch (const std::exception& e) {
      std::fprintf(stderr, "waffle %s: error: %s\n", c.name, e.what());
      return 1;
    }
  }
  std::fprintf(stderr, "waffle: unknown command '%s'\n\n", argv[1]);
  return usage(stderr);
}
