#include "client/channel.h"

#include <arpa/inet.h>
#include <netdb.h>
#include <sys/socket.h>

#include <cerrno>
#include <cstdio>
#include <cstring>
#include <iterator>
#include <set>

#include <grpcpp/support/client_interceptor.h>

#include "absl/strings/ascii.h"
#include "absl/strings/match.h"
#include "absl/strings/numbers.h"
#include "absl/strings/str_cat.h"
#include "absl/strings/str_join.h"
#include "absl/strings/str_split.h"
#include "absl/strings/strip.h"
#include "symscape/small_file.h"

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

// Adds the authorization header to every call made on the channel: unary, streaming, and the
// calls of every command, without each of them having to remember it. The header travels in
// the call's initial metadata only; it is never logged.
class BearerTokenInterceptor final : public grpc::experimental::Interceptor {
 public:
  explicit BearerTokenInterceptor(std::shared_ptr<const std::string> header)
      : header_(std::move(header)) {}
  void Intercept(grpc::experimental::InterceptorBatchMethods* methods) override {
    if (methods->QueryInterceptionHookPoint(
            grpc::experimental::InterceptionHookPoints::PRE_SEND_INITIAL_METADATA)) {
      methods->GetSendInitialMetadata()->emplace("authorization", *header_);
    }
    methods->Proceed();
  }

 private:
  std::shared_ptr<const std::string> header_;
};

class BearerTokenInterceptorFactory final
    : public grpc::experimental::ClientInterceptorFactoryInterface {
 public:
  explicit BearerTokenInterceptorFactory(std::shared_ptr<const std::string> header)
      : header_(std::move(header)) {}
  grpc::experimental::Interceptor* CreateClientInterceptor(
      grpc::experimental::ClientRpcInfo* /*info*/) override {
    return new BearerTokenInterceptor(header_);
  }

 private:
  std::shared_ptr<const std::string> header_;
};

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

std::string ServiceConfigJson(bool lb_health_check, int max_attempts) {
  std::string json = R"({"loadBalancingConfig":[{"round_robin":{}}])";
  if (lb_health_check) absl::StrAppend(&json, R"(,"healthCheckConfig":{"serviceName":""})");
  if (max_attempts > 1) {
    // gRFC A6 retries. Every method listed is a pure function of its request (a fit, a synthesis,
    // the model's description, a benchmark), so running it twice is harmless. UNAVAILABLE means
    // "this replica could not take the call" (gone, draining, unreachable). CANCELLED from the
    // server means the same thing here: gRPC's core ends a call that reaches a server after its
    // Shutdown() began (before the client has read the GOAWAY) with CANCELLED, never handing it
    // to the service (grpc/grpc#41785), and a replica whose shutdown grace ran out cancels what
    // it still runs; symscape's service sends CANCELLED for nothing else. The client's own
    // cancellations and deadlines are never retried. RESOURCE_EXHAUSTED (queue full) is left to
    // the caller, retrying it would only add load.
    // A streaming call is committed at its first response, so FitStream is retried only before
    // any progress arrived; Animate carries its own resume logic (client/animate.cc).
    absl::StrAppend(&json, R"(,"methodConfig":[{"name":[)");
    const char* methods[] = {"GetModelInfo", "Fit", "FitStream", "Synthesize", "Benchmark"};
    for (size_t i = 0; i < std::size(methods); ++i) {
      absl::StrAppend(&json, i > 0 ? "," : "", R"({"service":"symscape.v1.BodyModelService",)",
                      R"("method":")", methods[i], R"("})");
    }
    absl::StrAppend(&json, R"(],"retryPolicy":{"maxAttempts":)", max_attempts,
                    R"(,"initialBackoff":"0.1s","maxBackoff":"1s","backoffMultiplier":2,)",
                    R"("retryableStatusCodes":["UNAVAILABLE","CANCELLED"]}}])");
  }
  absl::StrAppend(&json, "}");
  return json;
}

absl::StatusOr<std::shared_ptr<grpc::Channel>> MakeChannel(const ChannelConfig& config) {
  absl::StatusOr<std::string> target = ResolveTarget(config.server);
  if (!target.ok()) return target.status();
  if (config.max_message_mb < 1 || config.max_message_mb > 2047) {
    return absl::InvalidArgumentError("max_message_mb: must be in 1 .. 2047");
  }
  if (config.max_attempts < 1 || config.max_attempts > 5) {
    return absl::InvalidArgumentError(
        absl::StrCat("max_attempts: ", config.max_attempts, " must be in 1 .. 5"));
  }
  grpc::ChannelArguments args;
  args.SetServiceConfigJSON(ServiceConfigJson(config.lb_health_check, config.max_attempts));
  const int max_bytes = config.max_message_mb << 20;
  args.SetMaxReceiveMessageSize(max_bytes);
  args.SetMaxSendMessageSize(max_bytes);
  // gRPC keeps a call retryable only while its sent messages fit the per-call retry buffer
  // (default 256 KiB): a 200k-point scan is 2.4 MB, so without this the fits that matter most
  // would never be retried.
  args.SetInt(GRPC_ARG_PER_RPC_RETRY_BUFFER_SIZE, max_bytes);

  std::shared_ptr<grpc::ChannelCredentials> credentials = grpc::InsecureChannelCredentials();
  if (config.tls || !config.tls_ca_file.empty()) {
    grpc::SslCredentialsOptions ssl;  // empty roots: gRPC's default (system) roots
    if (!config.tls_ca_file.empty()) {
      absl::StatusOr<std::string> roots = ReadSmallFile("tls-ca", config.tls_ca_file, 4 << 20);
      if (!roots.ok()) return roots.status();
      if (!absl::StrContains(*roots, "-----BEGIN CERTIFICATE-----")) {
        return absl::InvalidArgumentError(
            absl::StrCat("tls-ca '", config.tls_ca_file, "': no PEM certificate in it"));
      }
      ssl.pem_root_certs = *std::move(roots);
    }
    credentials = grpc::SslCredentials(ssl);
    if (!config.tls_server_name.empty()) {
      args.SetSslTargetNameOverride(config.tls_server_name);
    }
  } else if (!config.tls_server_name.empty()) {
    return absl::InvalidArgumentError("tls_server_name: given without TLS (--tls or --tls-ca)");
  }

  std::vector<std::unique_ptr<grpc::experimental::ClientInterceptorFactoryInterface>> interceptors;
  if (!config.auth_token_file.empty()) {
    absl::StatusOr<std::string> token = ReadTokenFile(config.auth_token_file);
    if (!token.ok()) return token.status();
    interceptors.push_back(std::make_unique<BearerTokenInterceptorFactory>(
        std::make_shared<const std::string>(absl::StrCat("Bearer ", *token))));
  }
  return grpc::experimental::CreateCustomChannelWithInterceptors(*target, credentials, args,
                                                                 std::move(interceptors));
}

}  // namespace symscape::client
