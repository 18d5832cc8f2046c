// Subcommands of the symscape-model tool; each file adds one to the CLI11 app.
#ifndef SYMSCAPE_TOOLS_COMMANDS_H_
#define SYMSCAPE_TOOLS_COMMANDS_H_

#include <CLI/CLI.hpp>

namespace symscape::tools {

// Each Add*Command registers a subcommand whose callback sets *exit_code.
void AddPrepareCommand(CLI::App& app, int* exit_code);
void AddTrainCommand(CLI::App& app, int* exit_code);
void AddEvalCommand(CLI::App& app, int* exit_code);
void AddFitCommand(CLI::App& app, int* exit_code);
void AddExportCommand(CLI::App& app, int* exit_code);

}  // namespace symscape::tools

#endif  // SYMSCAPE_TOOLS_COMMANDS_H_
