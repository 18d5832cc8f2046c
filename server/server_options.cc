#include "server/server_options.h"

#include <cmath>

#include "absl/strings/str_cat.h"

namespace symscape::server {

absl::Status ServerOptions::Validate() const {
  auto bad = [](const char* field, auto value, const char* rule) {
    return absl::InvalidArgumentError(absl::StrCat(field, ": ", value, " ", rule));
  };
  if (workers < 1) return bad("workers", workers, "must be >= 1");
  if (queue_capacity < 0) return bad("queue_capacity", queue_capacity, "must be >= 0");
  if (max_message_bytes < (1LL << 20) || max_message_bytes > 2147483647LL) {
    return bad("max_message_bytes", max_message_bytes, "must be in 1 MiB .. 2 GiB - 1");
  }
  if (max_points < 1 || max_points > 10000000) {
    return bad("max_points", max_points, "must be in 1 .. 10000000");
  }
  if (max_streams < 1) return bad("max_streams", max_streams, "must be >= 1");
  if (fit_threads < 1) return bad("fit_threads", fit_threads, "must be >= 1");
  if (!(shutdown_grace_s >= 0) || !std::isfinite(shutdown_grace_s)) {
    return bad("shutdown_grace_s", shutdown_grace_s, "must be a finite number >= 0");
  }
  if (!(drain_s >= 0) || !std::isfinite(drain_s)) {
    return bad("drain_s", drain_s, "must be a finite number >= 0");
  }
  if (tls_cert_file.empty() != tls_key_file.empty()) {
    return absl::InvalidArgumentError(
        tls_cert_file.empty() ? "tls_key_file: given without tls_cert_file (TLS needs both)"
                              : "tls_cert_file: given without tls_key_file (TLS needs both)");
  }
  return absl::OkStatus();
}

}  // namespace symscape::server
