#include "server/server.h"

#include <thread>

#include <grpcpp/ext/proto_server_reflection_plugin.h>
#include <grpcpp/health_check_service_interface.h>
#include <spdlog/spdlog.h>

#include "absl/strings/str_cat.h"
#include "symscape/small_file.h"
#include "symscape/status_macros.h"

namespace symscape::server {

absl::StatusOr<std::unique_ptr<Server>> Server::Start(std::shared_ptr<const BodyModel> model,
                                                      const ServerOptions& options,
                                                      FitFunction fit) {
  if (model == nullptr) return absl::InvalidArgumentError("model: is null");
  SYMSCAPE_RETURN_IF_ERROR(options.Validate());
  // Files first: a bad certificate or token file must stop the start with its name, before any
  // worker thread exists.
  std::shared_ptr<grpc::ServerCredentials> credentials = grpc::InsecureServerCredentials();
  if (!options.tls_cert_file.empty()) {
    SYMSCAPE_ASSIGN_OR_RETURN(TlsKeyPair pair,
                              LoadTlsKeyPair(options.tls_cert_file, options.tls_key_file));
    grpc::SslServerCredentialsOptions ssl;
    ssl.pem_key_cert_pairs.push_back(
        {std::move(pair.private_key_pem), std::move(pair.cert_chain_pem)});
    credentials = grpc::SslServerCredentials(ssl);
  }
  std::string token;
  if (!options.auth_token_file.empty()) {
    SYMSCAPE_ASSIGN_OR_RETURN(token, ReadTokenFile(options.auth_token_file));
  }
  std::unique_ptr<Server> server(new Server());
  server->service_ =
      std::make_unique<BodyModelServiceImpl>(std::move(model), options, std::move(fit));

  // Both are global switches that must precede the builder.
  grpc::EnableDefaultHealthCheckService(true);
  grpc::reflection::InitProtoReflectionServerBuilderPlugin();
  grpc::ServerBuilder builder;
  const int max_bytes = static_cast<int>(options.max_message_bytes);
  builder.SetMaxReceiveMessageSize(max_bytes);
  builder.SetMaxSendMessageSize(max_bytes);
  // A second server on the same port must fail to start, not silently share the port.
  builder.AddChannelArgument(GRPC_ARG_ALLOW_REUSEPORT, 0);
  if (!options.listen_address.empty()) {
    builder.AddListeningPort(options.listen_address, credentials, &server->port_);
  }
  if (!token.empty()) {
    server->authenticated_ = std::make_unique<AuthenticatedService>(server->service_.get(), token);
    builder.RegisterService(server->authenticated_.get());
  } else {
    builder.RegisterService(server->service_.get());
  }
  server->grpc_server_ = builder.BuildAndStart();
  if (server->grpc_server_ == nullptr || (!options.listen_address.empty() && server->port_ == 0)) {
    server->service_->ShutdownWorkers();
    return absl::UnavailableError(
        absl::StrCat("cannot listen on ", options.listen_address, " (address in use or invalid)"));
  }
  grpc::HealthCheckServiceInterface* health = server->grpc_server_->GetHealthCheckService();
  if (health != nullptr) {
    health->SetServingStatus("", true);
    health->SetServingStatus(kServiceName, true);
  }
  return server;
}

Server::~Server() { Shutdown(std::chrono::duration<double>(0)); }

std::shared_ptr<grpc::Channel> Server::InProcessChannel(const grpc::ChannelArguments& args) {
  return grpc_server_->InProcessChannel(args);
}

void Server::Shutdown(std::chrono::duration<double> grace, std::chrono::duration<double> drain) {
  {
    std::unique_lock<std::mutex> lock(mu_);
    if (shutting_down_) {
      cv_.wait(lock, [this] { return stopped_; });
      return;
    }
    shutting_down_ = true;
  }
  if (grpc_server_ == nullptr) {  // Start() failed before the server ran
    if (service_ != nullptr) service_->ShutdownWorkers();
    std::lock_guard<std::mutex> lock(mu_);
    stopped_ = true;
    cv_.notify_all();
    return;
  }
  // Readiness first, so balancers stop sending; then refuse what still arrives.
  if (grpc::HealthCheckServiceInterface* health = grpc_server_->GetHealthCheckService()) {
    health->Shutdown();
  }
  // Clients learn NOT_SERVING one health round trip later (their Watch streams) and may already
  // have picked this replica for calls in flight on the wire: serve those during the drain
  // instead of refusing them. A plain sleep: this is the shutdown thread, not a gRPC thread.
  if (drain.count() > 0) std::this_thread::sleep_for(drain);
  service_->StartDraining();
  const auto deadline = std::chrono::system_clock::now() +
                        std::chrono::duration_cast<std::chrono::system_clock::duration>(grace);
  grpc_server_->Shutdown(deadline);  // waits for in-flight calls, cancels them at the deadline
  grpc_server_->Wait();
  service_->ShutdownWorkers();
  {
    std::lock_guard<std::mutex> lock(mu_);
    stopped_ = true;
  }
  cv_.notify_all();
}

void Server::Wait() {
  std::unique_lock<std::mutex> lock(mu_);
  cv_.wait(lock, [this] { return stopped_; });
}

}  // namespace symscape::server
