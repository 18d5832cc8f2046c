// Measurements behind the README's serving numbers, on toy bodies: per-frame Animate cost at a
// full body's vertex count, and the overhead of Fit over RPC against the same fit in-process.
// Bounds are loose (CI machines are shared); the printed numbers are the point.
#include <algorithm>
#include <chrono>
#include <cstdio>
#include <vector>

#include <gtest/gtest.h>

#include "client/animate.h"
#include "client/body_model_client.h"
#include "client/channel.h"
#include "server/proto_conversions.h"
#include "server/server.h"
#include "symscape/fit.h"
#include "test_server.h"
#include "testutil/toy_body.h"

namespace symscape::server {
namespace {

using Clock = std::chrono::steady_clock;

// Sanitizer builds run the same tests several times slower; their bounds scale with it.
#if defined(__SANITIZE_ADDRESS__) || defined(__SANITIZE_THREAD__)
constexpr double kSlowdown = 10.0;
#else
constexpr double kSlowdown = 1.0;
#endif

client::BodyModelClient Connect(const Server& server) {
  client::ChannelConfig config;
  config.server = "127.0.0.1:" + std::to_string(server.port());
  return client::BodyModelClient(*client::MakeChannel(config));
}

double Median(std::vector<double> v) {
  std::sort(v.begin(), v.end());
  return v[v.size() / 2];
}

TEST(PerformanceTest, AnimateAtFullBodyVertexCount) {
  testutil::ToyModelOptions toy;
  toy.resolution = 2;  // ~4x the vertices of the default toy: a full body's order of magnitude
  absl::StatusOr<std::shared_ptr<const BodyModel>> model =
      BodyModel::Create(testutil::MakeToyModelData(toy));
  ASSERT_TRUE(model.ok()) << model.status();
  absl::StatusOr<std::unique_ptr<Server>> server =
      Server::Start(*model, TestOptions("127.0.0.1:0"));
  ASSERT_TRUE(server.ok()) << server.status();
  client::BodyModelClient client = Connect(**server);
  absl::StatusOr<v1::GetModelInfoResponse> info = client.GetModelInfo(10);
  ASSERT_TRUE(info.ok());
  v1::BenchmarkRequest bench;
  bench.set_synthesize_runs(0);
  bench.set_rig_runs(0);
  bench.set_skin_runs(2000);
  bench.set_fit_runs(0);
  absl::StatusOr<v1::BenchmarkResponse> skin = client.Benchmark(bench, 60);
  ASSERT_TRUE(skin.ok()) << skin.status();
  std::printf("[ measure  ] BodyModel::Skin alone, %u vertices: p50 %.1f us, p99 %.1f us\n",
              skin->num_vertices(), 1e3 * skin->skin().p50_ms(), 1e3 * skin->skin().p99_ms());
  const client::PoseSource poses = client::BuiltInPoses(*info, 60);
  for (const auto encoding : {v1::VERTEX_ENCODING_INT16, v1::VERTEX_ENCODING_FLOAT32}) {
    client::AnimateConfig config;
    config.frames = 3000;
    config.encoding = encoding;
    absl::StatusOr<client::AnimateReport> report = client::RunAnimate(client, config, poses);
    ASSERT_TRUE(report.ok()) << report.status();
    std::printf(
        "[ measure  ] Animate %s, %d vertices, loopback, window 2: %.0f frames/s, "
        "latency p50 %.3f ms p99 %.3f ms; server per frame p50 %.1f us p99 %.1f us\n",
        encoding == v1::VERTEX_ENCODING_INT16 ? "int16" : "float32", report->num_vertices,
        report->fps, report->latency_ms.p50, report->latency_ms.p99, report->server_us.p50,
        report->server_us.p99);
    EXPECT_EQ(report->frames, 3000);
    // Goal 100 us; 5x slack for a loaded machine.
    EXPECT_LT(report->server_us.p50, 500.0 * kSlowdown);
  }
}

TEST(PerformanceTest, FitOverRpcCostsLittleMoreThanInProcess) {
  const std::shared_ptr<const BodyModel> model = ToyModel();
  absl::StatusOr<std::unique_ptr<Server>> server = Server::Start(model, TestOptions("127.0.0.1:0"));
  ASSERT_TRUE(server.ok()) << server.status();
  client::BodyModelClient client = Connect(**server);
  const v1::FitRequest request = ToyFitRequest(5000, 31);
  absl::StatusOr<FitJob> job = DecodeFitRequest(request, *model, LimitsFrom(TestOptions()));
  ASSERT_TRUE(job.ok()) << job.status();

  std::vector<double> local_s, rpc_s, overhead_ms, compute_ms, outside_ms;
  for (int i = 0; i < 3; ++i) {
    Clock::time_point t0 = Clock::now();
    absl::StatusOr<FitResult> local = symscape::Fit(*model, job->scan, job->options);
    local_s.push_back(std::chrono::duration<double>(Clock::now() - t0).count());
    ASSERT_TRUE(local.ok()) << local.status();
    t0 = Clock::now();
    absl::StatusOr<v1::FitResponse> remote = client.Fit(request, 120);
    rpc_s.push_back(std::chrono::duration<double>(Clock::now() - t0).count());
    ASSERT_TRUE(remote.ok()) << remote.status();
    const v1::ServerTiming& t = remote->timing();
    overhead_ms.push_back(t.decode_ms() + t.queue_ms() + t.encode_ms());
    compute_ms.push_back(t.compute_ms());
    // The call's wall time outside the server's solve: the transport, both ends' (de)coding.
    outside_ms.push_back(1e3 * rpc_s.back() - t.compute_ms());
    // The same deterministic fit on both sides.
    EXPECT_NEAR(remote->summary().scan_to_model().mean_mm(), local->summary.scan_to_model.mean_mm,
                1e-6);
  }
  const double local = Median(local_s), rpc = Median(rpc_s);
  std::printf(
      "[ measure  ] Fit of 5000 points on the toy model: in-process %.1f ms, over loopback "
      "RPC %.1f ms (%+.1f%%); server decode+queue+encode %.2f ms next to %.1f ms solving; "
      "the call outside the solve %.1f ms\n",
      1e3 * local, 1e3 * rpc, 100.0 * (rpc - local) / local, Median(overhead_ms),
      Median(compute_ms), Median(outside_ms));
  // What the server adds around the solver is well under the 5% budget, and so is what the whole
  // call adds around it (with 100 ms of slack for a shared machine). The two solves' own times
  // are not compared: under ctest -j2 another test's load on the other core changed one of them by
  // 70% (521 ms in process against 884 ms in the server, with 0.4 ms of server overhead).
  EXPECT_LT(Median(overhead_ms), 0.05 * Median(compute_ms));
  EXPECT_LT(Median(outside_ms), 0.05 * Median(compute_ms) + 100.0);
}

}  // namespace
}  // namespace symscape::server
