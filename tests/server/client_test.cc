// The client library against real servers: address lists and round_robin, animate, bench and
// the fit command with files.
#include <filesystem>
#include <fstream>
#include <sstream>

#include <gmock/gmock.h>
#include <gtest/gtest.h>
#include <nlohmann/json.hpp>

#include "absl/strings/str_cat.h"
#include "client/animate.h"
#include "client/bench.h"
#include "client/body_model_client.h"
#include "client/channel.h"
#include "client/commands.h"
#include "server/server.h"
#include "symscape/scan_io.h"
#include "symscape/scan_synth.h"
#include "test_server.h"
#include "testutil/files.h"
#include "testutil/synthetic_scan.h"
#include "testutil/toy_body.h"

namespace symscape::client {
namespace {

using server::ConnectClient;
using server::Server;
using server::StartLoopbackServer;
using server::TestOptions;
using server::ToyModel;
using server::WaitFor;
using ::testing::HasSubstr;

// The suites whose tests write files: each test gets a fresh directory, removed afterwards.
using AnimateClientTest = testutil::TempDirTest;
using AnimateCommandTest = testutil::TempDirTest;
using FitCommandTest = testutil::TempDirTest;

TEST(ChannelTest, AddressListsBecomeRoundRobinTargets) {
  EXPECT_EQ(*ResolveTarget("127.0.0.1:50051"), "127.0.0.1:50051");
  EXPECT_EQ(*ResolveTarget("dns:///svc.local:50051"), "dns:///svc.local:50051");
  EXPECT_EQ(*ResolveTarget("127.0.0.1:1, 127.0.0.2:2"), "ipv4:127.0.0.1:1,127.0.0.2:2");
  absl::StatusOr<std::string> local = ResolveTarget("localhost:7,localhost:8");
  ASSERT_TRUE(local.ok()) << local.status();
  EXPECT_THAT(*local, HasSubstr(":7"));
  EXPECT_THAT(*local, HasSubstr(":8"));
  EXPECT_EQ(*ResolveTarget("[::1]:5,[::1]:6"), "ipv6:[::1]:5,[::1]:6");
  EXPECT_EQ(ResolveTarget("127.0.0.1:1,nocolon").status().code(),
            absl::StatusCode::kInvalidArgument);
  EXPECT_EQ(ResolveTarget("127.0.0.1:1,127.0.0.1:99999").status().code(),
            absl::StatusCode::kInvalidArgument);
  EXPECT_EQ(ResolveTarget(" , ").status().code(), absl::StatusCode::kInvalidArgument);
  EXPECT_THAT(ServiceConfigJson(true), HasSubstr("round_robin"));
  EXPECT_THAT(ServiceConfigJson(true), HasSubstr("healthCheckConfig"));
}

TEST(ChannelTest, RoundRobinSpreadsCallsOverEveryServer) {
  std::unique_ptr<Server> a = StartLoopbackServer();
  std::unique_ptr<Server> b = StartLoopbackServer();
  ASSERT_TRUE(a && b);
  BodyModelClient client = ConnectClient("127.0.0.1:" + std::to_string(a->port()) +
                                         ",127.0.0.1:" + std::to_string(b->port()));
  for (int i = 0; i < 20; ++i) {
    absl::StatusOr<v1::GetModelInfoResponse> info = client.GetModelInfo(10);
    ASSERT_TRUE(info.ok()) << info.status();
  }
  EXPECT_GE(a->service().calls(), 5u);
  EXPECT_GE(b->service().calls(), 5u);
  EXPECT_EQ(a->service().calls() + b->service().calls(), 20u);
}

// Health-checked round_robin takes a replica that reports NOT_SERVING out of rotation. `a` gets
// a long drain window, in which it reports NOT_SERVING but still serves, so that every call
// succeeds wherever it lands and nothing but the client's health watch can keep calls off `a`.
// The watch sees NOT_SERVING one round trip after it is sent: the test waits for the channel to
// stop routing to `a` (two calls in a row that `a` did not receive, which strict alternation
// over two ready replicas never produces), then checks that no further call reaches it while
// it is still in its drain window. (Calls that race the health change and land on a replica that
// is already refusing them are the retry policy's business: DrainTest and RetryTest.)
TEST(ChannelTest, HealthCheckedBalancingSkipsADrainingServer) {
  std::unique_ptr<Server> a = StartLoopbackServer();
  std::unique_ptr<Server> b = StartLoopbackServer();
  ASSERT_TRUE(a && b);
  BodyModelClient client = ConnectClient("127.0.0.1:" + std::to_string(a->port()) +
                                         ",127.0.0.1:" + std::to_string(b->port()));
  // Both replicas in rotation first: round_robin starts with whichever one is ready first.
  ASSERT_TRUE(WaitFor([&] {
    return client.GetModelInfo(10).ok() && a->service().calls() > 0 && b->service().calls() > 0;
  }));
  constexpr auto kDrain = std::chrono::seconds(2);
  std::thread stopper([&] { a->Shutdown(std::chrono::seconds(5), kDrain); });

  int skipped_in_a_row = 0;
  const auto give_up = std::chrono::steady_clock::now() + kDrain / 2;
  while (skipped_in_a_row < 2 && std::chrono::steady_clock::now() < give_up) {
    const uint64_t before = a->service().calls();
    absl::StatusOr<v1::GetModelInfoResponse> info = client.GetModelInfo(10);
    ASSERT_TRUE(info.ok()) << info.status();  // served by either: `a` is still in its window
    skipped_in_a_row = a->service().calls() == before ? skipped_in_a_row + 1 : 0;
  }
  ASSERT_EQ(skipped_in_a_row, 2) << "the channel kept routing to the NOT_SERVING replica";
  const uint64_t a_calls = a->service().calls();
  const uint64_t b_calls = b->service().calls();
  for (int i = 0; i < 20; ++i) {
    absl::StatusOr<v1::GetModelInfoResponse> info = client.GetModelInfo(10);
    EXPECT_TRUE(info.ok()) << info.status();
  }
  // Still in the window: the skips came from the health watch, not from refusals.
  EXPECT_FALSE(a->service().draining()) << "the drain window ended before the check finished";
  EXPECT_EQ(a->service().calls(), a_calls);
  EXPECT_EQ(b->service().calls(), b_calls + 20);
  stopper.join();
}

TEST(HealthCommandTest, ReportsServing) {
  std::unique_ptr<Server> s = StartLoopbackServer();
  ASSERT_TRUE(s);
  BodyModelClient client = ConnectClient("127.0.0.1:" + std::to_string(s->port()));
  std::ostringstream out;
  EXPECT_TRUE(RunHealth(client, 5, out).ok());
  EXPECT_THAT(out.str(), HasSubstr("SERVING"));
  std::ostringstream info;
  EXPECT_TRUE(RunInfo(client, 5, info).ok());
  EXPECT_THAT(info.str(), HasSubstr("thigh.L"));
}

TEST_F(AnimateClientTest, BuiltInPosesAreSmoothAndAnimate) {
  std::unique_ptr<Server> s = StartLoopbackServer();
  ASSERT_TRUE(s);
  BodyModelClient client = ConnectClient("127.0.0.1:" + std::to_string(s->port()));
  absl::StatusOr<v1::GetModelInfoResponse> info = client.GetModelInfo(10);
  ASSERT_TRUE(info.ok());
  const PoseSource poses = BuiltInPoses(*info, 60);
  v1::Pose p0, p1, p36;
  poses(0, &p0);
  poses(1, &p1);
  poses(36, &p36);  // half a 1.2 s cycle at 60 fps
  ASSERT_EQ(p0.rotations_size(), 3 * info->parts_size());
  double step = 0, swing = 0;
  for (int i = 0; i < p0.rotations_size(); ++i) {
    step = std::max(step, std::abs(p1.rotations(i) - p0.rotations(i)));
    swing = std::max(swing, std::abs(p36.rotations(i) - p0.rotations(i)));
  }
  EXPECT_LT(step, 0.1);   // smooth: small change per frame
  EXPECT_GT(swing, 0.2);  // but it moves

  for (const auto encoding : {v1::VERTEX_ENCODING_INT16, v1::VERTEX_ENCODING_FLOAT32}) {
    AnimateConfig config;
    config.frames = 2000;
    config.encoding = encoding;
    int64_t seen = 0;
    absl::StatusOr<AnimateReport> report = RunAnimate(
        client, config, poses, [&](const v1::AnimateFrameResult& frame, const v1::AnimateReady&) {
          EXPECT_EQ(frame.frame_id(), static_cast<uint64_t>(seen));
          ++seen;
          return absl::OkStatus();
        });
    ASSERT_TRUE(report.ok()) << report.status();
    EXPECT_EQ(report->frames, 2000);
    EXPECT_EQ(seen, 2000);
    EXPECT_GT(report->fps, 0);
    EXPECT_LE(report->latency_ms.p50, report->latency_ms.p99);
    EXPECT_EQ(report->bytes_per_frame, static_cast<uint64_t>(info->num_vertices()) *
                                           (encoding == v1::VERTEX_ENCODING_INT16 ? 6 : 12));
    std::printf(
        "[ measure  ] toy Animate %s, %d vertices, loopback: %.0f frames/s, p50 %.3f ms, "
        "p99 %.3f ms, server %.1f us/frame\n",
        encoding == v1::VERTEX_ENCODING_INT16 ? "int16" : "float32", report->num_vertices,
        report->fps, report->latency_ms.p50, report->latency_ms.p99, report->server_us.mean);
  }
}

TEST_F(AnimateClientTest, PoseFileIsReadAndCheckedAndSinkErrorsStopTheStream) {
  std::unique_ptr<Server> s = StartLoopbackServer();
  ASSERT_TRUE(s);
  BodyModelClient client = ConnectClient("127.0.0.1:" + std::to_string(s->port()));
  const int parts = ToyModel()->num_parts();
  {
    std::ofstream f(dir() / "poses.txt");
    f << "# two frames\n";
    for (int frame = 0; frame < 2; ++frame) {
      for (int i = 0; i < 3 * parts; ++i) f << (i == 18 ? 0.3 * (frame + 1) : 0.0) << " ";
      f << "0 0 " << frame << "\n\n";
    }
  }
  absl::StatusOr<PoseSource> poses = PoseFile((dir() / "poses.txt").string(), parts);
  ASSERT_TRUE(poses.ok()) << poses.status();
  v1::Pose pose;
  (*poses)(3, &pose);  // cycles: frame 3 is the file's second line
  EXPECT_DOUBLE_EQ(pose.rotations(18), 0.6);
  EXPECT_DOUBLE_EQ(pose.translation().z(), 1.0);
  {
    std::ofstream f(dir() / "bad.txt");
    f << "0 1 2\n";
  }
  absl::StatusOr<PoseSource> bad = PoseFile((dir() / "bad.txt").string(), parts);
  EXPECT_EQ(bad.status().code(), absl::StatusCode::kInvalidArgument);
  EXPECT_THAT(std::string(bad.status().message()), HasSubstr(":1:"));

  AnimateConfig config;
  config.frames = 500;
  int seen = 0;
  absl::StatusOr<AnimateReport> report = RunAnimate(
      client, config, *poses, [&](const v1::AnimateFrameResult&, const v1::AnimateReady&) {
        return ++seen == 10 ? absl::DataLossError("disk full") : absl::OkStatus();
      });
  EXPECT_EQ(report.status().code(), absl::StatusCode::kDataLoss);
  EXPECT_TRUE(server::WaitFor([&] { return s->service().open_streams() == 0; }));
}

TEST_F(AnimateCommandTest, WritesFramesAndJson) {
  std::unique_ptr<Server> s = StartLoopbackServer();
  ASSERT_TRUE(s);
  BodyModelClient client = ConnectClient("127.0.0.1:" + std::to_string(s->port()));
  AnimateCommand command;
  command.frames = 5;
  command.fps = 200;
  command.out_dir = (dir() / "frames").string();
  command.json = (dir() / "animate.json").string();
  std::ostringstream out;
  const absl::Status status = RunAnimateCommand(client, command, out);
  ASSERT_TRUE(status.ok()) << status;
  EXPECT_THAT(out.str(), HasSubstr("frames/s"));
  absl::StatusOr<TriangleMesh> frame = ReadMesh((dir() / "frames" / "frame_000004.ply").string());
  ASSERT_TRUE(frame.ok()) << frame.status();
  EXPECT_EQ(frame->vertices.rows(), ToyModel()->num_vertices());
  std::ifstream json_file(command.json);
  const nlohmann::json j = nlohmann::json::parse(json_file);
  EXPECT_EQ(j["frames"], 5);
  for (const char* key : {"fps", "p50_ms", "p99_ms"}) EXPECT_TRUE(j.contains(key)) << key;
  // 5 frames at 200 fps take at least 4 intervals of 5 ms.
  EXPECT_GE(j["seconds"].get<double>(), 0.019);
}

TEST_F(FitCommandTest, FitsAScanFileAndWritesMeshAndReport) {
  std::unique_ptr<Server> s = StartLoopbackServer();
  ASSERT_TRUE(s);
  BodyModelClient client = ConnectClient("127.0.0.1:" + std::to_string(s->port()));
  const std::shared_ptr<const BodyModel> model = ToyModel();
  PointCloud cloud;
  // In millimetres, as many scanners write: the client sends the declared units.
  cloud.points =
      1000.0 * testutil::SampleSurface(model->body().vertices, model->body().faces, 3000, 0.001, 4);
  ASSERT_TRUE(WritePointCloud((dir() / "scan.ply").string(), cloud).ok());
  FitCommand command;
  command.scan = (dir() / "scan.ply").string();
  command.out_mesh = (dir() / "fit.ply").string();
  command.report_json = (dir() / "report.json").string();
  command.units = "mm";
  command.up_axis = "y";
  command.progress = true;
  std::ostringstream out, progress;
  const absl::Status status = RunFit(client, command, out, progress);
  ASSERT_TRUE(status.ok()) << status;
  EXPECT_THAT(out.str(), HasSubstr("scan-to-model"));
  absl::StatusOr<TriangleMesh> mesh = ReadMesh(command.out_mesh);
  ASSERT_TRUE(mesh.ok()) << mesh.status();
  EXPECT_EQ(mesh->vertices.rows(), model->num_vertices());
  // The mesh comes back in the scan's units: millimetres, a 1.7 m body.
  const double height = mesh->vertices.col(1).maxCoeff() - mesh->vertices.col(1).minCoeff();
  EXPECT_GT(height, 1000.0);
  std::ifstream json_file(command.report_json);
  const nlohmann::json j = nlohmann::json::parse(json_file);
  EXPECT_EQ(j["points"], 3000);
  EXPECT_EQ(j["summary"]["units_used"], "UNITS_MILLIMETRES");
  EXPECT_TRUE(j["shape"]["coefficients"].is_array());
  // A body alone: no plane removed, and the summary says so.
  EXPECT_THAT(out.str(), HasSubstr("planes 0 removed (0 points)"));
  EXPECT_EQ(j["summary"]["planes_removed"], 0);
  EXPECT_EQ(j["summary"]["plane_points_removed"], 0);

  command.scan = (dir() / "missing.ply").string();
  EXPECT_EQ(RunFit(client, command, out, progress).code(), absl::StatusCode::kNotFound);
}

TEST(FitRequestTest, KeepPlanesTurnsPlaneRemovalOff) {
  FitCommand command;
  absl::StatusOr<v1::FitRequest> request = MakeFitRequest(command, PointCloud());
  ASSERT_TRUE(request.ok()) << request.status();
  EXPECT_FALSE(request->options().has_remove_planes());  // the server's default: removal on
  command.keep_planes = true;
  request = MakeFitRequest(command, PointCloud());
  ASSERT_TRUE(request.ok()) << request.status();
  ASSERT_TRUE(request->options().has_remove_planes());
  EXPECT_FALSE(request->options().remove_planes());
}

TEST(FitReportTest, SummaryHasThePlanesRemoved) {
  v1::FitResponse response;
  response.mutable_summary()->set_outlier_fraction(0.02);
  response.mutable_summary()->set_planes_removed(2);
  response.mutable_summary()->set_plane_points_removed(10500);
  const nlohmann::json j = FitReportJson("scan.ply", 40000, response, 12.5);
  EXPECT_EQ(j["summary"]["outlier_fraction"], 0.02);
  EXPECT_EQ(j["summary"]["planes_removed"], 2);
  EXPECT_EQ(j["summary"]["plane_points_removed"], 10500);
}

// A scan of the toy body standing on a floor (20% of its points): the server leaves the floor
// out and the summary, printed and in the report, counts it; with keep_planes it stays in.
TEST_F(FitCommandTest, AFloorIsRemovedUnlessKeepPlanes) {
  std::unique_ptr<Server> s = StartLoopbackServer();
  ASSERT_TRUE(s);
  BodyModelClient client = ConnectClient("127.0.0.1:" + std::to_string(s->port()));
  const std::shared_ptr<const BodyModel> model = ToyModel();
  absl::StatusOr<SyntheticScan> scan = testutil::ScanOnAFloor(*model, 3000, 0.2, 7);
  ASSERT_TRUE(scan.ok()) << scan.status();
  ASSERT_EQ(scan->num_floor_points, 600);
  ASSERT_TRUE(WritePointCloud((dir() / "floor.ply").string(), scan->cloud).ok());
  FitCommand command;
  command.scan = (dir() / "floor.ply").string();
  command.report_json = (dir() / "report.json").string();
  command.units = "mm";
  command.up_axis = "y";
  command.max_iterations = 1;
  std::ostringstream out, progress;
  absl::Status status = RunFit(client, command, out, progress);
  ASSERT_TRUE(status.ok()) << status;
  std::ifstream report(command.report_json);
  nlohmann::json j = nlohmann::json::parse(report);
  EXPECT_EQ(j["points"], 3600);
  EXPECT_EQ(j["summary"]["planes_removed"], 1);
  // The floor's points, and at most the few body points on it (the soles).
  const int removed = j["summary"]["plane_points_removed"].get<int>();
  EXPECT_GE(removed, 0.95 * scan->num_floor_points);
  EXPECT_LE(removed, scan->num_floor_points + 0.05 * scan->num_surface_points);
  EXPECT_THAT(out.str(), HasSubstr(absl::StrCat("planes 1 removed (", removed, " points)")));

  command.keep_planes = true;
  out.str("");
  status = RunFit(client, command, out, progress);
  ASSERT_TRUE(status.ok()) << status;
  std::ifstream report_kept(command.report_json);
  j = nlohmann::json::parse(report_kept);
  EXPECT_EQ(j["summary"]["planes_removed"], 0);
  EXPECT_EQ(j["summary"]["plane_points_removed"], 0);
  EXPECT_THAT(out.str(), HasSubstr("planes 0 removed (0 points)"));
}

TEST(BenchTest, MixedLoadReportsThroughputAndErrorsByCode) {
  server::ServerOptions options = TestOptions("127.0.0.1:0");
  options.workers = 1;
  options.queue_capacity = 0;  // concurrency above the workers: some RESOURCE_EXHAUSTED
  std::unique_ptr<Server> s = StartLoopbackServer(options);
  ASSERT_TRUE(s);
  BodyModelClient client = ConnectClient("127.0.0.1:" + std::to_string(s->port()));
  BenchConfig config;
  ASSERT_TRUE(ParseMix("fit=1,animate=1,synth=2", &config).ok());
  EXPECT_EQ(ParseMix("fit=1,walk=2", &config).code(), absl::StatusCode::kInvalidArgument);
  EXPECT_EQ(ParseMix("fit=0", &config).code(), absl::StatusCode::kInvalidArgument);
  ASSERT_TRUE(ParseMix("fit=1,animate=1,synth=2", &config).ok());
  config.concurrency = 4;
  config.duration_s = 1.5;
  config.fit_points = 1000;
  absl::StatusOr<BenchReport> report = RunBench(client, config);
  ASSERT_TRUE(report.ok()) << report.status();
  EXPECT_GT(report->requests, 0);
  EXPECT_GT(report->throughput_rps, 0);
  for (const auto& [code, n] : report->errors) {
    EXPECT_EQ(code, "RESOURCE_EXHAUSTED") << n;  // the only expected failure
  }
  EXPECT_GT(report->ops["synth"].requests, 0);
  const nlohmann::json j = ToJson(*report);
  for (const char* key : {"requests", "throughput_rps", "p50_ms", "p90_ms", "p99_ms", "errors"}) {
    EXPECT_TRUE(j.contains(key)) << key;
  }
}

}  // namespace
}  // namespace symscape::client
