// The symscape gRPC server: the service, gRPC's health service, reflection, and graceful shutdown.
#ifndef SYMSCAPE_SERVER_SERVER_H_
#define SYMSCAPE_SERVER_SERVER_H_

#include <chrono>
#include <condition_variable>
#include <memory>
#include <mutex>
#include <string>

#include <grpcpp/grpcpp.h>

#include "absl/status/statusor.h"
#include "server/auth.h"
#include "server/body_model_service.h"
#include "server/server_options.h"
#include "symscape/body_model.h"

namespace symscape::server {

// Health service names reported SERVING while the server accepts calls.
inline constexpr char kServiceName[] = "symscape.v1.BodyModelService";

class Server {
 public:
  // Starts serving `model` (already loaded and validated) on options.listen_address; an empty
  // address serves in-process channels only. With options.tls_cert_file/tls_key_file the port
  // speaks TLS only; with options.auth_token_file BodyModelService calls need the bearer token.
  // InvalidArgument for bad options, NotFound/PermissionDenied/InvalidArgument naming the TLS or
  // token file that cannot be read or used, Unavailable when the address cannot be bound.
  static absl::StatusOr<std::unique_ptr<Server>> Start(std::shared_ptr<const BodyModel> model,
                                                       const ServerOptions& options,
                                                       FitFunction fit = nullptr);
  ~Server();  // Shutdown(0) if still running

  // The bound port (useful with port 0); 0 for in-process only.
  int port() const { return port_; }
  std::shared_ptr<grpc::Channel> InProcessChannel(const grpc::ChannelArguments& args = {});
  BodyModelServiceImpl& service() { return *service_; }
  // Calls rejected for a missing or wrong token (0 without a token).
  uint64_t unauthenticated_calls() const {
    return authenticated_ != nullptr ? authenticated_->rejected() : 0;
  }

  // Graceful stop: health NOT_SERVING; for `drain` new calls are still served (so that calls
  // racing the health change, before clients and balancers have seen it, are not lost); then new
  // calls are refused (UNAVAILABLE, which clients retry elsewhere) and in-flight calls get
  // `grace` to finish and are cancelled after it; then the workers stop. A call that arrives
  // after gRPC's own shutdown has begun (right after the refusals start) never reaches the
  // service: gRPC's core ends it CANCELLED, which symscape-client retries as well. Thread-safe
  // and idempotent; blocks until done. Never call it from a signal handler.
  void Shutdown(std::chrono::duration<double> grace,
                std::chrono::duration<double> drain = std::chrono::duration<double>(0));
  // Blocks until Shutdown() has completed (on any thread).
  void Wait();

 private:
  Server() = default;

  std::unique_ptr<BodyModelServiceImpl> service_;
  std::unique_ptr<AuthenticatedService> authenticated_;  // registered instead when a token is set
  std::unique_ptr<grpc::Server> grpc_server_;
  int port_ = 0;
  std::mutex mu_;
  std::condition_variable cv_;
  bool shutting_down_ = false;
  bool stopped_ = false;
};

}  // namespace symscape::server

#endif  // SYMSCAPE_SERVER_SERVER_H_
