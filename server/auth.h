// Transport security of the server: the TLS key pair, and bearer-token authentication of
// symscape.v1.BodyModelService calls.
#ifndef SYMSCAPE_SERVER_AUTH_H_
#define SYMSCAPE_SERVER_AUTH_H_

#include <array>
#include <atomic>
#include <cstdint>
#include <map>
#include <string>

#include <grpcpp/grpcpp.h>

#include "absl/status/statusor.h"
#include "absl/strings/string_view.h"
#include "server/body_model_service.h"
#include "symscape/v1/body_model_service.grpc.pb.h"

namespace symscape::server {

// A PEM certificate chain and its private key, both checked to parse and to belong together.
struct TlsKeyPair {
  std::string cert_chain_pem;
  std::string private_key_pem;
};

// Reads and checks `cert_file` (PEM certificate, chain allowed) and `key_file` (unencrypted PEM
// private key). NotFound / PermissionDenied when a file cannot be read, InvalidArgument when it
// does not parse or the key is not the certificate's; every message names the file.
absl::StatusOr<TlsKeyPair> LoadTlsKeyPair(const std::string& cert_file,
                                          const std::string& key_file);

// Checks "authorization: Bearer <token>" call metadata against one token. Only a SHA-256 digest
// of the token is kept, and digests are compared in constant time, so neither the comparison's
// timing nor a memory dump of this object reveals the token.
class BearerTokenChecker {
 public:
  explicit BearerTokenChecker(absl::string_view token);

  // OK for the right token; otherwise UNAUTHENTICATED saying what is missing or wrong (never
  // echoing what the client sent).
  grpc::Status Check(const std::multimap<grpc::string_ref, grpc::string_ref>& metadata) const;

 private:
  std::array<unsigned char, 32> digest_{};
};

// BodyModelService behind a bearer token: every call is checked on the gRPC thread (a digest and a
// comparison, no blocking) before `impl` sees it; rejected calls end UNAUTHENTICATED at once.
// An rpc added to the proto but not forwarded here answers UNIMPLEMENTED (the generated
// default), so no method can be served without the check. Health and reflection are separate
// services and stay open: probes carry no token, and reflection only describes the public API.
class AuthenticatedService final : public v1::BodyModelService::CallbackService {
 public:
  // `impl` must outlive this object.
  AuthenticatedService(BodyModelServiceImpl* impl, absl::string_view token);

  grpc::ServerUnaryReactor* GetModelInfo(grpc::CallbackServerContext* context,
                                         const v1::GetModelInfoRequest* request,
                                         v1::GetModelInfoResponse* response) override;
  grpc::ServerUnaryReactor* Fit(grpc::CallbackServerContext* context, const v1::FitRequest* request,
                                v1::FitResponse* response) override;
  grpc::ServerWriteReactor<v1::FitStreamResponse>* FitStream(
      grpc::CallbackServerContext* context, const v1::FitRequest* request) override;
  grpc::ServerUnaryReactor* Synthesize(grpc::CallbackServerContext* context,
                                       const v1::SynthesizeRequest* request,
                                       v1::SynthesizeResponse* response) override;
  grpc::ServerBidiReactor<v1::AnimateRequest, v1::AnimateResponse>* Animate(
      grpc::CallbackServerContext* context) override;
  grpc::ServerUnaryReactor* Benchmark(grpc::CallbackServerContext* context,
                                      const v1::BenchmarkRequest* request,
                                      v1::BenchmarkResponse* response) override;

  // Calls rejected so far.
  uint64_t rejected() const { return rejected_.load(); }

 private:
  // OK, or the rejection (logged, rate-limited).
  grpc::Status Authenticate(grpc::CallbackServerContext* context, const char* method);

  BodyModelServiceImpl* impl_;
  BearerTokenChecker checker_;
  std::atomic<uint64_t> rejected_{0};
  std::atomic<int64_t> last_log_ns_{0};
  std::atomic<uint64_t> unlogged_{0};
};

}  // namespace symscape::server

#endif  // SYMSCAPE_SERVER_AUTH_H_
