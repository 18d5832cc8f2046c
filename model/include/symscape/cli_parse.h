// Command-line parsing shared by the symscape executables (header-only; include it only from
// targets that link CLI11).
#ifndef SYMSCAPE_CLI_PARSE_H_
#define SYMSCAPE_CLI_PARSE_H_

#include <cstdio>
#include <optional>
#include <string>
#include <vector>

#include <CLI/CLI.hpp>

namespace symscape {

// Parses argv into `app` (`program` names the executable in messages). Returns nothing when the
// program should go on, else the exit code (help, version or a parse error, already printed). CLI11
// reports a misspelt command as a missing one ("A subcommand is required"); this names it and lists
// the commands instead.
inline std::optional<int> ParseCommandLine(const char* program, CLI::App& app, int argc,
                                           char** argv) {
  try {
    app.parse(argc, argv);
    return std::nullopt;
  } catch (const CLI::ParseError& e) {
    const std::vector<std::string> rest = app.remaining();
    if (!rest.empty() && !rest.front().empty() && rest.front()[0] != '-' &&
        app.get_subcommands().empty()) {
      std::string names;
      for (const CLI::App* sub : app.get_subcommands([](CLI::App*) { return true; }))
        names += (names.empty() ? "" : ", ") + sub->get_name();
      std::fprintf(stderr, "%s: unknown command '%s' (commands: %s)\n", program,
                   rest.front().c_str(), names.c_str());
      return 1;
    }
    return app.exit(e);
  }
}

}  // namespace symscape

#endif  // SYMSCAPE_CLI_PARSE_H_
