// TLS and bearer tokens: certificates made by the test with the openssl CLI in a temp dir, a
// loopback server on the toy model, and the client library's channel.
#include "server/auth.h"

#include <unistd.h>

#include <cstdlib>
#include <filesystem>
#include <fstream>

#include <gmock/gmock.h>
#include <google/protobuf/descriptor.h>
#include <gtest/gtest.h>
#include <spdlog/sinks/ringbuffer_sink.h>
#include <spdlog/spdlog.h>

#include "absl/strings/match.h"
#include "absl/strings/str_cat.h"
#include "client/animate.h"
#include "client/body_model_client.h"
#include "client/channel.h"
#include "server/server.h"
#include "symscape/small_file.h"
#include "test_server.h"

namespace symscape::server {
namespace {

namespace fs = std::filesystem;
using ::testing::HasSubstr;
using ::testing::Not;

constexpr char kToken[] = "s3cr3t-T0ken_for.tests~1";

void WriteFile(const fs::path& path, const std::string& contents) {
  std::ofstream out(path, std::ios::binary | std::ios::trunc);
  out << contents;
}

// A temp dir with two unrelated self-signed certificates (EC P-256, valid for one day, SAN
// DNS:symscape.test and IP:127.0.0.1) and a token file, made once for the whole suite.
class Credentials {
 public:
  static const Credentials& Get() {
    static const Credentials* credentials = new Credentials();
    return *credentials;
  }
  bool ok() const { return ok_; }
  fs::path dir;
  std::string cert, key, other_cert, other_key, token_file, wrong_token_file;

 private:
  Credentials() {
    char pattern[] = "/tmp/symscape-auth-test.XXXXXX";
    const char* made = mkdtemp(pattern);
    if (made == nullptr) return;
    dir = made;
    cert = (dir / "server.crt").string();
    key = (dir / "server.key").string();
    other_cert = (dir / "other.crt").string();
    other_key = (dir / "other.key").string();
    token_file = (dir / "token").string();
    wrong_token_file = (dir / "wrong-token").string();
    ok_ = MakeCert(cert, key, "symscape-test") && MakeCert(other_cert, other_key, "other-test");
    WriteFile(token_file, absl::StrCat(kToken, "\n"));
    WriteFile(wrong_token_file, "not-the-token\n");
  }
  bool MakeCert(const std::string& cert_path, const std::string& key_path, const char* cn) {
    const std::string command = absl::StrCat(
        "openssl req -x509 -newkey ec -pkeyopt ec_paramgen_curve:prime256v1 -nodes -days 1 "
        "-subj /CN=",
        cn, " -addext subjectAltName=DNS:symscape.test,IP:127.0.0.1 -keyout '", key_path,
        "' -out '", cert_path, "' >'", (dir / "openssl.log").string(), "' 2>&1");
    return std::system(command.c_str()) == 0 && fs::exists(cert_path) && fs::exists(key_path);
  }
  bool ok_ = false;
};

class AuthTest : public ::testing::Test {
 protected:
  void SetUp() override {
    ASSERT_TRUE(Credentials::Get().ok())
        << "openssl could not make test certificates; see " << Credentials::Get().dir;
  }
  const Credentials& creds() { return Credentials::Get(); }

  std::unique_ptr<Server> Start(const ServerOptions& options) {
    absl::StatusOr<std::unique_ptr<Server>> s = Server::Start(ToyModel(), options);
    EXPECT_TRUE(s.ok()) << s.status();
    return s.ok() ? std::move(*s) : nullptr;
  }
  ServerOptions TlsOptions() {
    ServerOptions options = TestOptions("127.0.0.1:0");
    options.tls_cert_file = creds().cert;
    options.tls_key_file = creds().key;
    return options;
  }
  client::ChannelConfig Config(const Server& server) {
    client::ChannelConfig config;
    config.server = absl::StrCat("127.0.0.1:", server.port());
    config.lb_health_check = false;
    config.max_attempts = 1;  // failures below must be seen at once, not retried
    return config;
  }
  client::BodyModelClient Connect(const client::ChannelConfig& config) {
    absl::StatusOr<std::shared_ptr<grpc::Channel>> channel = client::MakeChannel(config);
    EXPECT_TRUE(channel.ok()) << channel.status();
    return client::BodyModelClient(*channel);
  }
};

TEST_F(AuthTest, TlsRoundTripWithTheServersCertificateAsRoot) {
  std::unique_ptr<Server> server = Start(TlsOptions());
  ASSERT_NE(server, nullptr);
  client::ChannelConfig config = Config(*server);
  config.tls_ca_file = creds().cert;
  config.tls_server_name = "symscape.test";
  client::BodyModelClient client = Connect(config);
  absl::StatusOr<grpc::health::v1::HealthCheckResponse::ServingStatus> health =
      client.Health("", 10);
  ASSERT_TRUE(health.ok()) << health.status();
  EXPECT_EQ(*health, grpc::health::v1::HealthCheckResponse::SERVING);
  absl::StatusOr<v1::GetModelInfoResponse> info = client.GetModelInfo(10);
  ASSERT_TRUE(info.ok()) << info.status();
  EXPECT_EQ(info->num_vertices(), ToyModel()->num_vertices());

  // The IP SAN matches too, without a name override.
  config.tls_server_name.clear();
  client::BodyModelClient by_ip = Connect(config);
  EXPECT_TRUE(by_ip.GetModelInfo(10).ok());
}

TEST_F(AuthTest, WrongCaOrPlaintextAgainstTlsIsUnavailable) {
  std::unique_ptr<Server> server = Start(TlsOptions());
  ASSERT_NE(server, nullptr);
  client::ChannelConfig config = Config(*server);
  config.tls_ca_file = creds().other_cert;
  config.tls_server_name = "symscape.test";
  absl::StatusOr<v1::GetModelInfoResponse> info = Connect(config).GetModelInfo(10);
  ASSERT_FALSE(info.ok());
  EXPECT_EQ(info.status().code(), absl::StatusCode::kUnavailable) << info.status();
  // gRPC's message names the failed handshake; the certificate check is what failed.
  EXPECT_THAT(std::string(info.status().message()), HasSubstr("andshake")) << info.status();

  client::ChannelConfig plaintext = Config(*server);
  absl::StatusOr<v1::GetModelInfoResponse> plain = Connect(plaintext).GetModelInfo(10);
  ASSERT_FALSE(plain.ok());
  EXPECT_EQ(plain.status().code(), absl::StatusCode::kUnavailable) << plain.status();
}

TEST_F(AuthTest, BadTlsFilesStopTheStartNamingTheFile) {
  ServerOptions options = TlsOptions();
  options.tls_key_file = creds().other_key;  // a valid key, but another certificate's
  absl::StatusOr<std::unique_ptr<Server>> mismatched = Server::Start(ToyModel(), options);
  ASSERT_FALSE(mismatched.ok());
  EXPECT_EQ(mismatched.status().code(), absl::StatusCode::kInvalidArgument);
  EXPECT_THAT(std::string(mismatched.status().message()), HasSubstr(creds().other_key));
  EXPECT_THAT(std::string(mismatched.status().message()), HasSubstr("not the private key"));

  options = TlsOptions();
  options.tls_cert_file = (creds().dir / "missing.crt").string();
  absl::StatusOr<std::unique_ptr<Server>> missing = Server::Start(ToyModel(), options);
  ASSERT_FALSE(missing.ok());
  EXPECT_EQ(missing.status().code(), absl::StatusCode::kNotFound);
  EXPECT_THAT(std::string(missing.status().message()), HasSubstr("missing.crt"));

  options = TlsOptions();
  options.tls_cert_file = creds().token_file;  // readable, not PEM
  absl::StatusOr<std::unique_ptr<Server>> not_pem = Server::Start(ToyModel(), options);
  ASSERT_FALSE(not_pem.ok());
  EXPECT_EQ(not_pem.status().code(), absl::StatusCode::kInvalidArgument);
  EXPECT_THAT(std::string(not_pem.status().message()), HasSubstr("not a PEM certificate"));

  options = TlsOptions();
  options.tls_key_file.clear();
  absl::StatusOr<std::unique_ptr<Server>> half = Server::Start(ToyModel(), options);
  ASSERT_FALSE(half.ok());
  EXPECT_THAT(std::string(half.status().message()), HasSubstr("needs both"));

  client::ChannelConfig config;
  config.tls_ca_file = creds().token_file;
  absl::StatusOr<std::shared_ptr<grpc::Channel>> channel = client::MakeChannel(config);
  ASSERT_FALSE(channel.ok());
  EXPECT_THAT(std::string(channel.status().message()), HasSubstr("no PEM certificate"));
}

TEST(TokenFileTest, ReadsOneLineAndRejectsWhatCannotBeAHeader) {
  char pattern[] = "/tmp/symscape-token-test.XXXXXX";
  ASSERT_NE(mkdtemp(pattern), nullptr);
  const fs::path dir = pattern;
  WriteFile(dir / "ok", "  abc.DEF-123\r\n");
  WriteFile(dir / "empty", " \n");
  WriteFile(dir / "space", "two words\n");
  WriteFile(dir / "long", std::string(5000, 'x'));
  absl::StatusOr<std::string> ok = ReadTokenFile((dir / "ok").string());
  ASSERT_TRUE(ok.ok()) << ok.status();
  EXPECT_EQ(*ok, "abc.DEF-123");
  for (const char* bad : {"empty", "space", "long", "absent"}) {
    const std::string path = (dir / bad).string();
    absl::StatusOr<std::string> token = ReadTokenFile(path);
    ASSERT_FALSE(token.ok()) << bad;
    EXPECT_THAT(std::string(token.status().message()), HasSubstr(path));
    // The contents are never quoted back.
    EXPECT_THAT(std::string(token.status().message()), Not(HasSubstr("two words")));
  }
  fs::remove_all(dir);
}

TEST(BearerTokenCheckerTest, AcceptsOnlyTheExactToken) {
  const BearerTokenChecker checker("abc");
  using Metadata = std::multimap<grpc::string_ref, grpc::string_ref>;
  auto check = [&](std::vector<std::string> values) {
    Metadata metadata;
    metadata.emplace("other", "Bearer abc");
    for (const std::string& v : values) metadata.emplace("authorization", v);
    return checker.Check(metadata);
  };
  // string_refs in the map point into these literals, which outlive each call.
  EXPECT_TRUE(check({"Bearer abc"}).ok());
  EXPECT_TRUE(check({"bearer abc"}).ok());
  EXPECT_EQ(check({}).error_code(), grpc::StatusCode::UNAUTHENTICATED);
  EXPECT_THAT(check({}).error_message(), HasSubstr("authorization"));
  EXPECT_EQ(check({"Bearer abd"}).error_message(), "invalid bearer token");
  EXPECT_EQ(check({"Bearer abcd"}).error_code(), grpc::StatusCode::UNAUTHENTICATED);
  EXPECT_EQ(check({"Bearer ab"}).error_code(), grpc::StatusCode::UNAUTHENTICATED);
  EXPECT_EQ(check({"Bearer "}).error_code(), grpc::StatusCode::UNAUTHENTICATED);
  EXPECT_THAT(check({"Basic abc"}).error_message(), HasSubstr("not 'Bearer <token>'"));
  EXPECT_THAT(check({"abc"}).error_message(), HasSubstr("not 'Bearer <token>'"));
  EXPECT_THAT(check({"Bearer abc", "Bearer abc"}).error_message(), HasSubstr("more than one"));
}

TEST_F(AuthTest, TokenRightIsOkWrongOrMissingIsUnauthenticatedHealthIsOpen) {
  // Capture every log line of the test's server: none may contain a token.
  auto sink = std::make_shared<spdlog::sinks::ringbuffer_sink_mt>(1000);
  auto previous = spdlog::default_logger();
  auto logger = std::make_shared<spdlog::logger>("capture", sink);
  logger->set_level(spdlog::level::trace);
  spdlog::set_default_logger(logger);

  ServerOptions options = TestOptions("127.0.0.1:0");
  options.auth_token_file = creds().token_file;
  std::unique_ptr<Server> server = Start(options);
  ASSERT_NE(server, nullptr);

  client::ChannelConfig config = Config(*server);
  config.auth_token_file = creds().token_file;
  client::BodyModelClient right = Connect(config);
  absl::StatusOr<v1::GetModelInfoResponse> info = right.GetModelInfo(10);
  ASSERT_TRUE(info.ok()) << info.status();
  v1::SynthesizeRequest synth;
  EXPECT_TRUE(right.Synthesize(synth, 10).ok());
  // A stream carries the token too (the interceptor adds it to every call).
  client::AnimateConfig animate;
  animate.frames = 3;
  absl::StatusOr<client::AnimateReport> report =
      client::RunAnimate(right, animate, client::BuiltInPoses(*info, 30));
  ASSERT_TRUE(report.ok()) << report.status();
  EXPECT_EQ(report->frames, 3);

  config.auth_token_file = creds().wrong_token_file;
  client::BodyModelClient wrong = Connect(config);
  absl::StatusOr<v1::GetModelInfoResponse> denied = wrong.GetModelInfo(10);
  ASSERT_FALSE(denied.ok());
  EXPECT_EQ(denied.status().code(), absl::StatusCode::kUnauthenticated);
  EXPECT_EQ(denied.status().message(), "invalid bearer token");

  config.auth_token_file.clear();
  client::BodyModelClient none = Connect(config);
  absl::StatusOr<v1::GetModelInfoResponse> missing = none.GetModelInfo(10);
  ASSERT_FALSE(missing.ok());
  EXPECT_EQ(missing.status().code(), absl::StatusCode::kUnauthenticated);
  EXPECT_THAT(std::string(missing.status().message()), HasSubstr("Bearer"));
  // Probes carry no token: health stays open.
  absl::StatusOr<grpc::health::v1::HealthCheckResponse::ServingStatus> health = none.Health("", 10);
  ASSERT_TRUE(health.ok()) << health.status();
  EXPECT_EQ(*health, grpc::health::v1::HealthCheckResponse::SERVING);
  absl::StatusOr<client::AnimateReport> stream =
      client::RunAnimate(none, animate, client::BuiltInPoses(*info, 30));
  ASSERT_FALSE(stream.ok());
  EXPECT_EQ(stream.status().code(), absl::StatusCode::kUnauthenticated);

  // Every method of the service is behind the token. AuthenticatedService forwards exactly these
  // six; an rpc added to the proto must be added there and here (until then it would answer
  // UNIMPLEMENTED, never serve unauthenticated).
  const google::protobuf::ServiceDescriptor* service =
      google::protobuf::DescriptorPool::generated_pool()->FindServiceByName(kServiceName);
  ASSERT_NE(service, nullptr);
  EXPECT_EQ(service->method_count(), 6) << "a new rpc: forward it in AuthenticatedService";
  v1::BodyModelService::Stub& stub = none.stub();
  auto expect_unauthenticated = [](const grpc::Status& status, const char* method) {
    EXPECT_EQ(status.error_code(), grpc::StatusCode::UNAUTHENTICATED)
        << method << ": " << status.error_message();
  };
  {
    grpc::ClientContext c;
    v1::FitResponse r;
    expect_unauthenticated(stub.Fit(&c, ToyFitRequest(100, 1), &r), "Fit");
  }
  {
    grpc::ClientContext c;
    auto reader = stub.FitStream(&c, ToyFitRequest(100, 1));
    v1::FitStreamResponse r;
    while (reader->Read(&r)) {
    }
    expect_unauthenticated(reader->Finish(), "FitStream");
  }
  {
    grpc::ClientContext c;
    v1::BenchmarkRequest q;
    v1::BenchmarkResponse r;
    expect_unauthenticated(stub.Benchmark(&c, q, &r), "Benchmark");
  }
  {
    grpc::ClientContext c;
    v1::SynthesizeResponse r;
    expect_unauthenticated(stub.Synthesize(&c, synth, &r), "Synthesize");
  }
  EXPECT_GE(server->unauthenticated_calls(), 7u);
  EXPECT_EQ(server->service().calls(), 3u) << "rejected calls reached the service";

  server.reset();
  spdlog::set_default_logger(previous);
  std::vector<std::string> lines = sink->last_formatted();
  EXPECT_FALSE(lines.empty());
  bool logged_rejection = false;
  for (const std::string& line : lines) {
    EXPECT_THAT(line, Not(HasSubstr(kToken)));
    EXPECT_THAT(line, Not(HasSubstr("not-the-token")));
    logged_rejection = logged_rejection || absl::StrContains(line, "UNAUTHENTICATED");
  }
  EXPECT_TRUE(logged_rejection);
}

}  // namespace
}  // namespace symscape::server
