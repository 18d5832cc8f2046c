// Load and soak against the real symscape-server binary on the toy model: mixed Fit, FitStream,
// Synthesize, Animate and GetModelInfo traffic from more client threads than the server has
// workers and queue slots, for a fixed time and operation count. Checks every status (only OK,
// or RESOURCE_EXHAUSTED for a full queue), every answer's shape, resident memory after warm-up
// against the end of the run, and reports latency percentiles per method.
//
// Bounded for CI: 15 s or 20000 calls, whichever comes first (under a sanitizer, lighter fits and
// up to 8x the time until every method has succeeded once). Longer runs:
//   SYMSCAPE_SOAK_SECONDS=600 SYMSCAPE_SOAK_THREADS=8 SYMSCAPE_SOAK_MAX_OPS=1000000
//     build/bin/symscape_server_test --gtest_filter='SoakTest.*'
#include <signal.h>
#include <unistd.h>

#include <algorithm>
#include <atomic>
#include <chrono>
#include <cstdio>
#include <cstdlib>
#include <cstring>
#include <filesystem>
#include <map>
#include <mutex>
#include <random>
#include <string>
#include <thread>
#include <vector>

#include <gtest/gtest.h>

#include "client/body_model_client.h"
#include "client/stats.h"
#include "server_process.h"
#include "symscape/model_io.h"
#include "symscape/v1/body_model_service.grpc.pb.h"
#include "test_server.h"
#include "testutil/toy_body.h"

namespace symscape::server {
namespace {

using Clock = std::chrono::steady_clock;

double EnvNumber(const char* name, double fallback) {
  const char* value = std::getenv(name);
  if (value == nullptr || *value == '\0') return fallback;
  char* end = nullptr;
  const double v = std::strtod(value, &end);
  return end != value && v > 0 ? v : fallback;
}

enum class Op { kFit, kFitStream, kSynthesize, kAnimate, kModelInfo };
const char* OpName(Op op) {
  switch (op) {
    case Op::kFit:
      return "Fit";
    case Op::kFitStream:
      return "FitStream";
    case Op::kSynthesize:
      return "Synthesize";
    case Op::kAnimate:
      return "Animate";
    case Op::kModelInfo:
      return "GetModelInfo";
  }
  return "?";
}

// Everything the client threads record, under one mutex (calls take milliseconds; contention on
// it is nothing next to them).
struct Tally {
  std::mutex mu;
  std::map<Op, std::vector<double>> ok_ms;
  std::map<Op, int> queue_full;
  std::vector<std::string> unexpected;  // "<method>: <code> <message>", first few kept
  int unexpected_count = 0;
  int queue_full_total = 0;

  int QueueFullTotal() {
    std::lock_guard<std::mutex> lock(mu);
    return queue_full_total;
  }

  void Ok(Op op, double ms) {
    std::lock_guard<std::mutex> lock(mu);
    ok_ms[op].push_back(ms);
  }
  // A non-OK status: a full queue is the documented answer under overload; anything else counts.
  void Failed(Op op, const grpc::Status& status) {
    std::lock_guard<std::mutex> lock(mu);
    if (status.error_code() == grpc::StatusCode::RESOURCE_EXHAUSTED &&
        status.error_message().find("work queue is full") != std::string::npos) {
      ++queue_full[op];
      ++queue_full_total;
      return;
    }
    Wrong(op, std::to_string(status.error_code()) + " " + status.error_message());
  }
  bool EveryMethodSucceeded() {
    std::lock_guard<std::mutex> lock(mu);
    for (const Op op : {Op::kFit, Op::kFitStream, Op::kSynthesize, Op::kAnimate, Op::kModelInfo}) {
      if (ok_ms[op].empty()) return false;
    }
    return true;
  }
  void Wrong(Op op, const std::string& what) {
    ++unexpected_count;
    if (unexpected.size() < 20) unexpected.push_back(std::string(OpName(op)) + ": " + what);
  }
};

struct Traffic {
  std::shared_ptr<grpc::Channel> channel;
  const ModelData* data = nullptr;
  int num_vertices = 0;
  int num_parts = 0;
  std::vector<v1::FitRequest> scans;  // a few prepared fit requests
  Clock::time_point stop_at;
  // Past stop_at, the run goes on until this while some method has not succeeded yet.
  Clock::time_point extend_to;
  int max_ops = 0;
  std::atomic<int64_t> ops{0};
};

void SetDeadline(grpc::ClientContext* context, double seconds) {
  context->set_deadline(std::chrono::system_clock::now() +
                        std::chrono::milliseconds(static_cast<int64_t>(seconds * 1000)));
}

// A generous per-call deadline: reaching it means a hang, which is an unexpected error.
constexpr double kCallDeadlineS = 120;

void RunAnimate(Traffic* t, std::mt19937* rng, Tally* tally) {
  auto stub = v1::BodyModelService::NewStub(t->channel);
  grpc::ClientContext context;
  SetDeadline(&context, kCallDeadlineS);
  const auto t0 = Clock::now();
  auto stream = stub->Animate(&context);
  v1::AnimateRequest start;
  const bool int16 = (*rng)() % 2 == 0;
  start.mutable_start()->set_encoding(int16 ? v1::VERTEX_ENCODING_INT16
                                            : v1::VERTEX_ENCODING_FLOAT32);
  const ShapeParams shape = testutil::RandomShape(*t->data, 4, 0, (*rng)());
  for (Eigen::Index i = 0; i < shape.coefficients.size(); ++i) {
    start.mutable_start()->mutable_shape()->add_coefficients(shape.coefficients[i]);
  }
  v1::AnimateResponse response;
  if (!stream->Write(start) || !stream->Read(&response)) {
    return tally->Failed(Op::kAnimate, stream->Finish());  // e.g. queue full for the rig
  }
  if (response.ready().num_vertices() != static_cast<uint32_t>(t->num_vertices)) {
    stream->WritesDone();
    stream->Finish();
    return tally->Wrong(Op::kAnimate, "ready has the wrong vertex count");
  }
  const int frames = 20 + static_cast<int>((*rng)() % 60);
  const size_t bytes_per_frame = static_cast<size_t>(t->num_vertices) * (int16 ? 6 : 12);
  v1::AnimateRequest frame;
  for (int i = 0; i < frames; ++i) {
    frame.mutable_frame()->set_frame_id(static_cast<uint64_t>(i));
    const Pose pose = testutil::RandomPose(t->num_parts, 0.5, 0.1, (*rng)());
    auto* r = frame.mutable_frame()->mutable_pose()->mutable_rotations();
    r->Clear();
    for (const Eigen::Vector3d& w : pose.rotations) {
      r->Add(w.x());
      r->Add(w.y());
      r->Add(w.z());
    }
    if (!stream->Write(frame) || !stream->Read(&response)) {
      return tally->Failed(Op::kAnimate, stream->Finish());
    }
    if (response.frame().frame_id() != static_cast<uint64_t>(i) ||
        response.frame().vertices().size() != bytes_per_frame) {
      context.TryCancel();
      stream->Finish();
      return tally->Wrong(Op::kAnimate, "a frame answer has the wrong id or size");
    }
  }
  stream->WritesDone();
  const grpc::Status status = stream->Finish();
  if (!status.ok()) return tally->Failed(Op::kAnimate, status);
  tally->Ok(Op::kAnimate, std::chrono::duration<double, std::milli>(Clock::now() - t0).count());
}

void RunOne(Op op, Traffic* t, std::mt19937* rng, Tally* tally) {
  auto stub = v1::BodyModelService::NewStub(t->channel);
  const auto t0 = Clock::now();
  auto elapsed_ms = [&] {
    return std::chrono::duration<double, std::milli>(Clock::now() - t0).count();
  };
  grpc::ClientContext context;
  SetDeadline(&context, kCallDeadlineS);
  switch (op) {
    case Op::kFit: {
      v1::FitResponse response;
      const grpc::Status s = stub->Fit(&context, t->scans[(*rng)() % t->scans.size()], &response);
      if (!s.ok()) return tally->Failed(op, s);
      if (response.mesh().num_vertices() != static_cast<uint32_t>(t->num_vertices)) {
        return tally->Wrong(op, "fitted mesh has the wrong vertex count");
      }
      return tally->Ok(op, elapsed_ms());
    }
    case Op::kFitStream: {
      auto reader = stub->FitStream(&context, t->scans[(*rng)() % t->scans.size()]);
      v1::FitStreamResponse message;
      bool have_result = false;
      while (reader->Read(&message)) {
        if (message.has_result()) have_result = true;
      }
      const grpc::Status s = reader->Finish();
      if (!s.ok()) return tally->Failed(op, s);
      if (!have_result) return tally->Wrong(op, "stream ended OK without a result");
      return tally->Ok(op, elapsed_ms());
    }
    case Op::kSynthesize: {
      v1::SynthesizeRequest request;
      const ShapeParams shape = testutil::RandomShape(*t->data, 4, 0, (*rng)());
      for (Eigen::Index i = 0; i < shape.coefficients.size(); ++i) {
        request.mutable_shape()->add_coefficients(shape.coefficients[i]);
      }
      const Pose pose = testutil::RandomPose(t->num_parts, 0.5, 0.1, (*rng)());
      for (const Eigen::Vector3d& w : pose.rotations) {
        request.mutable_pose()->add_rotations(w.x());
        request.mutable_pose()->add_rotations(w.y());
        request.mutable_pose()->add_rotations(w.z());
      }
      v1::SynthesizeResponse response;
      const grpc::Status s = stub->Synthesize(&context, request, &response);
      if (!s.ok()) return tally->Failed(op, s);
      if (response.mesh().xyz().size() != static_cast<size_t>(12 * t->num_vertices)) {
        return tally->Wrong(op, "mesh has the wrong size");
      }
      return tally->Ok(op, elapsed_ms());
    }
    case Op::kAnimate:
      return RunAnimate(t, rng, tally);
    case Op::kModelInfo: {
      v1::GetModelInfoResponse info;
      const grpc::Status s = stub->GetModelInfo(&context, v1::GetModelInfoRequest(), &info);
      if (!s.ok()) return tally->Failed(op, s);
      if (info.num_vertices() != static_cast<uint32_t>(t->num_vertices)) {
        return tally->Wrong(op, "wrong vertex count");
      }
      return tally->Ok(op, elapsed_ms());
    }
  }
}

// Mix by weight: synthesis is the common call, fits the heavy ones, streams the long-lived ones.
Op PickOp(std::mt19937* rng) {
  const int r = static_cast<int>((*rng)() % 20);
  if (r < 3) return Op::kFit;
  if (r < 5) return Op::kFitStream;
  if (r < 12) return Op::kSynthesize;
  if (r < 18) return Op::kAnimate;
  return Op::kModelInfo;
}

bool KeepGoing(Traffic* t, Tally* tally) {
  const Clock::time_point now = Clock::now();
  if (now >= t->stop_at && (now >= t->extend_to || tally->EveryMethodSucceeded())) return false;
  return t->ops.fetch_add(1) < t->max_ops;
}

void ClientLoop(Traffic* t, uint32_t seed, Tally* tally) {
  std::mt19937 rng(seed);
  while (KeepGoing(t, tally)) {
    const int refused_before = tally->QueueFullTotal();
    RunOne(PickOp(&rng), t, &rng, tally);
    // A full queue asks for backoff; a client that retries at once only measures the refusals.
    if (tally->QueueFullTotal() != refused_before) {
      std::this_thread::sleep_for(std::chrono::milliseconds(20 + rng() % 30));
    }
  }
}

TEST(SoakTest, MixedTrafficAboveCapacityHasNoUnexpectedErrorsAndFlatMemory) {
  const double seconds = EnvNumber("SYMSCAPE_SOAK_SECONDS", 15);
  const int threads = static_cast<int>(EnvNumber("SYMSCAPE_SOAK_THREADS", 6));
  const double warmup_s = std::min(5.0, 0.2 * seconds);
  constexpr int kWorkers = 2;
  constexpr int kQueue = 2;

  const std::filesystem::path dir =
      std::filesystem::temp_directory_path() / ("symscape_soak_test_" + std::to_string(::getpid()));
  std::filesystem::create_directories(dir);
  const ModelData data = testutil::MakeToyModelData(4, 3);
  const std::string model_path = (dir / "toy.ssm").string();
  ASSERT_TRUE(SaveModel(data, model_path).ok());
  std::string error;
  auto server =
      ServerProcess::Start({"--model", model_path, "--workers", std::to_string(kWorkers), "--queue",
                            std::to_string(kQueue), "--max-streams", std::to_string(8 * threads),
                            "--grace-s", "10", "--log-level", "warn"},
                           (dir / "server.log").string(), &error);
  ASSERT_NE(server, nullptr) << error;

  Traffic traffic;
  traffic.channel = server->channel();
  traffic.data = &data;
  traffic.num_vertices = data.body.num_vertices();
  traffic.num_parts = data.body.num_parts();
  // Under a sanitizer every call is about 10x slower: a 1,500-point fit took 22 s under ASan,
  // so that in the 12 s of load no FitStream ever got through the two workers. There the fits
  // are lighter, and the run goes on past its time (up to 8x) until every method has succeeded
  // once, so that "never succeeded" keeps meaning starvation rather than slowness. The normal
  // build keeps the fixed time and the full fits.
  const bool slow = UnderSanitizer();
  for (uint32_t s = 0; s < 4; ++s) {
    v1::FitRequest request = ToyFitRequest(slow ? 500 : 1500, 100 + s);
    // A bounded fit: ~0.1-1 s on the toy.
    request.mutable_options()->set_max_iterations(slow ? 2 : 4);
    traffic.scans.push_back(request);
  }
  traffic.max_ops = static_cast<int>(EnvNumber("SYMSCAPE_SOAK_MAX_OPS", 20000));

  // Warm-up at full concurrency: thread pools, allocator arenas and gRPC buffers reach their
  // working size, so RSS after it is the baseline a leak would grow from.
  Tally warmup_tally;
  traffic.stop_at = Clock::now() + std::chrono::duration_cast<Clock::duration>(
                                       std::chrono::duration<double>(warmup_s));
  traffic.extend_to = traffic.stop_at;
  {
    std::vector<std::thread> pool;
    for (int i = 0; i < threads; ++i)
      pool.emplace_back(ClientLoop, &traffic, 1000 + i, &warmup_tally);
    for (std::thread& th : pool) th.join();
  }
  EXPECT_EQ(warmup_tally.unexpected_count, 0)
      << (warmup_tally.unexpected.empty() ? "" : warmup_tally.unexpected[0]);
  const int64_t rss_start = server->RssBytes();
  ASSERT_GT(rss_start, 0);

  const std::string stat_path = "/proc/" + std::to_string(server->pid()) + "/stat";
  auto server_cpu_s = [&stat_path] {
    // utime and stime, fields 14 and 15 of /proc/<pid>/stat, in clock ticks.
    FILE* f = std::fopen(stat_path.c_str(), "r");
    if (f == nullptr) return -1.0;
    char buf[1024];
    const size_t n = std::fread(buf, 1, sizeof(buf) - 1, f);
    std::fclose(f);
    buf[n] = '\0';
    const char* p = std::strrchr(buf, ')');
    unsigned long utime = 0, stime = 0;
    if (p == nullptr || std::sscanf(p + 2, "%*c %*d %*d %*d %*d %*d %*u %*u %*u %*u %*u %lu %lu",
                                    &utime, &stime) != 2) {
      return -1.0;
    }
    return static_cast<double>(utime + stime) / static_cast<double>(sysconf(_SC_CLK_TCK));
  };
  const double cpu0 = server_cpu_s();

  Tally tally;
  traffic.ops = 0;
  const auto t0 = Clock::now();
  const auto load_time = std::chrono::duration_cast<Clock::duration>(
      std::chrono::duration<double>(seconds - warmup_s));
  traffic.stop_at = t0 + load_time;
  traffic.extend_to = traffic.stop_at + (slow ? 7 * load_time : Clock::duration::zero());
  std::vector<int64_t> rss_samples;
  std::atomic<bool> done{false};
  std::thread sampler([&] {
    while (!done.load()) {
      rss_samples.push_back(server->RssBytes());
      for (int i = 0; i < 50 && !done.load(); ++i) {
        std::this_thread::sleep_for(std::chrono::milliseconds(10));
      }
    }
  });
  {
    std::vector<std::thread> pool;
    for (int i = 0; i < threads; ++i) pool.emplace_back(ClientLoop, &traffic, 1 + i, &tally);
    for (std::thread& th : pool) th.join();
  }
  done.store(true);
  sampler.join();
  const double wall_s = std::chrono::duration<double>(Clock::now() - t0).count();
  const double cpu_s = server_cpu_s() - cpu0;
  const int64_t rss_end = server->RssBytes();
  const int64_t rss_max = *std::max_element(rss_samples.begin(), rss_samples.end());

  double load[3] = {0, 0, 0};
  getloadavg(load, 3);
  std::printf(
      "[ measure  ] soak: %d client threads, %d workers, queue %d, %.1f s (after %.1f s "
      "warm-up), server CPU %.1f s, load average %.2f %.2f %.2f%s\n",
      threads, kWorkers, kQueue, wall_s, warmup_s, cpu_s, load[0], load[1], load[2],
      UnderSanitizer() ? " (sanitizer build)" : "");
  int total_ok = 0;
  for (const Op op : {Op::kFit, Op::kFitStream, Op::kSynthesize, Op::kAnimate, Op::kModelInfo}) {
    std::vector<double> ms = tally.ok_ms[op];
    total_ok += static_cast<int>(ms.size());
    const client::LatencyStats latency = client::Summarize(&ms);  // nearest-rank percentiles
    std::printf(
        "[ measure  ] soak %-12s ok %5zu  queue-full %4d  ms p50 %8.1f  p90 %8.1f  "
        "p99 %8.1f  max %8.1f\n",
        OpName(op), ms.size(), tally.queue_full[op], latency.p50, latency.p90, latency.p99,
        latency.max);
  }
  std::printf(
      "[ measure  ] soak server RSS: start %.1f MiB (after warm-up), end %.1f MiB, "
      "max %.1f MiB over %zu samples\n",
      rss_start / 1048576.0, rss_end / 1048576.0, rss_max / 1048576.0, rss_samples.size());

  EXPECT_EQ(tally.unexpected_count, 0) << [&] {
    std::string all;
    for (const std::string& u : tally.unexpected) all += u + "\n";
    return all;
  }();
  // Every method got through at least once: an overload that refuses all of one kind is a bug.
  for (const Op op : {Op::kFit, Op::kFitStream, Op::kSynthesize, Op::kAnimate, Op::kModelInfo}) {
    EXPECT_FALSE(tally.ok_ms[op].empty()) << OpName(op) << " never succeeded";
  }
  EXPECT_GT(total_ok, 20);
  // Flat memory: a leak of even a few KiB per call grows past this over thousands of calls.
  // ASan's quarantine keeps up to 256 MiB of freed memory resident, so its bound is wider.
  const int64_t bound = (UnderSanitizer() ? 320 : 64) * int64_t{1048576};
  EXPECT_LT(rss_end, rss_start + bound) << "RSS grew from " << rss_start << " to " << rss_end;

  server->Signal(SIGTERM);
  const ExitResult exit = server->WaitForExit(std::chrono::seconds(30));
  EXPECT_TRUE(exit.exited && exit.exit_code == 0)
      << "exit code " << exit.exit_code << " signal " << exit.signal << "\n"
      << server->Log();
  std::filesystem::remove_all(dir);
}

}  // namespace
}  // namespace symscape::server
