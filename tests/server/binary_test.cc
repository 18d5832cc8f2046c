// The real binaries: symscape-server start-up failures, SERVING time, a client session, and
// SIGTERM draining to exit 0.
#include <signal.h>
#include <sys/wait.h>
#include <unistd.h>

#include <chrono>
#include <filesystem>
#include <fstream>
#include <string>
#include <thread>

#include <gmock/gmock.h>
#include <gtest/gtest.h>
#include <nlohmann/json.hpp>

#include "client/body_model_client.h"
#include "client/channel.h"
#include "server_process.h"
#include "symscape/body_model.h"
#include "symscape/model_io.h"
#include "testutil/files.h"
#include "testutil/toy_body.h"

namespace symscape::server {
namespace {

using ::testing::HasSubstr;

class BinaryTest : public testutil::TempDirTest {
 protected:
  void SetUp() override {
    TempDirTest::SetUp();
    server_ = BinDir() + "/symscape-server";
    client_ = BinDir() + "/symscape-client";
    ASSERT_TRUE(std::filesystem::exists(server_)) << server_;
    ASSERT_TRUE(std::filesystem::exists(client_)) << client_;
  }
  std::string server_, client_;
};

TEST_F(BinaryTest, MissingOrCorruptModelExitsNonZeroWithTheLoadersMessage) {
  const std::string missing = (dir() / "missing.ssm").string();
  CommandResult r = RunShellCommand(server_ + " --model " + missing + " --listen 127.0.0.1:0");
  EXPECT_NE(r.exit_code, 0);
  EXPECT_THAT(r.output, HasSubstr("cannot load model"));
  EXPECT_THAT(r.output, HasSubstr(missing));

  const std::string corrupt = (dir() / "corrupt.ssm").string();
  std::ofstream(corrupt) << "SYMSCAPE but not really a model";
  r = RunShellCommand(server_ + " --model " + corrupt + " --listen 127.0.0.1:0");
  EXPECT_NE(r.exit_code, 0);
  EXPECT_THAT(r.output, HasSubstr("cannot load model"));

  r = RunShellCommand(server_ + " --model " + corrupt + " --workers 0");
  EXPECT_NE(r.exit_code, 0);  // flag validation
}

TEST_F(BinaryTest, ServesAClientThenDrainsOnSigtermAndExitsZero) {
  const std::string model = (dir() / "toy.ssm").string();
  ASSERT_TRUE(SaveModel(testutil::MakeToyModelData(4, 3), model).ok());
  const std::string address = "127.0.0.1:" + std::to_string(FreeLoopbackPort());
  const std::string log = (dir() / "server.log").string();

  // The grace window must outlast the in-flight fit below, which a sanitizer slows down.
  const int grace_s = static_cast<int>(5 * SanitizerSlowdown());
  const std::vector<std::string> args = {server_,    "--model",   model,
                                         "--listen", address,     "--workers",
                                         "1",        "--grace-s", std::to_string(grace_s)};
  const auto t0 = std::chrono::steady_clock::now();
  const pid_t pid = SpawnProcess(args, log);
  ASSERT_GT(pid, 0) << "cannot start " << server_;

  // A fresh channel per probe: a refused connection would otherwise put one channel into
  // reconnect backoff and measure the client's backoff instead of the server's start-up.
  client::ChannelConfig config;
  config.server = address;
  config.lb_health_check = false;
  bool serving = false;
  while (!serving && std::chrono::steady_clock::now() - t0 < std::chrono::seconds(20)) {
    client::BodyModelClient probe(*client::MakeChannel(config));
    auto health = probe.Health("", 1);
    serving = health.ok() && *health == grpc::health::v1::HealthCheckResponse::SERVING;
    if (!serving) std::this_thread::sleep_for(std::chrono::milliseconds(5));
  }
  const double serving_ms =
      std::chrono::duration<double, std::milli>(std::chrono::steady_clock::now() - t0).count();
  ASSERT_TRUE(serving);
  std::printf("[ measure  ] symscape-server start to SERVING (toy model): %.0f ms\n", serving_ms);

  CommandResult r = RunShellCommand(client_ + " --server " + address + " health");
  EXPECT_EQ(r.exit_code, 0) << r.output;
  EXPECT_THAT(r.output, HasSubstr("SERVING"));
  r = RunShellCommand(client_ + " --server " + address + " info");
  EXPECT_EQ(r.exit_code, 0) << r.output;
  EXPECT_THAT(r.output, HasSubstr("pelvis"));
  const std::string json = (dir() / "animate.json").string();
  r = RunShellCommand(client_ + " --server " + address +
                      " animate --frames 300 --encoding i16 --json " + json);
  EXPECT_EQ(r.exit_code, 0) << r.output;
  std::ifstream json_file(json);
  ASSERT_TRUE(json_file.good());
  EXPECT_EQ(nlohmann::json::parse(json_file)["frames"], 300);
  r = RunShellCommand(client_ + " --server " + address +
                      " bench --duration 0.5 --mix synth=1 --concurrency 2");
  EXPECT_EQ(r.exit_code, 0) << r.output;
  EXPECT_THAT(r.output, HasSubstr("errors: none"));

  // A fit in flight when SIGTERM arrives still completes; the server then exits 0. The first
  // progress report proves the fit is running on the server when the signal is sent.
  client::BodyModelClient client(*client::MakeChannel(config));
  v1::FitRequest request;
  const auto toy = *BodyModel::Create(testutil::MakeToyModelData(4, 3));
  client::PackPoints(
      testutil::SampleSurface(toy->body().vertices, toy->body().faces, 3000, 0.001, 2),
      request.mutable_scan()->mutable_xyz());
  bool signalled = false;
  absl::StatusOr<v1::FitResponse> fit =
      client.FitStream(request, 60 * SanitizerSlowdown(), [&](const v1::FitProgress&) {
        if (!signalled) signalled = kill(pid, SIGTERM) == 0;
      });
  EXPECT_TRUE(signalled);
  ASSERT_TRUE(fit.ok()) << fit.status();
  EXPECT_EQ(fit->mesh().num_vertices(), static_cast<uint32_t>(toy->num_vertices()));
  int status = 0;
  const auto t1 = std::chrono::steady_clock::now();
  pid_t done = 0;
  while ((done = waitpid(pid, &status, WNOHANG)) == 0 &&
         std::chrono::steady_clock::now() - t1 <
             std::chrono::duration<double>(15 * SanitizerSlowdown())) {
    std::this_thread::sleep_for(std::chrono::milliseconds(10));
  }
  if (done == 0) kill(pid, SIGKILL);
  ASSERT_EQ(done, pid) << "the server did not exit after SIGTERM";
  ASSERT_TRUE(WIFEXITED(status));
  EXPECT_EQ(WEXITSTATUS(status), 0);
  std::ifstream log_file(log);
  const std::string log_text((std::istreambuf_iterator<char>(log_file)),
                             std::istreambuf_iterator<char>());
  EXPECT_THAT(log_text, HasSubstr("received SIGTERM"));
  EXPECT_THAT(log_text, HasSubstr("method=Animate"));
  EXPECT_THAT(log_text, HasSubstr("stopped"));
}

}  // namespace
}  // namespace symscape::server
