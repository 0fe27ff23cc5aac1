// `waffle init --config C -o W [--seed S]`: a fresh model's weights (PyTorch's default
// initialisation, seeded) in our format with the config inside: the starting point of
// training, and the placeholder weights of the demo until trained ones ship.
#include <cstdio>

#include "io/safetensors.h"
#include "model/network.h"
#include "tools/cli_util.h"
#include "tools/commands.h"

namespace waffle {

int cmd_init(const Args& args) {
  const char* usage = "usage: waffle init --config CONFIG.yaml -o OUT.safetensors [--seed S]\n";
  auto a = parse_args(args, {{"config", true}, {"o", true}, {"seed", true}, {"help", false}}, "init");
  if (a.has("help")) {
    std::fputs(usage, stdout);
    return 0;
  }
  if (!a.has("config") || !a.has("o") || !a.positional.empty()) {
    std::fputs(usage, stderr);
    return 2;
  }
  ModelConfig cfg = load_model_config(a.get("config"));
  const uint64_t seed = std::stoull(a.get("seed", "0"));
  Segmenter net(cfg, seed);
  io::save_safetensors(a.get("o"), net.state_dict(), {{"format", "waffle-weights-1"}, {"config", cfg.yaml}});
  std::printf("%s: %s L%lld F%lld, %.3f M parameters, seed %llu (untrained)\n", a.get("o").c_str(),
              arch_name(cfg.arch), (long long)cfg.depth, (long long)cfg.channels, net.parameter_count() / 1e6,
              (unsigned long long)seed);
  return 0;
}

}  // namespace waffle
