// symscape-model: prepare data, train, evaluate and fit the symmetricSCAPE model.
#include <cstdio>

#include <CLI/CLI.hpp>

#include "commands.h"

int main(int argc, char** argv) {
  CLI::App app{"symscape-model: data preparation, training, evaluation and fitting"};
  app.require_subcommand(1);
  int exit_code = 0;
  symscape::tools::AddPrepareCommand(app, &exit_code);
  symscape::tools::AddTrainCommand(app, &exit_code);
  symscape::tools::AddEvalCommand(app, &exit_code);
  symscape::tools::AddFitCommand(app, &exit_code);
  symscape::tools::AddExportCommand(app, &exit_code);
  try {
    app.parse(argc, argv);
  } catch (const CLI::ParseError& e) {
    return app.exit(e);
  }
  return exit_code;
}
