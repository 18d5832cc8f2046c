// Channels to one or several symscape servers.
#ifndef SYMSCAPE_CLIENT_CHANNEL_H_
#define SYMSCAPE_CLIENT_CHANNEL_H_

#include <grpcpp/grpcpp.h>

#include <memory>
#include <string>
#include <vector>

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
};

// The gRPC target for `server`: a single address or URI is used as given; a list becomes
// "ipv4:a:p,b:p" (or "ipv6:..."), resolving host names to their addresses. InvalidArgument naming
// the entry that is not host:port or does not resolve.
absl::StatusOr<std::string> ResolveTarget(const std::string& server);

// A channel with round_robin over every resolved address and the configured limits.
absl::StatusOr<std::shared_ptr<grpc::Channel>> MakeChannel(const ChannelConfig& config);

// The service config JSON used by MakeChannel.
std::string ServiceConfigJson(bool lb_health_check);

}  // namespace symscape::client

#endif  // SYMSCAPE_CLIENT_CHANNEL_H_
