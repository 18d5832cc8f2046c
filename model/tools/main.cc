// symscape-model: prepare data, train, evaluate and fit the symmetricSCAPE model.
#include <cstdio>
#include <string>
#include <vector>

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
    // CLI11 reports a misspelt command as a missing one; name it instead.
    const std::vector<std::string> rest = app.remaining();
    if (!rest.empty() && !rest.front().empty() && rest.front()[0] != '-' && app.get_subcommands().empty()) {
      std::string names;
      for (const CLI::App* sub : app.get_subcommands([](CLI::App*) { return true; }))
        names += (names.empty() ? "" : ", ") + sub->get_name();
      std::fprintf(stderr, "symscape-model: unknown command '%s' (commands: %s)\n", rest.front().c_str(),
                   names.c_str());
      return 1;
    }
    return app.exit(e);
  }
  return exit_code;
}
