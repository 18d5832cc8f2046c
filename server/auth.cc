#include "server/auth.h"

#include <cerrno>
#include <chrono>
#include <cstdio>
#include <cstring>
#include <memory>

#include <openssl/bio.h>
#include <openssl/crypto.h>
#include <openssl/err.h>
#include <openssl/evp.h>
#include <openssl/pem.h>
#include <openssl/x509.h>
#include <spdlog/spdlog.h>

#include "absl/strings/ascii.h"
#include "absl/strings/match.h"
#include "absl/strings/str_cat.h"
#include "symscape/small_file.h"

namespace symscape::server {
namespace {

// Certificates and keys are small; anything bigger is the wrong file.
constexpr size_t kMaxPemBytes = 1 << 20;

// OpenSSL's most recent error as text (and the queue cleared), for messages.
std::string OpenSslError() {
  const unsigned long code = ERR_get_error();  // NOLINT(runtime/int): OpenSSL's type
  ERR_clear_error();
  if (code == 0) return "no details";
  char text[256];
  ERR_error_string_n(code, text, sizeof(text));
  return text;
}

struct BioFree {
  void operator()(BIO* b) const { BIO_free(b); }
};
struct X509Free {
  void operator()(X509* x) const { X509_free(x); }
};
struct PkeyFree {
  void operator()(EVP_PKEY* k) const { EVP_PKEY_free(k); }
};

std::unique_ptr<BIO, BioFree> MemoryBio(const std::string& data) {
  return std::unique_ptr<BIO, BioFree>(BIO_new_mem_buf(data.data(), static_cast<int>(data.size())));
}

std::array<unsigned char, 32> Sha256(absl::string_view data) {
  std::array<unsigned char, 32> digest{};
  unsigned int size = 0;
  // EVP_Digest cannot fail for SHA-256 on a memory buffer short of allocation failure; then the
  // digest stays zero and (being no token's digest in practice) matches nothing real.
  EVP_Digest(data.data(), data.size(), digest.data(), &size, EVP_sha256(), nullptr);
  return digest;
}

// Finishes at once with `status`: the rejection of a streaming call.
class RejectedWriter final : public grpc::ServerWriteReactor<v1::FitStreamResponse> {
 public:
  explicit RejectedWriter(const grpc::Status& status) { Finish(status); }
  void OnDone() override { delete this; }
};
class RejectedBidi final : public grpc::ServerBidiReactor<v1::AnimateRequest, v1::AnimateResponse> {
 public:
  explicit RejectedBidi(const grpc::Status& status) { Finish(status); }
  void OnDone() override { delete this; }
};

grpc::ServerUnaryReactor* RejectUnary(grpc::CallbackServerContext* context,
                                      const grpc::Status& status) {
  grpc::ServerUnaryReactor* reactor = context->DefaultReactor();
  reactor->Finish(status);
  return reactor;
}

}  // namespace

absl::StatusOr<TlsKeyPair> LoadTlsKeyPair(const std::string& cert_file,
                                          const std::string& key_file) {
  absl::StatusOr<std::string> cert = ReadSmallFile("tls-cert", cert_file, kMaxPemBytes);
  if (!cert.ok()) return cert.status();
  absl::StatusOr<std::string> key = ReadSmallFile("tls-key", key_file, kMaxPemBytes);
  if (!key.ok()) return key.status();

  ERR_clear_error();
  std::unique_ptr<BIO, BioFree> cert_bio = MemoryBio(*cert);
  std::unique_ptr<X509, X509Free> leaf(
      cert_bio ? PEM_read_bio_X509(cert_bio.get(), nullptr, nullptr, nullptr) : nullptr);
  if (leaf == nullptr) {
    return absl::InvalidArgumentError(
        absl::StrCat("tls-cert '", cert_file, "': not a PEM certificate (", OpenSslError(), ")"));
  }
  // An empty passphrase callback: an encrypted key fails here instead of prompting on a tty.
  std::unique_ptr<BIO, BioFree> key_bio = MemoryBio(*key);
  pem_password_cb* no_passphrase = [](char*, int, int, void*) { return 0; };
  std::unique_ptr<EVP_PKEY, PkeyFree> pkey(
      key_bio ? PEM_read_bio_PrivateKey(key_bio.get(), nullptr, no_passphrase, nullptr) : nullptr);
  if (pkey == nullptr) {
    return absl::InvalidArgumentError(absl::StrCat(
        "tls-key '", key_file, "': not an unencrypted PEM private key (", OpenSslError(), ")"));
  }
  if (X509_check_private_key(leaf.get(), pkey.get()) != 1) {
    ERR_clear_error();
    return absl::InvalidArgumentError(absl::StrCat("tls-key '", key_file,
                                                   "' is not the private key of the certificate "
                                                   "in tls-cert '",
                                                   cert_file, "'"));
  }
  if (X509_cmp_current_time(X509_get0_notAfter(leaf.get())) < 0) {
    return absl::InvalidArgumentError(
        absl::StrCat("tls-cert '", cert_file, "': the certificate has expired"));
  }
  return TlsKeyPair{*std::move(cert), *std::move(key)};
}

BearerTokenChecker::BearerTokenChecker(absl::string_view token) : digest_(Sha256(token)) {}

grpc::Status BearerTokenChecker::Check(
    const std::multimap<grpc::string_ref, grpc::string_ref>& metadata) const {
  const auto [begin, end] = metadata.equal_range("authorization");
  if (begin == end) {
    return grpc::Status(grpc::StatusCode::UNAUTHENTICATED,
                        "this server requires 'authorization: Bearer <token>' call metadata "
                        "(symscape-client --auth-token-file FILE)");
  }
  if (std::next(begin) != end) {
    return grpc::Status(grpc::StatusCode::UNAUTHENTICATED,
                        "more than one 'authorization' metadata entry");
  }
  const absl::string_view value(begin->second.data(), begin->second.size());
  // RFC 6750 section 2.1: the scheme name is case-insensitive.
  constexpr absl::string_view kScheme = "bearer ";
  if (value.size() <= kScheme.size() ||
      !absl::EqualsIgnoreCase(value.substr(0, kScheme.size()), kScheme)) {
    return grpc::Status(grpc::StatusCode::UNAUTHENTICATED,
                        "'authorization' metadata is not 'Bearer <token>'");
  }
  const std::array<unsigned char, 32> presented =
      Sha256(absl::StripLeadingAsciiWhitespace(value.substr(kScheme.size())));
  if (CRYPTO_memcmp(presented.data(), digest_.data(), digest_.size()) != 0) {
    return grpc::Status(grpc::StatusCode::UNAUTHENTICATED, "invalid bearer token");
  }
  return grpc::Status::OK;
}

AuthenticatedService::AuthenticatedService(BodyModelServiceImpl* impl, absl::string_view token)
    : impl_(impl), checker_(token) {}

grpc::Status AuthenticatedService::Authenticate(grpc::CallbackServerContext* context,
                                                const char* method) {
  grpc::Status status = checker_.Check(context->client_metadata());
  if (status.ok()) return status;
  rejected_.fetch_add(1);
  // A client retrying a wrong token, or a scanner, must not flood the log: one line per second,
  // counting the ones left out. The line never includes what the client sent.
  const int64_t now_ns = std::chrono::duration_cast<std::chrono::nanoseconds>(
                             std::chrono::steady_clock::now().time_since_epoch())
                             .count();
  int64_t last = last_log_ns_.load();
  if (now_ns - last >= 1'000'000'000 && last_log_ns_.compare_exchange_strong(last, now_ns)) {
    spdlog::warn("method={} peer={} status=UNAUTHENTICATED error=\"{}\" (+{} rejected unlogged)",
                 method, context->peer(), status.error_message(), unlogged_.exchange(0));
  } else {
    unlogged_.fetch_add(1);
  }
  return status;
}

grpc::ServerUnaryReactor* AuthenticatedService::GetModelInfo(grpc::CallbackServerContext* context,
                                                             const v1::GetModelInfoRequest* request,
                                                             v1::GetModelInfoResponse* response) {
  if (grpc::Status s = Authenticate(context, "GetModelInfo"); !s.ok()) {
    return RejectUnary(context, s);
  }
  return impl_->GetModelInfo(context, request, response);
}

grpc::ServerUnaryReactor* AuthenticatedService::Fit(grpc::CallbackServerContext* context,
                                                    const v1::FitRequest* request,
                                                    v1::FitResponse* response) {
  if (grpc::Status s = Authenticate(context, "Fit"); !s.ok()) return RejectUnary(context, s);
  return impl_->Fit(context, request, response);
}

grpc::ServerWriteReactor<v1::FitStreamResponse>* AuthenticatedService::FitStream(
    grpc::CallbackServerContext* context, const v1::FitRequest* request) {
  if (grpc::Status s = Authenticate(context, "FitStream"); !s.ok()) return new RejectedWriter(s);
  return impl_->FitStream(context, request);
}

grpc::ServerUnaryReactor* AuthenticatedService::Synthesize(grpc::CallbackServerContext* context,
                                                           const v1::SynthesizeRequest* request,
                                                           v1::SynthesizeResponse* response) {
  if (grpc::Status s = Authenticate(context, "Synthesize"); !s.ok()) {
    return RejectUnary(context, s);
  }
  return impl_->Synthesize(context, request, response);
}

grpc::ServerBidiReactor<v1::AnimateRequest, v1::AnimateResponse>* AuthenticatedService::Animate(
    grpc::CallbackServerContext* context) {
  if (grpc::Status s = Authenticate(context, "Animate"); !s.ok()) return new RejectedBidi(s);
  return impl_->Animate(context);
}

grpc::ServerUnaryReactor* AuthenticatedService::Benchmark(grpc::CallbackServerContext* context,
                                                          const v1::BenchmarkRequest* request,
                                                          v1::BenchmarkResponse* response) {
  if (grpc::Status s = Authenticate(context, "Benchmark"); !s.ok()) {
    return RejectUnary(context, s);
  }
  return impl_->Benchmark(context, request, response);
}

}  // namespace symscape::server
