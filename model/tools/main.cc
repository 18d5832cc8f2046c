// symscape-model: prepare data, train, evaluate and fit the symmetricSCAPE model.
#include <optional>

#include <CLI/CLI.hpp>

#include "commands.h"
#include "symscape/cli_parse.h"

int main(int argc, char** argv) {
  CLI::App app{"symscape-model: data preparation, training, evaluation and fitting"};
  app.require_subcommand(1);
  int exit_code = 0;
  symscape::tools::AddPrepareCommand(app, &exit_code);
  symscape::tools::AddTrainCommand(app, &exit_code);
  symscape::tools::AddEvalCommand(app, &exit_code);
  symscape::tools::AddFitCommand(app, &exit_code);
  symscape::tools::AddExportCommand(app, &exit_code);
  if (std::optional<int> code = symscape::ParseCommandLine("symscape-model", app, argc, argv))
    return *code;
  return exit_code;
}
