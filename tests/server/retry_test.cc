// Client retries on UNAVAILABLE and CANCELLED and the server's drain window, over real loopback
// ports with two replicas of the toy model.
#include <atomic>
#include <thread>
#include <vector>

#include <gmock/gmock.h>
#include <grpcpp/grpcpp.h>
#include <grpcpp/health_check_service_interface.h>
#include <gtest/gtest.h>

#include "absl/strings/str_cat.h"
#include "client/animate.h"
#include "client/body_model_client.h"
#include "client/channel.h"
#include "server/server.h"
#include "test_server.h"

namespace symscape::server {
namespace {

using ::testing::HasSubstr;
using ::testing::Not;

std::unique_ptr<Server> StartLoopback() {
  absl::StatusOr<std::unique_ptr<Server>> s = Server::Start(ToyModel(), TestOptions("127.0.0.1:0"));
  EXPECT_TRUE(s.ok()) << s.status();
  return s.ok() ? std::move(*s) : nullptr;
}

client::BodyModelClient Connect(const std::vector<const Server*>& servers, int max_attempts,
                                bool lb_health_check = true) {
  client::ChannelConfig config;
  config.server.clear();
  for (const Server* s : servers) {
    absl::StrAppend(&config.server, config.server.empty() ? "" : ",", "127.0.0.1:", s->port());
  }
  config.max_attempts = max_attempts;
  config.lb_health_check = lb_health_check;
  absl::StatusOr<std::shared_ptr<grpc::Channel>> channel = client::MakeChannel(config);
  EXPECT_TRUE(channel.ok()) << channel.status();
  return client::BodyModelClient(*channel);
}

// Of `n` GetModelInfo calls through `client`, how many failed; each failure must be `expected`.
int FailedInfoCalls(client::BodyModelClient& client, int n, absl::StatusCode expected) {
  int failed = 0;
  for (int i = 0; i < n; ++i) {
    absl::StatusOr<v1::GetModelInfoResponse> info = client.GetModelInfo(10);
    if (!info.ok()) {
      EXPECT_EQ(info.status().code(), expected) << info.status();
      ++failed;
    }
  }
  return failed;
}

TEST(RetryTest, ServiceConfigHasARetryPolicyOnlyWhenAsked) {
  EXPECT_THAT(client::ServiceConfigJson(true, 1), Not(HasSubstr("retryPolicy")));
  const std::string json = client::ServiceConfigJson(true, 4);
  EXPECT_THAT(json, HasSubstr(R"("maxAttempts":4)"));
  EXPECT_THAT(json, HasSubstr(R"("retryableStatusCodes":["UNAVAILABLE","CANCELLED"])"));
  EXPECT_THAT(json, HasSubstr(R"("method":"Fit")"));
  EXPECT_THAT(json, Not(HasSubstr("Animate")));
  client::ChannelConfig config;
  config.max_attempts = 6;
  EXPECT_FALSE(client::MakeChannel(config).ok());
}

// A replica that answers UNAVAILABLE to everything while its health still says SERVING (the
// worst case: the balancer keeps picking it). With retries every call lands on the other one;
// without, about every second call fails, which shows the retries are what saves them.
TEST(RetryTest, UnavailableReplicaIsRetriedOntoAnother) {
  std::unique_ptr<Server> bad = StartLoopback();
  std::unique_ptr<Server> good = StartLoopback();
  ASSERT_TRUE(bad && good);
  bad->service().StartDraining();

  client::BodyModelClient retrying = Connect({bad.get(), good.get()}, 4);
  for (int i = 0; i < 12; ++i) {
    absl::StatusOr<v1::GetModelInfoResponse> info = retrying.GetModelInfo(10);
    EXPECT_TRUE(info.ok()) << i << ": " << info.status();
    v1::SynthesizeRequest synth;
    absl::StatusOr<v1::SynthesizeResponse> mesh = retrying.Synthesize(synth, 10);
    EXPECT_TRUE(mesh.ok()) << i << ": " << mesh.status();
  }
  // A scan bigger than gRPC's default 256 KiB retry buffer is retried as well.
  v1::FitRequest fit = ToyFitRequest(30000, 3);
  ASSERT_GT(fit.ByteSizeLong(), 300000u);
  fit.mutable_options()->set_max_iterations(2);
  fit.mutable_options()->set_time_limit_s(2);
  for (int i = 0; i < 2; ++i) {
    absl::StatusOr<v1::FitResponse> fitted = retrying.Fit(fit, 30);
    EXPECT_TRUE(fitted.ok()) << i << ": " << fitted.status();
  }
  EXPECT_GT(bad->service().calls(), 0u) << "the failing replica was never tried";

  client::BodyModelClient single_attempt = Connect({bad.get(), good.get()}, 1);
  EXPECT_GT(FailedInfoCalls(single_attempt, 12, absl::StatusCode::kUnavailable), 0);
}

// What gRPC's core answers for a call that reaches a server after grpc::Server::Shutdown() began
// (the client had not read the GOAWAY yet): the call is never handed to the service, and the
// core ends it CANCELLED ("CANCELLED", grpc/grpc#41785), although the right answer would be
// UNAVAILABLE. A replica that answers every call that way, on its health still SERVING, stands
// for it: with retries every call lands on the other replica; with one attempt, some fail.
class CancellingReplica final : public v1::BodyModelService::CallbackService {
 public:
  grpc::ServerUnaryReactor* GetModelInfo(grpc::CallbackServerContext* context,
                                         const v1::GetModelInfoRequest*,
                                         v1::GetModelInfoResponse*) override {
    calls_.fetch_add(1);
    grpc::ServerUnaryReactor* reactor = context->DefaultReactor();
    reactor->Finish(grpc::Status(grpc::StatusCode::CANCELLED, "CANCELLED"));
    return reactor;
  }
  int calls() const { return calls_.load(); }

 private:
  std::atomic<int> calls_{0};
};

TEST(RetryTest, CallsCancelledByAShuttingDownReplicaAreRetriedOntoAnother) {
  CancellingReplica cancelling;
  grpc::EnableDefaultHealthCheckService(true);  // SERVING: the balancer keeps picking it
  grpc::ServerBuilder builder;
  int port = 0;
  builder.AddListeningPort("127.0.0.1:0", grpc::InsecureServerCredentials(), &port);
  builder.RegisterService(&cancelling);
  std::unique_ptr<grpc::Server> bad = builder.BuildAndStart();
  ASSERT_TRUE(bad != nullptr && port > 0);
  std::unique_ptr<Server> good = StartLoopback();
  ASSERT_NE(good, nullptr);
  const std::string servers = absl::StrCat("127.0.0.1:", port, ",127.0.0.1:", good->port());

  client::ChannelConfig config;
  config.server = servers;
  client::BodyModelClient retrying(*client::MakeChannel(config));
  for (int i = 0; i < 12; ++i) {
    absl::StatusOr<v1::GetModelInfoResponse> info = retrying.GetModelInfo(10);
    EXPECT_TRUE(info.ok()) << i << ": " << info.status();
  }
  EXPECT_GT(cancelling.calls(), 0) << "the cancelling replica was never tried";

  config.max_attempts = 1;
  client::BodyModelClient single_attempt(*client::MakeChannel(config));
  EXPECT_GT(FailedInfoCalls(single_attempt, 12, absl::StatusCode::kCancelled), 0);
  bad->Shutdown(std::chrono::system_clock::now());
}

// Between NOT_SERVING and refusing calls, a draining server still serves what reaches it.
TEST(DrainTest, NewCallsAreServedDuringTheDrainWindowThenRefused) {
  std::unique_ptr<Server> server = StartLoopback();
  ASSERT_NE(server, nullptr);
  client::BodyModelClient direct = Connect({server.get()}, 1, /*lb_health_check=*/false);
  ASSERT_TRUE(direct.GetModelInfo(10).ok());
  const auto t0 = std::chrono::steady_clock::now();
  std::thread stopper([&] { server->Shutdown(std::chrono::seconds(5), std::chrono::seconds(2)); });
  ASSERT_TRUE(WaitFor([&] {
    absl::StatusOr<grpc::health::v1::HealthCheckResponse::ServingStatus> h = direct.Health("", 5);
    return h.ok() && *h == grpc::health::v1::HealthCheckResponse::NOT_SERVING;
  }));
  absl::StatusOr<v1::GetModelInfoResponse> during = direct.GetModelInfo(10);
  EXPECT_TRUE(during.ok()) << during.status();
  EXPECT_FALSE(server->service().draining());
  ASSERT_TRUE(WaitFor([&] { return server->service().draining(); }));
  EXPECT_GE(std::chrono::steady_clock::now() - t0, std::chrono::milliseconds(1900));
  // UNAVAILABLE from the drain flag; CANCELLED when the call races gRPC's own shutdown, which
  // starts right after the flag.
  absl::StatusOr<v1::GetModelInfoResponse> after = direct.GetModelInfo(10);
  EXPECT_TRUE(after.status().code() == absl::StatusCode::kUnavailable ||
              after.status().code() == absl::StatusCode::kCancelled)
      << after.status();
  stopper.join();
}

// Closed-loop load over two replicas while one shuts down: not one call is lost, whichever moment
// a call races the shutdown. With a drain window the clients' health watches move them away
// before the replica refuses anything; without one (0 s), calls race both the drain flag
// (UNAVAILABLE) and gRPC's own shutdown (CANCELLED from the core, for calls it never started),
// and the retry policy takes both onto the other replica.
TEST(DrainTest, AReplicaShuttingDownUnderLoadLosesNothing) {
  for (const double drain_s : {0.0, 0.5}) {
    std::unique_ptr<Server> leaving = StartLoopback();
    std::unique_ptr<Server> staying = StartLoopback();
    ASSERT_TRUE(leaving && staying);
    client::BodyModelClient client = Connect({leaving.get(), staying.get()}, 4);
    std::atomic<bool> stop{false};
    std::atomic<int> ok{0}, failed{0};
    std::vector<std::thread> workers;
    for (int w = 0; w < 4; ++w) {
      workers.emplace_back([&] {
        while (!stop.load()) {
          v1::SynthesizeRequest synth;
          absl::StatusOr<v1::SynthesizeResponse> mesh = client.Synthesize(synth, 10);
          if (mesh.ok()) {
            ok.fetch_add(1);
          } else {
            failed.fetch_add(1);
            ADD_FAILURE() << "drain " << drain_s << ": " << mesh.status();
          }
        }
      });
    }
    ASSERT_TRUE(WaitFor([&] { return leaving->service().calls() >= 10; }));
    leaving->Shutdown(std::chrono::seconds(5), std::chrono::duration<double>(drain_s));
    const int ok_at_stop = ok.load();
    ASSERT_TRUE(WaitFor([&] { return ok.load() >= ok_at_stop + 20; }));
    stop.store(true);
    for (std::thread& t : workers) t.join();
    EXPECT_EQ(failed.load(), 0) << "drain " << drain_s;
  }
}

// An Animate stream whose replica stops mid-sequence resumes on the other one: the shape is sent
// again and the frames continue in order from the first one not received.
TEST(AnimateResumeTest, AStreamBrokenByItsReplicaContinuesOnAnother) {
  std::unique_ptr<Server> a = StartLoopback();
  std::unique_ptr<Server> b = StartLoopback();
  ASSERT_TRUE(a && b);
  client::BodyModelClient client = Connect({a.get(), b.get()}, 4);
  absl::StatusOr<v1::GetModelInfoResponse> info = client.GetModelInfo(10);
  ASSERT_TRUE(info.ok()) << info.status();
  client::AnimateConfig config;
  config.frames = 60;
  config.fps = 200;
  config.window = 2;
  config.timeout_s = 30;
  std::thread stopper;
  int64_t expected_id = 0;
  Server* stopped = nullptr;
  const client::FrameSink sink = [&](const v1::AnimateFrameResult& frame, const v1::AnimateReady&) {
    EXPECT_EQ(frame.frame_id(), static_cast<uint64_t>(expected_id));
    expected_id = static_cast<int64_t>(frame.frame_id()) + 1;
    if (frame.frame_id() == 10) {
      stopped = a->service().open_streams() > 0 ? a.get() : b.get();
      // Grace 0: the stream is cancelled under the client, as at the end of a shutdown grace.
      stopper = std::thread([stopped] { stopped->Shutdown(std::chrono::seconds(0)); });
    }
    return absl::OkStatus();
  };
  absl::StatusOr<client::AnimateReport> report =
      client::RunAnimate(client, config, client::BuiltInPoses(*info, 60), sink);
  if (stopper.joinable()) stopper.join();
  ASSERT_TRUE(report.ok()) << report.status();
  EXPECT_EQ(report->frames, 60);
  EXPECT_EQ(expected_id, 60);
  EXPECT_GE(report->resumes, 1);
  ASSERT_NE(stopped, nullptr);
  Server* other = stopped == a.get() ? b.get() : a.get();
  EXPECT_GE(other->service().calls(), 1u);

  // With resumes off, the same break is the stream's error.
  std::unique_ptr<Server> c = StartLoopback();
  ASSERT_NE(c, nullptr);
  client::BodyModelClient single = Connect({c.get()}, 1);
  config.max_resumes = 0;
  const client::FrameSink stop_at_5 = [&](const v1::AnimateFrameResult& frame,
                                          const v1::AnimateReady&) {
    if (frame.frame_id() == 5) stopper = std::thread([&] { c->Shutdown(std::chrono::seconds(0)); });
    return absl::OkStatus();
  };
  absl::StatusOr<client::AnimateReport> broken =
      client::RunAnimate(single, config, client::BuiltInPoses(*info, 60), stop_at_5);
  if (stopper.joinable()) stopper.join();
  ASSERT_FALSE(broken.ok());
  EXPECT_TRUE(broken.status().code() == absl::StatusCode::kCancelled ||
              broken.status().code() == absl::StatusCode::kUnavailable)
      << broken.status();
}

}  // namespace
}  // namespace symscape::server
