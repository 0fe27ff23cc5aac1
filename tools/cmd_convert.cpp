// `waffle convert ckpt.pth --config cfg.yaml -o model.safetensors`: reads a torch.save
// checkpoint safely, checks it against the model the config describes (every key used, every
// parameter filled, shapes equal), and writes our weight format with the config inside.
#include <cstdio>

#include "io/safetensors.h"
#include "model/network.h"
#include "model/pipeline.h"
#include "tools/cli_util.h"
#include "tools/commands.h"

namespace waffle {

int cmd_convert(const Args& args) {
  const char* usage =
      "usage: waffle convert CHECKPOINT.pth --config CONFIG.yaml -o OUT.safetensors\n"
      "  The config (the authors' YAML) is validated against the weights and stored in OUT, so\n"
      "  `waffle segment --weights OUT` needs no --config.\n";
  auto a = parse_args(args, {{"config", true}, {"o", true}, {"output", true}, {"help", false}}, "convert");
  if (a.has("help")) {
    std::fputs(usage, stdout);
    return 0;
  }
  const std::string out = a.get("o", a.get("output"));
  if (a.positional.size() != 1 || !a.has("config") || out.empty()) {
    std::fputs(usage, stderr);
    return 2;
  }
  const std::string src = a.positional[0];
  ModelConfig cfg = load_model_config(a.get("config"));
  StateDict weights = load_weights(src);
  Segmenter net(cfg);
  net.load_state_dict(weights, src);  // throws, listing missing / unexpected / mismatched keys
  io::save_safetensors(out, net.state_dict(), {{"format", "waffle-weights-1"}, {"config", cfg.yaml}});
  std::printf("%s -> %s: %s L%lld F%lld, %lld classes, %.3f M parameters\n", src.c_str(), out.c_str(),
              arch_name(cfg.arch), (long long)cfg.depth, (long long)cfg.channels, (long long)cfg.classes,
              net.parameter_count() / 1e6);
  return 0;
}

}  // namespace waffle
