// Small text files named by flags: certificates, keys and bearer-token files. Shared by the
// server and the client, which both read them at start.
#ifndef SYMSCAPE_SMALL_FILE_H_
#define SYMSCAPE_SMALL_FILE_H_

#include <cstddef>
#include <string>

#include "absl/status/statusor.h"

namespace symscape {

// The whole of `path`, at most `max_bytes`. `what` names the flag in errors (e.g. "tls-ca").
absl::StatusOr<std::string> ReadSmallFile(const char* what, const std::string& path,
                                          size_t max_bytes);

// Longest bearer token accepted; it travels in an HTTP/2 header.
inline constexpr size_t kMaxTokenBytes = 4096;

// The token stored in `path`: the contents without surrounding whitespace (so a trailing newline
// is fine). It must be 1..kMaxTokenBytes visible ASCII characters. Errors name the file (as the
// `auth-token-file` flag) and never quote its contents.
absl::StatusOr<std::string> ReadTokenFile(const std::string& path);

}  // namespace symscape

#endif  // SYMSCAPE_SMALL_FILE_H_
