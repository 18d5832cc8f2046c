// Channels to one or several symscape servers.
#ifndef SYMSCAPE_CLIENT_CHANNEL_H_
#define SYMSCAPE_CLIENT_CHANNEL_H_

#include <memory>
#include <string>
#include <vector>

#include <grpcpp/grpcpp.h>

#include "absl/status/status.h"
#include "absl/status/statusor.h"

namespace symscape::client {

struct ChannelConfig {
  // "host:port", a gRPC target URI ("dns:///svc:50051"), or a comma-separated list of host:port
  // addresses balanced with round_robin.
  std::string server = "127.0.0.1:50051";
  // Per-message limit for both directions, MiB.
  int max_message_mb = 64;
  // With round_robin: skip backends whose health service reports NOT_SERVING (gRFC A17).
  bool lb_health_check = true;
  // Attempts per idempotent call (GetModelInfo, Fit, FitStream before its first message,
  // Synthesize, Benchmark) when it fails with UNAVAILABLE (replica gone, draining, or not
  // reachable) or with CANCELLED from the server (a replica shutting down), 1 .. 5 (gRPC's cap);
  // 1 = no retries. Retries pick a backend anew.
  int max_attempts = 4;

  // TLS with the system's root certificates, or with `tls_ca_file` (which implies TLS).
  bool tls = false;
  std::string tls_ca_file;
  // The name checked against the server's certificate instead of the target's host (tests, or
  // addressing a replica by IP).
  std::string tls_server_name;
  // Sends "authorization: Bearer <token>" with the token in this file on every call.
  std::string auth_token_file;
};
// The gRPC target for `server`: a single address or URI is used as given; a list becomes
// "ipv4:a:p,b:p" (or "ipv6:..."), resolving host names to their addresses. InvalidArgument naming
// the entry that is not host:port or does not resolve.
absl::StatusOr<std::string> ResolveTarget(const std::string& server);

// A channel with round_robin over every resolved address, the configured limits, retries,
// transport security and token. InvalidArgument for a bad setting; NotFound/PermissionDenied/
// InvalidArgument naming a CA or token file that cannot be read or used.
absl::StatusOr<std::shared_ptr<grpc::Channel>> MakeChannel(const ChannelConfig& config);

// The service config JSON used by MakeChannel: round_robin, optional health checking, and a
// retryPolicy on UNAVAILABLE and CANCELLED for the idempotent methods when max_attempts > 1.
std::string ServiceConfigJson(bool lb_health_check, int max_attempts = 1);

}  // namespace symscape::client

#endif  // SYMSCAPE_CLIENT_CHANNEL_H_
