// The subcommands of `waffle`, each in tools/cmd_<name>.cpp. Each takes the arguments after
// its name and returns the process exit code; errors are waffle::Error, printed by main.
#pragma once
#include <string>
#include <vector>

namespace waffle {
using Args = std::vector<std::string>;
int cmd_segment(const Args& args);
int cmd_eval(const Args& args);
int cmd_convert(const Args& args);
int cmd_inspect(const Args& args);
int cmd_init(const Args& args);
}  // namespace waffle
