// Faults against the real binaries: damaged model files at start, client processes killed in the
// middle of a stream or a fit, and SIGTERM while the server is under mixed load. (Cancellation and
// dropped channels in-process are in service_test.cc; one fit across SIGTERM in binary_test.cc.)
#include <signal.h>
#include <sys/wait.h>
#include <unistd.h>

#include <atomic>
#include <chrono>
#include <cstdio>
#include <filesystem>
#include <fstream>
#include <functional>
#include <map>
#include <mutex>
#include <random>
#include <string>
#include <thread>
#include <vector>

#include <gmock/gmock.h>
#include <gtest/gtest.h>

#include "server_process.h"
#include "symscape/model_io.h"
#include "symscape/v1/body_model_service.grpc.pb.h"
#include "test_server.h"
#include "testutil/files.h"
#include "testutil/toy_body.h"

namespace symscape::server {
namespace {

using ::testing::HasSubstr;
using Clock = std::chrono::steady_clock;

class FaultTest : public testutil::TempDirTest {
 protected:
  void SetUp() override {
    TempDirTest::SetUp();
    model_path_ = (dir() / "toy.ssm").string();
    data_ = testutil::MakeToyModelData(4, 3);
    ASSERT_TRUE(SaveModel(data_, model_path_).ok());
  }
  std::string model_path_;
  ModelData data_;
};

std::string ReadAll(const std::string& path) {
  std::ifstream in(path, std::ios::binary);
  return std::string(std::istreambuf_iterator<char>(in), std::istreambuf_iterator<char>());
}

void WriteAll(const std::string& path, const std::string& bytes) {
  std::ofstream out(path, std::ios::binary | std::ios::trunc);
  out.write(bytes.data(), static_cast<std::streamsize>(bytes.size()));
}

void SetDeadline(grpc::ClientContext* context, double seconds) {
  context->set_deadline(std::chrono::system_clock::now() +
                        std::chrono::milliseconds(static_cast<int64_t>(seconds * 1000)));
}

// ---------------------------------------------------------------------------------------------
// A damaged model file: the server must exit non-zero at once with the loader's reason, never
// start serving a half-read model.

TEST_F(FaultTest, TruncatedOrCorruptedModelFileExitsNonZeroNamingTheProblem) {
  const std::string good = ReadAll(model_path_);
  ASSERT_GT(good.size(), 1000u);
  auto flipped = [&good](size_t offset) {
    std::string bytes = good;
    bytes[offset] = static_cast<char>(bytes[offset] ^ 0x10);
    return bytes;
  };
  struct Case {
    std::string name;
    std::string bytes;
    std::string reason;  // expected in the message
  };
  const std::vector<Case> cases = {
      {"empty", "", "truncated"},
      {"header_cut", good.substr(0, 20), "truncated"},
      {"payload_half", good.substr(0, good.size() / 2), "truncated"},
      {"last_byte_missing", good.substr(0, good.size() - 1), "truncated"},
      {"trailing_bytes", good + "extra", "trailing data"},
      {"magic_flipped", flipped(0), "wrong magic"},
      {"payload_flipped", flipped(good.size() / 2), "checksum mismatch"},
      {"last_byte_flipped", flipped(good.size() - 1), "checksum mismatch"},
  };
  for (const Case& c : cases) {
    SCOPED_TRACE(c.name);
    const std::string path = Path(c.name + ".ssm");
    WriteAll(path, c.bytes);
    const auto t0 = Clock::now();
    // `timeout` turns a hang into exit code 124.
    const CommandResult r = RunShellCommand("timeout 60 " + BinDir() + "/symscape-server --model " +
                                            path + " --listen 127.0.0.1:0");
    const double s = std::chrono::duration<double>(Clock::now() - t0).count();
    EXPECT_NE(r.exit_code, 0) << r.output;
    EXPECT_NE(r.exit_code, 124) << "hung on a damaged model";
    EXPECT_THAT(r.output, HasSubstr("cannot load model"));
    EXPECT_THAT(r.output, HasSubstr(path));
    EXPECT_THAT(r.output, HasSubstr(c.reason));
    EXPECT_THAT(r.output, ::testing::Not(HasSubstr("serving ")));
    EXPECT_LT(s, 30.0);
  }
  // A directory where the file should be.
  const CommandResult r = RunShellCommand("timeout 60 " + BinDir() + "/symscape-server --model " +
                                          dir().string() + " --listen 127.0.0.1:0");
  EXPECT_NE(r.exit_code, 0) << r.output;
  EXPECT_NE(r.exit_code, 124);
  EXPECT_THAT(r.output, HasSubstr("cannot load model"));
}

// ---------------------------------------------------------------------------------------------
// Client processes killed mid-call (no half-close, no cancel: the connection just drops).

// Opens an Animate stream; OK once `ready` arrives (then closes it cleanly), else the status.
grpc::Status ProbeAnimate(const std::shared_ptr<grpc::Channel>& channel) {
  auto stub = v1::BodyModelService::NewStub(channel);
  grpc::ClientContext context;
  SetDeadline(&context, 30);
  auto stream = stub->Animate(&context);
  v1::AnimateRequest start;
  start.mutable_start();
  v1::AnimateResponse ready;
  if (!stream->Write(start) || !stream->Read(&ready)) return stream->Finish();
  stream->WritesDone();
  return stream->Finish();
}

grpc::Status ProbeSynthesize(const std::shared_ptr<grpc::Channel>& channel) {
  auto stub = v1::BodyModelService::NewStub(channel);
  grpc::ClientContext context;
  SetDeadline(&context, 30);
  v1::SynthesizeResponse response;
  return stub->Synthesize(&context, v1::SynthesizeRequest(), &response);
}

// Polls `probe` until it returns `code` (true) or the timeout passes (false).
bool WaitForStatus(const std::function<grpc::Status()>& probe, grpc::StatusCode code,
                   std::chrono::seconds timeout, grpc::Status* last) {
  const auto end = Clock::now() + timeout;
  while (Clock::now() < end) {
    *last = probe();
    if (last->error_code() == code) return true;
    std::this_thread::sleep_for(std::chrono::milliseconds(50));
  }
  return false;
}

void KillAndReap(pid_t pid) {
  kill(pid, SIGKILL);
  int status = 0;
  waitpid(pid, &status, 0);
}

// Spawns the client `argv` and waits until `probe` answers `code`, which shows the client's call
// holds the resource. A probe can take the resource at the moment the client's call arrives and
// have it refused; the client then exits and is started again (up to 5 times). Returns the
// client's pid, or -1 with the last probe status in *last.
pid_t StartClientHolding(const std::vector<std::string>& argv, const std::string& log,
                         const std::function<grpc::Status()>& probe, grpc::StatusCode code,
                         grpc::Status* last) {
  for (int attempt = 0; attempt < 5; ++attempt) {
    const pid_t pid = SpawnProcess(argv, log);
    if (pid < 0) return -1;
    const auto end = Clock::now() + std::chrono::seconds(30);
    while (Clock::now() < end) {
      int status = 0;
      if (waitpid(pid, &status, WNOHANG) == pid) break;  // refused or failed: start it again
      *last = probe();
      if (last->error_code() == code) return pid;
      std::this_thread::sleep_for(std::chrono::milliseconds(50));
    }
    KillAndReap(pid);
  }
  return -1;
}

TEST_F(FaultTest, ClientKilledMidAnimateStreamFreesItsStreamSlot) {
  std::string error;
  auto server = ServerProcess::Start(
      {"--model", model_path_, "--max-streams", "1", "--workers", "1", "--log-level", "warn"},
      Path("server.log"), &error);
  ASSERT_NE(server, nullptr) << error;
  for (int round = 0; round < 2; ++round) {
    SCOPED_TRACE("round " + std::to_string(round));
    // The only stream slot is the client's once a probe is refused for it.
    grpc::Status last;
    const pid_t client = StartClientHolding(
        {BinDir() + "/symscape-client", "--server", server->address(), "animate", "--frames",
         "1000000", "--fps", "100", "--encoding", round == 0 ? "f32" : "i16"},
        Path("client.log"), [&] { return ProbeAnimate(server->channel()); },
        grpc::StatusCode::RESOURCE_EXHAUSTED, &last);
    ASSERT_GT(client, 0) << "the client's stream never took the slot; last probe: "
                         << last.error_code() << " " << last.error_message() << "\n"
                         << ReadAll(Path("client.log"));
    EXPECT_THAT(last.error_message(), HasSubstr("too many open Animate streams"));
    KillAndReap(client);
    const auto t0 = Clock::now();
    EXPECT_TRUE(WaitForStatus([&] { return ProbeAnimate(server->channel()); }, grpc::StatusCode::OK,
                              std::chrono::seconds(20), &last))
        << "the killed client's stream slot was never released; last probe: " << last.error_code()
        << " " << last.error_message();
    std::printf("[ measure  ] Animate slot free again %.0f ms after the client was killed\n",
                std::chrono::duration<double, std::milli>(Clock::now() - t0).count());
  }
  server->Signal(SIGTERM);
  const ExitResult exit = server->WaitForExit(std::chrono::seconds(30));
  EXPECT_TRUE(exit.exited && exit.exit_code == 0) << server->Log();
}

TEST_F(FaultTest, ClientKilledMidFitFreesTheWorker) {
  // A scan large enough that its fit runs for many seconds on the toy.
  const BodyTemplate& body = data_.body;
  const Vertices points = testutil::SampleSurface(body.vertices, body.faces, 20000, 0.002, 4);
  const std::string scan = Path("scan.xyz");
  {
    std::ofstream out(scan);
    for (Eigen::Index i = 0; i < points.rows(); ++i) {
      out << points(i, 0) << ' ' << points(i, 1) << ' ' << points(i, 2) << '\n';
    }
  }
  std::string error;
  auto server = ServerProcess::Start(
      {"--model", model_path_, "--workers", "1", "--queue", "0", "--log-level", "warn"},
      Path("server.log"), &error);
  ASSERT_NE(server, nullptr) << error;
  for (const bool streamed : {false, true}) {
    SCOPED_TRACE(streamed ? "FitStream" : "Fit");
    std::vector<std::string> argv = {BinDir() + "/symscape-client",
                                     "--server",
                                     server->address(),
                                     "--max-attempts",
                                     "1",
                                     "fit",
                                     scan,
                                     "--out",
                                     Path("fit.ply"),
                                     "--units",
                                     "m",
                                     "--max-iterations",
                                     "1000",
                                     "--time-limit",
                                     "600",
                                     "--timeout",
                                     "600"};
    if (streamed) argv.push_back("--progress");
    // The one worker is the client's fit once a synthesis is refused for want of it.
    grpc::Status last;
    const pid_t client = StartClientHolding(
        argv, Path("client.log"), [&] { return ProbeSynthesize(server->channel()); },
        grpc::StatusCode::RESOURCE_EXHAUSTED, &last);
    ASSERT_GT(client, 0) << "the client's fit never occupied the worker; last probe: "
                         << last.error_code() << " " << last.error_message() << "\n"
                         << ReadAll(Path("client.log"));
    KillAndReap(client);
    const auto t0 = Clock::now();
    EXPECT_TRUE(WaitForStatus([&] { return ProbeSynthesize(server->channel()); },
                              grpc::StatusCode::OK, std::chrono::seconds(20), &last))
        << "the killed client's fit kept the worker; last probe: " << last.error_code() << " "
        << last.error_message();
    std::printf("[ measure  ] %s: worker free again %.0f ms after the client was killed\n",
                streamed ? "FitStream" : "Fit",
                std::chrono::duration<double, std::milli>(Clock::now() - t0).count());
  }
  server->Signal(SIGTERM);
  const ExitResult exit = server->WaitForExit(std::chrono::seconds(30));
  EXPECT_TRUE(exit.exited && exit.exit_code == 0) << server->Log();
}

// ---------------------------------------------------------------------------------------------
// SIGTERM under load: every call in flight either completes or fails cleanly (UNAVAILABLE or
// CANCELLED), nothing hangs, and the process exits 0 within its grace period.

struct CallRecord {
  std::string method;
  grpc::StatusCode code;
  std::string message;
  bool after_sigterm;  // started after the signal was sent
  bool ended_after_sigterm;
};

class LoadClient {
 public:
  LoadClient(std::shared_ptr<grpc::Channel> channel, const ModelData* data,
             const std::vector<v1::FitRequest>* scans, std::atomic<bool>* sigterm_sent,
             std::atomic<bool>* stop)
      : stub_(v1::BodyModelService::NewStub(std::move(channel))),
        data_(data),
        scans_(scans),
        sigterm_sent_(sigterm_sent),
        stop_(stop) {}

  void Run(uint32_t seed) {
    std::mt19937 rng(seed);
    while (!stop_->load()) {
      const bool after = sigterm_sent_->load();
      const int r = static_cast<int>(rng() % 4);
      CallRecord record{"", grpc::StatusCode::OK, "", after, false};
      grpc::Status status;
      if (r == 0) {
        record.method = "Fit";
        status = Fit(rng);
      } else if (r == 1) {
        record.method = "Synthesize";
        status = Synthesize(rng);
      } else {
        record.method = "Animate";
        status = Animate(rng);
      }
      record.code = status.error_code();
      record.message = status.error_message();
      record.ended_after_sigterm = sigterm_sent_->load();
      records.push_back(record);
      // A full queue, or a server that is gone, answers at once: back off a little.
      if (status.error_code() == grpc::StatusCode::RESOURCE_EXHAUSTED ||
          (!status.ok() && sigterm_sent_->load())) {
        std::this_thread::sleep_for(std::chrono::milliseconds(20));
      }
    }
  }

  std::vector<CallRecord> records;

 private:
  grpc::Status Fit(std::mt19937& rng) {
    grpc::ClientContext context;
    SetDeadline(&context, 120);
    v1::FitResponse response;
    return stub_->Fit(&context, (*scans_)[rng() % scans_->size()], &response);
  }
  grpc::Status Synthesize(std::mt19937& rng) {
    grpc::ClientContext context;
    SetDeadline(&context, 120);
    v1::SynthesizeRequest request;
    const ShapeParams shape = testutil::RandomShape(*data_, 4, 0, rng());
    for (Eigen::Index i = 0; i < shape.coefficients.size(); ++i) {
      request.mutable_shape()->add_coefficients(shape.coefficients[i]);
    }
    v1::SynthesizeResponse response;
    return stub_->Synthesize(&context, request, &response);
  }
  grpc::Status Animate(std::mt19937& rng) {
    grpc::ClientContext context;
    SetDeadline(&context, 120);
    auto stream = stub_->Animate(&context);
    v1::AnimateRequest start;
    start.mutable_start();
    v1::AnimateResponse response;
    if (!stream->Write(start) || !stream->Read(&response)) return stream->Finish();
    const int frames = 50 + static_cast<int>(rng() % 150);
    v1::AnimateRequest frame;
    frame.mutable_frame()->mutable_pose()->mutable_rotations()->Resize(3 * data_->body.num_parts(),
                                                                       0.2);
    for (int i = 0; i < frames; ++i) {
      frame.mutable_frame()->set_frame_id(static_cast<uint64_t>(i));
      if (!stream->Write(frame) || !stream->Read(&response)) return stream->Finish();
      std::this_thread::sleep_for(std::chrono::milliseconds(2));  // a paced stream
    }
    stream->WritesDone();
    return stream->Finish();
  }

  std::unique_ptr<v1::BodyModelService::Stub> stub_;
  const ModelData* data_;
  const std::vector<v1::FitRequest>* scans_;
  std::atomic<bool>* sigterm_sent_;
  std::atomic<bool>* stop_;
};

TEST_F(FaultTest, SigtermUnderMixedLoadFinishesOrFailsEveryCallCleanly) {
  constexpr double kGraceS = 4;
  std::string error;
  auto server = ServerProcess::Start({"--model", model_path_, "--workers", "2", "--queue", "4",
                                      "--max-streams", "16", "--grace-s", "4"},
                                     Path("server.log"), &error);
  ASSERT_NE(server, nullptr) << error;
  std::vector<v1::FitRequest> scans;
  for (uint32_t s = 0; s < 3; ++s) {
    v1::FitRequest request = ToyFitRequest(3000, 40 + s);
    request.mutable_options()->set_max_iterations(8);
    scans.push_back(request);
  }
  std::atomic<bool> sigterm_sent{false}, stop{false};
  constexpr int kClients = 8;
  std::vector<std::unique_ptr<LoadClient>> clients;
  std::vector<std::thread> threads;
  std::atomic<int> finished{0};
  for (int i = 0; i < kClients; ++i) {
    // A channel per client: each is its own connection, as separate processes would be.
    clients.push_back(std::make_unique<LoadClient>(DirectChannel(server->address()), &data_, &scans,
                                                   &sigterm_sent, &stop));
    threads.emplace_back([&, i] {
      clients[static_cast<size_t>(i)]->Run(static_cast<uint32_t>(7 + i));
      finished.fetch_add(1);
    });
  }
  // Load until some calls of every kind have completed, so work is in flight at the signal.
  std::this_thread::sleep_for(std::chrono::seconds(UnderSanitizer() ? 6 : 2));
  server->Signal(SIGTERM);
  sigterm_sent.store(true);
  const ExitResult exit = server->WaitForExit(std::chrono::duration<double>(kGraceS + 20));
  stop.store(true);
  // Every client returns: each call either finished or failed by now (the server is gone).
  const bool all_returned =
      WaitFor([&] { return finished.load() == kClients; }, std::chrono::milliseconds(30000));
  if (!all_returned) {
    ADD_FAILURE() << "client calls still hanging 30 s after the server exited";
    std::_Exit(1);  // joining would hang the test binary itself
  }
  for (std::thread& t : threads) t.join();

  EXPECT_TRUE(exit.exited) << "still running " << kGraceS + 20 << " s after SIGTERM: killed";
  EXPECT_EQ(exit.exit_code, 0) << server->Log();
  EXPECT_LT(exit.seconds, kGraceS + 10);
  std::map<std::string, std::map<grpc::StatusCode, int>> counts;
  // In flight at the signal: started before it, ended after it.
  int ok_before = 0, in_flight_ok = 0, in_flight_failed = 0, after = 0;
  for (const auto& c : clients) {
    for (const CallRecord& r : c->records) {
      ++counts[r.method][r.code];
      const bool clean = r.code == grpc::StatusCode::OK ||
                         r.code == grpc::StatusCode::UNAVAILABLE ||
                         r.code == grpc::StatusCode::CANCELLED ||
                         (r.code == grpc::StatusCode::RESOURCE_EXHAUSTED &&
                          r.message.find("work queue is full") != std::string::npos);
      EXPECT_TRUE(clean) << r.method << " ended with " << r.code << " " << r.message
                         << (r.after_sigterm ? " (started after SIGTERM)" : "");
      if (r.after_sigterm) {
        ++after;
      } else if (!r.ended_after_sigterm) {
        ok_before += r.code == grpc::StatusCode::OK;
      } else {
        ++(r.code == grpc::StatusCode::OK ? in_flight_ok : in_flight_failed);
      }
    }
  }
  EXPECT_GT(ok_before, 0);
  std::printf(
      "[ measure  ] SIGTERM under load: exit %d after %.2f s (grace %.0f s); calls OK "
      "before the signal %d; in flight at it: %d completed OK, %d ended cleanly with an "
      "error; started after it: %d\n",
      exit.exit_code, exit.seconds, kGraceS, ok_before, in_flight_ok, in_flight_failed, after);
  for (const auto& [method, by_code] : counts) {
    std::string line;
    for (const auto& [code, n] : by_code)
      line += " code " + std::to_string(code) + ": " + std::to_string(n);
    std::printf("[ measure  ]   %s:%s\n", method.c_str(), line.c_str());
  }
  const std::string log = server->Log();
  EXPECT_THAT(log, HasSubstr("received SIGTERM"));
  EXPECT_THAT(log, HasSubstr("stopped"));
}

}  // namespace
}  // namespace symscape::server
