#include "client/channel.h"

#include <arpa/inet.h>
#include <netdb.h>
#include <sys/socket.h>

#include <set>

#include "absl/strings/numbers.h"
#include "absl/strings/str_cat.h"
#include "absl/strings/str_join.h"
#include "absl/strings/str_split.h"
#include "absl/strings/strip.h"

namespace symscape::client {
namespace {

struct HostPort {
  std::string host;
  std::string port;
  bool ipv6_literal = false;
};

absl::StatusOr<HostPort> SplitHostPort(absl::string_view entry) {
  HostPort hp;
  size_t colon;
  if (!entry.empty() && entry.front() == '[') {  // [v6]:port
    const size_t close = entry.find(']');
    if (close == absl::string_view::npos || close + 1 >= entry.size() || entry[close + 1] != ':') {
      return absl::InvalidArgumentError(absl::StrCat("server: '", entry, "' is not [ipv6]:port"));
    }
    hp.host = std::string(entry.substr(1, close - 1));
    hp.ipv6_literal = true;
    colon = close + 1;
  } else {
    colon = entry.rfind(':');
    if (colon == absl::string_view::npos || colon == 0) {
      return absl::InvalidArgumentError(absl::StrCat("server: '", entry, "' is not host:port"));
    }
    hp.host = std::string(entry.substr(0, colon));
  }
  hp.port = std::string(entry.substr(colon + 1));
  int port = 0;
  if (!absl::SimpleAtoi(hp.port, &port) || port < 1 || port > 65535) {
    return absl::InvalidArgumentError(absl::StrCat("server: '", entry, "' has no valid port"));
  }
  return hp;
}

// IPv4 and IPv6 addresses of `host`, in resolver order without duplicates.
absl::Status Resolve(const std::string& host, std::vector<std::string>* v4,
                     std::vector<std::string>* v6) {
  addrinfo hints{};
  hints.ai_family = AF_UNSPEC;
  hints.ai_socktype = SOCK_STREAM;
  addrinfo* result = nullptr;
  if (const int rc = getaddrinfo(host.c_str(), nullptr, &hints, &result); rc != 0) {
    return absl::InvalidArgumentError(
        absl::StrCat("server: cannot resolve '", host, "': ", gai_strerror(rc)));
  }
  std::set<std::string> seen;
  for (addrinfo* ai = result; ai != nullptr; ai = ai->ai_next) {
    char buf[INET6_ADDRSTRLEN] = {};
    if (ai->ai_family == AF_INET) {
      inet_ntop(AF_INET, &reinterpret_cast<sockaddr_in*>(ai->ai_addr)->sin_addr, buf, sizeof(buf));
      if (seen.insert(buf).second) v4->push_back(buf);
    } else if (ai->ai_family == AF_INET6) {
      inet_ntop(AF_INET6, &reinterpret_cast<sockaddr_in6*>(ai->ai_addr)->sin6_addr, buf,
                sizeof(buf));
      if (seen.insert(buf).second) v6->push_back(buf);
    }
  }
  freeaddrinfo(result);
  return absl::OkStatus();
}

}  // namespace

absl::StatusOr<std::string> ResolveTarget(const std::string& server) {
  std::vector<std::string> entries;
  for (absl::string_view e : absl::StrSplit(server, ',', absl::SkipWhitespace())) {
    entries.emplace_back(absl::StripAsciiWhitespace(e));
  }
  if (entries.empty()) return absl::InvalidArgumentError("server: no address given");
  if (entries.size() == 1) return entries[0];  // gRPC's resolvers handle names and URIs
  std::vector<std::string> v4, v6;
  for (const std::string& entry : entries) {
    absl::StatusOr<HostPort> hp = SplitHostPort(entry);
    if (!hp.ok()) return hp.status();
    std::vector<std::string> a4, a6;
    if (absl::Status s = Resolve(hp->host, &a4, &a6); !s.ok()) return s;
    for (const std::string& a : a4) v4.push_back(absl::StrCat(a, ":", hp->port));
    for (const std::string& a : a6) v6.push_back(absl::StrCat("[", a, "]:", hp->port));
  }
  // A gRPC address list has one scheme: prefer IPv4 when every entry has an IPv4 address.
  if (!v4.empty() && (v6.empty() || v4.size() >= entries.size())) {
    return absl::StrCat("ipv4:", absl::StrJoin(v4, ","));
  }
  if (!v6.empty()) return absl::StrCat("ipv6:", absl::StrJoin(v6, ","));
  return absl::InvalidArgumentError(absl::StrCat("server: no addresses for '", server, "'"));
}

std::string ServiceConfigJson(bool lb_health_check) {
  std::string json = R"({"loadBalancingConfig":[{"round_robin":{}}])";
  if (lb_health_check) absl::StrAppend(&json, R"(,"healthCheckConfig":{"serviceName":""})");
  absl::StrAppend(&json, "}");
  return json;
}

absl::StatusOr<std::shared_ptr<grpc::Channel>> MakeChannel(const ChannelConfig& config) {
  absl::StatusOr<std::string> target = ResolveTarget(config.server);
  if (!target.ok()) return target.status();
  if (config.max_message_mb < 1 || config.max_message_mb > 2047) {
    return absl::InvalidArgumentError("max_message_mb: must be in 1 .. 2047");
  }
  grpc::ChannelArguments args;
  args.SetServiceConfigJSON(ServiceConfigJson(config.lb_health_check));
  const int max_bytes = config.max_message_mb << 20;
  args.SetMaxReceiveMessageSize(max_bytes);
  args.SetMaxSendMessageSize(max_bytes);
  return grpc::CreateCustomChannel(*target, grpc::InsecureChannelCredentials(), args);
}

}  // namespace symscape::client
