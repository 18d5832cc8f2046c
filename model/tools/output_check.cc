// Output-path checks shared by the long-running subcommands.
#include <unistd.h>

#include <cerrno>
#include <cstring>
#include <filesystem>
#include <string>

#include "commands.h"

namespace symscape::tools {

absl::Status CheckOutputFile(const std::string& flag, const std::string& path) {
  namespace fs = std::filesystem;
  std::error_code ec;
  if (fs::is_directory(path, ec)) {
    return absl::InvalidArgumentError(flag + ": '" + path + "' is a folder, not a file");
  }
  fs::path dir = fs::path(path).parent_path();
  if (dir.empty()) dir = ".";
  if (!fs::is_directory(dir, ec)) {
    return absl::NotFoundError(flag + ": folder '" + dir.string() + "' does not exist");
  }
  if (access(dir.c_str(), W_OK) != 0) {
    return absl::PermissionDeniedError(flag + ": cannot write into folder '" + dir.string() +
                                       "': " + std::strerror(errno));
  }
  return absl::OkStatus();
}

}  // namespace symscape::tools
