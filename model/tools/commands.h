// Subcommands of the symscape-model tool; each file adds one to the CLI11 app.
#ifndef SYMSCAPE_TOOLS_COMMANDS_H_
#define SYMSCAPE_TOOLS_COMMANDS_H_

#include <string>

#include <CLI/CLI.hpp>

#include "absl/status/status.h"

namespace symscape::tools {

// Each Add*Command registers a subcommand whose callback sets *exit_code.
void AddPrepareCommand(CLI::App& app, int* exit_code);
void AddTrainCommand(CLI::App& app, int* exit_code);
void AddEvalCommand(CLI::App& app, int* exit_code);
void AddFitCommand(CLI::App& app, int* exit_code);
void AddExportCommand(CLI::App& app, int* exit_code);

// Commands that run for minutes and write their output only at the end refuse an output file
// that cannot be written before any work: `path`'s folder must exist and be writable, and `path`
// must not itself be a folder. `flag` names the option in the message. (The final write still
// reports its own errors.)
absl::Status CheckOutputFile(const std::string& flag, const std::string& path);

}  // namespace symscape::tools

#endif  // SYMSCAPE_TOOLS_COMMANDS_H_
