#include "symscape/small_file.h"

#include <cerrno>
#include <cstdio>
#include <cstring>
#include <memory>

#include "absl/status/status.h"
#include "absl/strings/ascii.h"
#include "absl/strings/str_cat.h"
#include "absl/strings/string_view.h"

namespace symscape {

absl::StatusOr<std::string> ReadSmallFile(const char* what, const std::string& path,
                                          size_t max_bytes) {
  if (path.empty()) return absl::InvalidArgumentError(absl::StrCat(what, ": no file given"));
  std::unique_ptr<FILE, int (*)(FILE*)> file(std::fopen(path.c_str(), "rb"), &std::fclose);
  if (file == nullptr) {
    const int error = errno;
    const std::string message = absl::StrCat(what, " '", path, "': ", std::strerror(error));
    if (error == EACCES) return absl::PermissionDeniedError(message);
    return absl::NotFoundError(message);
  }
  std::string contents;
  char buffer[8192];
  size_t n;
  while ((n = std::fread(buffer, 1, sizeof(buffer), file.get())) > 0) {
    contents.append(buffer, n);
    if (contents.size() > max_bytes) {
      return absl::InvalidArgumentError(
          absl::StrCat(what, " '", path, "': larger than ", max_bytes, " bytes"));
    }
  }
  if (std::ferror(file.get())) {
    return absl::NotFoundError(absl::StrCat(what, " '", path, "': read error"));
  }
  return contents;
}

absl::StatusOr<std::string> ReadTokenFile(const std::string& path) {
  // Read a little more than the limit so that an oversized file is reported as such.
  absl::StatusOr<std::string> contents =
      ReadSmallFile("auth-token-file", path, kMaxTokenBytes + 64);
  if (!contents.ok()) return contents.status();
  const absl::string_view token = absl::StripAsciiWhitespace(*contents);
  if (token.empty()) {
    return absl::InvalidArgumentError(absl::StrCat("auth-token-file '", path, "': is empty"));
  }
  if (token.size() > kMaxTokenBytes) {
    return absl::InvalidArgumentError(absl::StrCat(
        "auth-token-file '", path, "': the token is over ", kMaxTokenBytes, " characters"));
  }
  for (size_t i = 0; i < token.size(); ++i) {
    const unsigned char c = static_cast<unsigned char>(token[i]);
    if (c < 0x21 || c > 0x7e) {
      return absl::InvalidArgumentError(
          absl::StrCat("auth-token-file '", path, "': character ", i + 1,
                       " of the token is not visible ASCII (tokens are one line without spaces)"));
    }
  }
  return std::string(token);
}

}  // namespace symscape
