// One log line per request: id, method, sizes, status and time per stage.
#ifndef SYMSCAPE_SERVER_CALL_LOG_H_
#define SYMSCAPE_SERVER_CALL_LOG_H_

#include <chrono>
#include <cstddef>
#include <cstdint>
#include <string>

#include "absl/status/status.h"

namespace symscape::server {

using Clock = std::chrono::steady_clock;

inline double MillisecondsSince(Clock::time_point t0) {
  return std::chrono::duration<double, std::milli>(Clock::now() - t0).count();
}

struct CallLog {
  uint64_t id = 0;
  const char* method = "";
  std::string peer;
  Clock::time_point start = Clock::now();
  size_t request_bytes = 0;
  size_t response_bytes = 0;
  std::string detail;  // method-specific sizes, e.g. "points=5000"
  // Stage times, milliseconds; negative = stage not reached.
  double decode_ms = -1, queue_ms = -1, compute_ms = -1, encode_ms = -1;

  // Writes the line: info for OK, warn for client-side errors, error for server faults.
  void Write(const absl::Status& status) const;
};

}  // namespace symscape::server

#endif  // SYMSCAPE_SERVER_CALL_LOG_H_
