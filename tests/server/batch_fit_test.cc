// Batch fitting in the client: collecting scans, calls in flight over two replicas, outputs and
// summary, resumption, failures recorded per scan, and a write error (file size limit) in the
// real binary leaving no final-named partial file.
#include "client/batch_fit.h"

#include <fcntl.h>
#include <signal.h>
#include <sys/resource.h>
#include <sys/wait.h>
#include <unistd.h>

#include <chrono>
#include <filesystem>
#include <fstream>
#include <map>
#include <sstream>
#include <string>
#include <thread>
#include <vector>

#include <gmock/gmock.h>
#include <gtest/gtest.h>
#include <nlohmann/json.hpp>

#include "absl/strings/str_split.h"
#include "client/body_model_client.h"
#include "client/channel.h"
#include "client/progress.h"
#include "server/server.h"
#include "server_process.h"
#include "symscape/scan_io.h"
#include "symscape/scan_synth.h"
#include "test_server.h"
#include "testutil/files.h"
#include "testutil/synthetic_scan.h"
#include "testutil/toy_body.h"

namespace symscape::client {
namespace {

namespace fs = std::filesystem;
using server::BinDir;
using server::ConnectClient;
using server::Server;
using server::StartLoopbackServer;
using server::TestOptions;
using server::ToyModel;
using ::testing::HasSubstr;
using ::testing::Not;

std::string ReadText(const fs::path& path) {
  std::ifstream in(path, std::ios::binary);
  std::stringstream s;
  s << in.rdbuf();
  return s.str();
}

void WriteText(const fs::path& path, const std::string& text) {
  std::ofstream(path, std::ios::binary) << text;
}

// Files left under `dir` with a temporary name (".tmp." anywhere in the name).
std::vector<std::string> TemporaryFiles(const fs::path& dir) {
  std::vector<std::string> found;
  for (const fs::directory_entry& e : fs::recursive_directory_iterator(dir)) {
    if (e.path().filename().string().find(".tmp.") != std::string::npos) {
      found.push_back(e.path().string());
    }
  }
  return found;
}

class BatchFitTest : public testutil::TempDirTest {
 protected:
  void SetUp() override {
    TempDirTest::SetUp();
    fs::create_directories(dir() / "scans");
  }

  // Scan `i`: the toy body in a mild pose of its own, sampled with seed i, in millimetres.
  void WriteScan(int i, const std::string& name) {
    const std::shared_ptr<const BodyModel> model = ToyModel();
    Pose pose = Pose::Rest(model->num_parts());
    for (size_t b = 1; b < pose.rotations.size(); ++b) {
      pose.rotations[b] = Eigen::Vector3d(0.04 * std::sin(b + i), 0.0, 0.04 * std::cos(b * i));
    }
    ShapeParams shape;
    shape.coefficients = Eigen::VectorXd::Zero(2);
    shape.coefficients[0] = 0.3 * (i % 3 - 1) * std::sqrt(model->data().shape_variances[0]);
    absl::StatusOr<Vertices> mesh = model->Synthesize(shape, pose);
    ASSERT_TRUE(mesh.ok()) << mesh.status();
    PointCloud cloud;
    cloud.points = 1000.0 * testutil::SampleSurface(*mesh, model->body().faces, 600, 0.001,
                                                    static_cast<uint32_t>(100 + i));
    ASSERT_TRUE(WritePointCloud((dir() / "scans" / name).string(), cloud).ok());
  }

  // Small fits so that a batch takes seconds: few iterations, known units and axis.
  BatchFitCommand Command() const {
    BatchFitCommand c;
    c.inputs = {(dir() / "scans").string()};
    c.out_dir = (dir() / "out").string();
    c.fit.units = "mm";
    c.fit.up_axis = "y";
    c.fit.max_iterations = 1;
    c.fit.timeout_s = 60;
    c.progress_style = ProgressReporter::Style::kLines;
    c.progress_interval_s = 0.05;
    return c;
  }
};

TEST_F(BatchFitTest, CollectsScansFromDirectoriesListsAndFiles) {
  fs::create_directories(dir() / "scans" / "sub" / "deeper");
  fs::create_directories(dir() / "scans" / "out");
  for (const char* name : {"b.ply", "a.PCD", "c.xyz", "notes.txt", "sub/d.obj", "sub/deeper/e.ply",
                           "out/old_fit.ply"}) {
    WriteText(dir() / "scans" / name, "x");
  }
  const std::string scans = (dir() / "scans").string();
  absl::StatusOr<std::vector<ScanInput>> flat = CollectScans({scans}, {}, false);
  ASSERT_TRUE(flat.ok()) << flat.status();
  std::vector<std::string> stems;
  for (const ScanInput& s : *flat) stems.push_back(s.stem);
  // Sorted, by extension (.txt only when named explicitly), not below the directory.
  EXPECT_EQ(stems, (std::vector<std::string>{"a", "b", "c"}));

  absl::StatusOr<std::vector<ScanInput>> deep =
      CollectScans({scans}, {}, true, (dir() / "scans" / "out").string());
  ASSERT_TRUE(deep.ok()) << deep.status();
  stems.clear();
  for (const ScanInput& s : *deep) stems.push_back(s.stem);
  // The output directory's meshes are never inputs.
  EXPECT_EQ(stems, (std::vector<std::string>{"a", "b", "c", "sub/d", "sub/deeper/e"}));

  WriteText(dir() / "list.txt", "# scans of day 1\n\n  " + scans + "/b.ply  \n" + scans +
                                    "/notes.txt\n" + scans + "/sub/d.obj\n#" + scans + "/c.xyz\n");
  absl::StatusOr<std::vector<ScanInput>> listed =
      CollectScans({"@" + (dir() / "list.txt").string(), scans + "/b.ply"}, {}, false);
  ASSERT_TRUE(listed.ok()) << listed.status();
  stems.clear();
  for (const ScanInput& s : *listed) stems.push_back(s.stem);
  EXPECT_EQ(stems, (std::vector<std::string>{"b", "notes", "d"}));  // b.ply named twice: once

  WriteText(dir() / "bad_list.txt", scans + "/b.ply\n" + scans + "/missing.ply\n");
  absl::StatusOr<std::vector<ScanInput>> missing =
      CollectScans({}, {(dir() / "bad_list.txt").string()}, false);
  EXPECT_EQ(missing.status().code(), absl::StatusCode::kNotFound);
  EXPECT_THAT(missing.status().message(), HasSubstr("bad_list.txt:2: "));
  EXPECT_THAT(missing.status().message(), HasSubstr("missing.ply"));

  // b.ply and sub/b.pcd would both write b.ply/b.json.
  WriteText(dir() / "scans" / "sub" / "b.pcd", "x");
  absl::StatusOr<std::vector<ScanInput>> clash =
      CollectScans({scans, scans + "/sub/b.pcd"}, {}, false);
  EXPECT_EQ(clash.status().code(), absl::StatusCode::kInvalidArgument);
  EXPECT_THAT(clash.status().message(), HasSubstr("b.pcd"));

  EXPECT_EQ(
      CollectScans({(dir() / "scans" / "sub" / "deeper").string() + "/../deeper/none"}, {}, false)
          .status()
          .code(),
      absl::StatusCode::kNotFound);
  EXPECT_EQ(CollectScans({scans + "/notes.doc"}, {}, false).status().code(),
            absl::StatusCode::kNotFound);
  WriteText(dir() / "scans" / "notes.doc", "x");
  EXPECT_EQ(CollectScans({scans + "/notes.doc"}, {}, false).status().code(),
            absl::StatusCode::kInvalidArgument);
  fs::create_directories(dir() / "empty");
  EXPECT_EQ(CollectScans({(dir() / "empty").string()}, {}, false).status().code(),
            absl::StatusCode::kInvalidArgument);
  EXPECT_EQ(CollectScans({scans}, {}, false, scans).status().code(),
            absl::StatusCode::kInvalidArgument);  // the output directory as an input

  EXPECT_EQ(CountServers("127.0.0.1:1"), 1);
  EXPECT_EQ(CountServers("a:1, b:2,c:3,"), 3);
  EXPECT_EQ(CountServers("dns:///svc:50051"), 1);
}

TEST_F(BatchFitTest, ProgressShowsCountsRateAndEta) {
  ProgressCounts c;
  c.total = 40;
  c.ok = 10;
  c.failed = 2;
  c.skipped = 8;
  // 12 fitted in 6 s: 2 scans/s, 20 left: 10 s.
  EXPECT_EQ(FormatProgress(c, 6.0, 10),
            "[=====>    ] 20/40  ok 10  failed 2  skipped 8  2.00 scans/s  ETA 0:00:10");
  EXPECT_EQ(FormatProgress(c, 6.0, 0),
            "20/40  ok 10  failed 2  skipped 8  2.00 scans/s  ETA 0:00:10");
  c.ok = c.failed = 0;
  EXPECT_THAT(FormatProgress(c, 1.0, 0), HasSubstr("ETA ?"));  // nothing fitted yet
  c.ok = 32;
  EXPECT_THAT(FormatProgress(c, 1.0, 4), HasSubstr("[====] 40/40"));
  EXPECT_EQ(FormatDuration(3725.2), "1:02:06");
  EXPECT_EQ(FormatDuration(-1), "?");

  std::ostringstream bar;
  ProgressReporter reporter(bar, ProgressReporter::Style::kBar, 10);
  c = ProgressCounts{};
  c.total = 2;
  reporter.Update(c);
  c.ok = 2;
  reporter.Finish(c);
  EXPECT_EQ(bar.str().front(), '\r');
  EXPECT_EQ(bar.str().back(), '\n');
  EXPECT_THAT(bar.str(), HasSubstr("2/2  ok 2"));
}

TEST_F(BatchFitTest, FitsWithCallsInFlightOverTwoReplicasThenResumes) {
  std::unique_ptr<Server> a = StartLoopbackServer();
  std::unique_ptr<Server> b = StartLoopbackServer();
  ASSERT_TRUE(a && b);
  const std::string servers =
      "127.0.0.1:" + std::to_string(a->port()) + ",127.0.0.1:" + std::to_string(b->port());
  BodyModelClient client = ConnectClient(servers);
  // round_robin picks only among the replicas it has connected to: on a loaded machine the
  // second connection can come up after the batch has sent every fit to the first. Calls until
  // both replicas have answered one put both in the rotation (bounded, so a replica that never
  // connects fails the test below instead of hanging it).
  for (int i = 0; i < 200 && (a->service().calls() == 0 || b->service().calls() == 0); ++i) {
    ASSERT_TRUE(client.GetModelInfo(10.0).ok());
  }
  const uint64_t warm_a = a->service().calls(), warm_b = b->service().calls();
  for (int i = 0; i < 5; ++i) WriteScan(i, "scan_" + std::to_string(i) + ".ply");
  BatchFitCommand command = Command();
  command.server = servers;  // in flight: 2 servers x (2 workers + 1)

  std::ostringstream out, progress;
  absl::StatusOr<BatchFitReport> report = RunBatchFit(client, command, out, progress);
  ASSERT_TRUE(report.ok()) << report.status();
  EXPECT_EQ(report->in_flight, 6);
  EXPECT_EQ(report->ok, 5) << out.str();
  EXPECT_EQ(report->failed + report->skipped + report->not_run, 0);
  // One GetModelInfo and five fits, spread over both replicas.
  const uint64_t warm = warm_a + warm_b;
  EXPECT_EQ(a->service().calls() + b->service().calls(), warm + 6u);
  EXPECT_GE(a->service().calls() - warm_a, 2u);
  EXPECT_GE(b->service().calls() - warm_b, 2u);
  const fs::path out_dir = dir() / "out";
  for (int i = 0; i < 5; ++i) {
    const std::string stem = "scan_" + std::to_string(i);
    absl::StatusOr<TriangleMesh> mesh = ReadMesh((out_dir / (stem + ".ply")).string());
    ASSERT_TRUE(mesh.ok()) << mesh.status();
    EXPECT_EQ(mesh->vertices.rows(), ToyModel()->num_vertices());
    const nlohmann::json j = nlohmann::json::parse(ReadText(out_dir / (stem + ".json")));
    EXPECT_EQ(j["points"], 600);
    EXPECT_EQ(j["summary"]["units_used"], "UNITS_MILLIMETRES");
    EXPECT_EQ(j["batch"]["outputs"][0]["file"], stem + ".ply");
    EXPECT_EQ(j["batch"]["outputs"][0]["bytes"], fs::file_size(out_dir / (stem + ".ply")));
    EXPECT_EQ(j["batch"]["input"]["bytes"], fs::file_size(dir() / "scans" / (stem + ".ply")));
  }
  EXPECT_THAT(TemporaryFiles(dir()), ::testing::IsEmpty());
  const std::vector<std::string> lines =
      absl::StrSplit(ReadText(out_dir / "summary.csv"), '\n', absl::SkipEmpty());
  ASSERT_EQ(lines.size(), 6u);
  EXPECT_THAT(lines[0], HasSubstr("scan,stem,status,code,message,points"));
  EXPECT_THAT(lines[0],
              HasSubstr(",outlier_fraction,planes_removed,plane_points_removed,solver_s,"));
  EXPECT_THAT(lines[1], HasSubstr(",scan_0,ok,,,600,1,"));
  EXPECT_THAT(out.str(), HasSubstr("5 ok, 0 skipped (already done), 0 failed, 0 not run"));
  EXPECT_THAT(progress.str(), HasSubstr("progress: 5/5  ok 5  failed 0  skipped 0"));

  // A rerun fits nothing: only GetModelInfo reaches a server.
  report = RunBatchFit(client, command, out, progress);
  ASSERT_TRUE(report.ok()) << report.status();
  EXPECT_EQ(report->skipped, 5);
  EXPECT_EQ(report->ok, 0);
  EXPECT_EQ(a->service().calls() + b->service().calls(), warm + 7u);
  // Skipped scans keep their metrics in the summary.
  EXPECT_THAT(ReadText(out_dir / "summary.csv"), HasSubstr(",scan_3,skipped,,,600,0,"));
  EXPECT_TRUE(RunFitCommand(client, command, out, progress).ok());

  // Only the scans whose outputs are incomplete or stale are refitted: a deleted report, a
  // truncated mesh, an input rewritten since (new size and mtime).
  fs::remove(out_dir / "scan_1.json");
  fs::resize_file(out_dir / "scan_2.ply", fs::file_size(out_dir / "scan_2.ply") / 2);
  WriteScan(40, "scan_4.ply");
  const uint64_t calls_before = a->service().calls() + b->service().calls();
  report = RunBatchFit(client, command, out, progress);
  ASSERT_TRUE(report.ok()) << report.status();
  EXPECT_EQ(report->ok, 3);
  EXPECT_EQ(report->skipped, 2);
  EXPECT_EQ(a->service().calls() + b->service().calls(), calls_before + 4);
  for (int i : {1, 2, 4})
    EXPECT_EQ(report->scans[static_cast<size_t>(i)].outcome, ScanOutcome::kOk);
  EXPECT_TRUE(ReadMesh((out_dir / "scan_2.ply").string()).ok());

  // Other fit options make earlier outputs stale; --force refits regardless.
  command.fit.max_iterations = 2;
  command.in_flight = 2;
  command.summary = (dir() / "summary.tsv").string();
  command.inputs = {(dir() / "scans" / "scan_0.ply").string(),
                    (dir() / "scans" / "scan_3.ply").string()};
  report = RunBatchFit(client, command, out, progress);
  ASSERT_TRUE(report.ok()) << report.status();
  EXPECT_EQ(report->ok, 2);
  EXPECT_EQ(report->in_flight, 2);
  EXPECT_THAT(ReadText(dir() / "summary.tsv"), HasSubstr("scan\tstem\tstatus"));
  command.force = true;
  command.inputs = {(dir() / "scans" / "scan_0.ply").string()};
  report = RunBatchFit(client, command, out, progress);
  ASSERT_TRUE(report.ok()) << report.status();
  EXPECT_EQ(report->ok, 1);
}

TEST_F(BatchFitTest, ACorruptScanIsRecordedAsFailedAndTheOthersAreFitted) {
  std::unique_ptr<Server> s = StartLoopbackServer();
  ASSERT_TRUE(s);
  const std::string address = "127.0.0.1:" + std::to_string(s->port());
  BodyModelClient client = ConnectClient(address);
  WriteScan(0, "a.ply");
  WriteScan(1, "c.ply");
  WriteText(dir() / "scans" / "b.ply", "ply\nformat binary_little_endian 1.0\nelement vertex 9\n");
  BatchFitCommand command = Command();
  command.server = address;
  std::ostringstream out, progress;
  const absl::Status status = RunFitCommand(client, command, out, progress);
  EXPECT_EQ(status.code(), absl::StatusCode::kInvalidArgument) << status;
  EXPECT_THAT(status.message(), HasSubstr("1 of 3 scans failed"));
  EXPECT_THAT(status.message(), HasSubstr("b.ply"));
  const std::string summary = ReadText(dir() / "out" / "summary.csv");
  EXPECT_THAT(summary, HasSubstr(",a,ok,"));
  EXPECT_THAT(summary, HasSubstr(",b,failed,INVALID_ARGUMENT,"));
  EXPECT_THAT(summary, HasSubstr(",c,ok,"));
  EXPECT_FALSE(fs::exists(dir() / "out" / "b.json"));
  EXPECT_FALSE(fs::exists(dir() / "out" / "b.ply"));
  EXPECT_THAT(out.str(), HasSubstr("failed   "));

  // A failed scan is tried again by the next run; the fitted ones are not.
  absl::StatusOr<BatchFitReport> report = RunBatchFit(client, command, out, progress);
  ASSERT_TRUE(report.ok());
  EXPECT_EQ(report->skipped, 2);
  EXPECT_EQ(report->failed, 1);
}

// The cells of a summary.csv without quoted fields, by column name: one map per row.
std::vector<std::map<std::string, std::string>> SummaryRows(const std::string& csv) {
  const std::vector<std::string> lines = absl::StrSplit(csv, '\n', absl::SkipEmpty());
  std::vector<std::map<std::string, std::string>> rows;
  if (lines.empty()) return rows;
  const std::vector<std::string> header = absl::StrSplit(lines[0], ',');
  for (size_t i = 1; i < lines.size(); ++i) {
    const std::vector<std::string> cells = absl::StrSplit(lines[i], ',');
    std::map<std::string, std::string>& row = rows.emplace_back();
    for (size_t c = 0; c < header.size() && c < cells.size(); ++c) row[header[c]] = cells[c];
  }
  return rows;
}

// A scan standing on a floor and one without: the floor's plane and points are in the first's
// report and summary row, also when a rerun skips it; --keep-planes makes both stale, and the
// refit removes nothing.
TEST_F(BatchFitTest, PlanesRemovedAreInTheReportsAndTheSummary) {
  std::unique_ptr<Server> s = StartLoopbackServer();
  ASSERT_TRUE(s);
  const std::string address = "127.0.0.1:" + std::to_string(s->port());
  BodyModelClient client = ConnectClient(address);
  WriteScan(0, "body.ply");
  const std::shared_ptr<const BodyModel> model = ToyModel();
  absl::StatusOr<SyntheticScan> floor = testutil::ScanOnAFloor(*model, 600, 0.25, 3);
  ASSERT_TRUE(floor.ok()) << floor.status();
  ASSERT_EQ(floor->num_floor_points, 150);
  ASSERT_TRUE(WritePointCloud((dir() / "scans" / "floor.ply").string(), floor->cloud).ok());
  BatchFitCommand command = Command();
  command.server = address;
  std::ostringstream out, progress;
  absl::StatusOr<BatchFitReport> report = RunBatchFit(client, command, out, progress);
  ASSERT_TRUE(report.ok()) << report.status();
  ASSERT_EQ(report->ok, 2) << out.str();
  const fs::path out_dir = dir() / "out";
  const nlohmann::json j = nlohmann::json::parse(ReadText(out_dir / "floor.json"));
  EXPECT_EQ(j["summary"]["planes_removed"], 1);
  const int removed = j["summary"]["plane_points_removed"].get<int>();
  EXPECT_GE(removed, 0.9 * floor->num_floor_points);
  EXPECT_LE(removed, floor->num_floor_points + 0.1 * floor->num_surface_points);
  EXPECT_EQ(j["batch"]["request"]["keep_planes"], false);
  EXPECT_EQ(nlohmann::json::parse(ReadText(out_dir / "body.json"))["summary"]["planes_removed"], 0);
  // Rows in input order: body, floor.
  std::vector<std::map<std::string, std::string>> rows =
      SummaryRows(ReadText(out_dir / "summary.csv"));
  ASSERT_EQ(rows.size(), 2u);
  EXPECT_EQ(rows[0]["stem"], "body");
  EXPECT_EQ(rows[0]["planes_removed"], "0");
  EXPECT_EQ(rows[0]["plane_points_removed"], "0");
  EXPECT_EQ(rows[1]["stem"], "floor");
  EXPECT_EQ(rows[1]["planes_removed"], "1");
  EXPECT_EQ(rows[1]["plane_points_removed"], std::to_string(removed));

  // Skipped, the scans keep their counts (read back from their reports).
  report = RunBatchFit(client, command, out, progress);
  ASSERT_TRUE(report.ok()) << report.status();
  EXPECT_EQ(report->skipped, 2);
  EXPECT_EQ(report->scans[1].planes_removed, 1);
  EXPECT_EQ(report->scans[1].plane_points_removed, removed);
  rows = SummaryRows(ReadText(out_dir / "summary.csv"));
  ASSERT_EQ(rows.size(), 2u);
  EXPECT_EQ(rows[1]["status"], "skipped");
  EXPECT_EQ(rows[1]["planes_removed"], "1");
  EXPECT_EQ(rows[1]["plane_points_removed"], std::to_string(removed));

  command.fit.keep_planes = true;
  report = RunBatchFit(client, command, out, progress);
  ASSERT_TRUE(report.ok()) << report.status();
  EXPECT_EQ(report->ok, 2);
  EXPECT_EQ(report->scans[1].planes_removed, 0);
  EXPECT_EQ(report->scans[1].plane_points_removed, 0);
  const nlohmann::json kept = nlohmann::json::parse(ReadText(out_dir / "floor.json"));
  EXPECT_EQ(kept["summary"]["planes_removed"], 0);
  EXPECT_EQ(kept["batch"]["request"]["keep_planes"], true);
  rows = SummaryRows(ReadText(out_dir / "summary.csv"));
  ASSERT_EQ(rows.size(), 2u);
  EXPECT_EQ(rows[1]["planes_removed"], "0");
}

TEST_F(BatchFitTest, RefusesOutputsOverInputsAndBadFlags) {
  std::unique_ptr<Server> s = StartLoopbackServer();
  ASSERT_TRUE(s);
  BodyModelClient client = ConnectClient("127.0.0.1:" + std::to_string(s->port()));
  WriteScan(0, "a.ply");
  std::ostringstream out, progress;
  BatchFitCommand command = Command();
  command.inputs = {(dir() / "scans" / "a.ply").string()};
  command.out_dir = (dir() / "scans").string();  // a.ply's mesh would replace a.ply
  absl::Status status = RunFitCommand(client, command, out, progress);
  EXPECT_EQ(status.code(), absl::StatusCode::kInvalidArgument);
  EXPECT_THAT(status.message(), HasSubstr("would overwrite the scan"));

  command = Command();
  command.fit.report_json = "r.json";
  EXPECT_THAT(RunFitCommand(client, command, out, progress).message(), HasSubstr("--report"));
  command = Command();
  command.fit.units = "inch";
  EXPECT_THAT(RunFitCommand(client, command, out, progress).message(), HasSubstr("--units"));
  command = Command();
  command.summary = (dir() / "summary.txt").string();
  EXPECT_THAT(RunFitCommand(client, command, out, progress).message(), HasSubstr("--summary"));
  EXPECT_FALSE(fs::exists(dir() / "out" / "a.ply"));

  // One scan without --out-dir is the single-scan command.
  command = Command();
  command.inputs = {(dir() / "scans" / "a.ply").string()};
  command.out_dir.clear();
  EXPECT_FALSE(IsBatch(command));
  command.fit.out_mesh = (dir() / "single.ply").string();
  status = RunFitCommand(client, command, out, progress);
  ASSERT_TRUE(status.ok()) << status;
  EXPECT_TRUE(fs::exists(dir() / "single.ply"));
  command.inputs.push_back(command.inputs[0]);
  EXPECT_TRUE(IsBatch(command));
}

// The real binary with a file size limit (RLIMIT_FSIZE) and SIGXFSZ ignored, so that writes past
// the limit fail with EFBIG as they would on a full disk: no root, no special file system.
struct ChildResult {
  int exit_code = -1;
  std::string output;
};
ChildResult RunWithFileSizeLimit(std::vector<std::string> args, rlim_t limit_bytes,
                                 const fs::path& log) {
  std::vector<char*> argv;
  for (std::string& a : args) argv.push_back(a.data());
  argv.push_back(nullptr);
  const int log_fd = open(log.c_str(), O_WRONLY | O_CREAT | O_TRUNC | O_CLOEXEC, 0644);
  if (log_fd < 0) return {};
  const pid_t pid = fork();
  if (pid == 0) {
    // Only async-signal-safe calls between fork and exec (the parent has gRPC threads).
    struct sigaction ignore = {};
    ignore.sa_handler = SIG_IGN;
    sigaction(SIGXFSZ, &ignore, nullptr);
    const struct rlimit limit = {limit_bytes, limit_bytes};
    setrlimit(RLIMIT_FSIZE, &limit);
    dup2(log_fd, 1);
    dup2(log_fd, 2);
    execv(argv[0], argv.data());
    _exit(127);
  }
  close(log_fd);
  ChildResult result;
  int status = 0;
  if (pid > 0 && waitpid(pid, &status, 0) == pid && WIFEXITED(status)) {
    result.exit_code = WEXITSTATUS(status);
  }
  result.output = ReadText(log);
  return result;
}

TEST_F(BatchFitTest, AWriteErrorStopsTheBatchAndLeavesNoFinalNamedPartialFile) {
  const std::string client_binary = BinDir() + "/symscape-client";
  ASSERT_TRUE(fs::exists(client_binary)) << client_binary;
  std::unique_ptr<Server> s = StartLoopbackServer();
  ASSERT_TRUE(s);
  for (int i = 0; i < 3; ++i) WriteScan(i, "scan_" + std::to_string(i) + ".ply");
  const fs::path out_dir = dir() / "out";
  const std::vector<std::string> args = {client_binary,
                                         "--server",
                                         "127.0.0.1:" + std::to_string(s->port()),
                                         "fit",
                                         (dir() / "scans").string(),
                                         "--out-dir",
                                         out_dir.string(),
                                         "--in-flight",
                                         "1",
                                         "--units",
                                         "mm",
                                         "--up-axis",
                                         "y",
                                         "--max-iterations",
                                         "1"};
  // A toy mesh is several hundred KiB; 64 KiB stops its PLY, not the small summary.
  ChildResult r = RunWithFileSizeLimit(args, 64 << 10, dir() / "client.log");
  EXPECT_EQ(r.exit_code, 1) << r.output;
  EXPECT_THAT(r.output, HasSubstr((out_dir / "scan_0.ply").string()));
  EXPECT_THAT(r.output, HasSubstr("File too large"));
  EXPECT_THAT(r.output, HasSubstr("batch stopped after a write error"));
  for (int i = 0; i < 3; ++i) {
    const std::string stem = "scan_" + std::to_string(i);
    EXPECT_FALSE(fs::exists(out_dir / (stem + ".ply"))) << stem;
    EXPECT_FALSE(fs::exists(out_dir / (stem + ".json"))) << stem;
  }
  EXPECT_THAT(TemporaryFiles(out_dir), ::testing::IsEmpty());
  const std::string summary = ReadText(out_dir / "summary.csv");
  EXPECT_THAT(summary, HasSubstr(",scan_0,failed,"));
  EXPECT_THAT(summary, HasSubstr(",scan_1,not-run,ABORTED,"));
  EXPECT_THAT(summary, HasSubstr(",scan_2,not-run,ABORTED,"));

  // Without the limit the same command resumes and completes the batch.
  r = RunWithFileSizeLimit(args, RLIM_INFINITY, dir() / "client2.log");
  EXPECT_EQ(r.exit_code, 0) << r.output;
  EXPECT_THAT(r.output, Not(HasSubstr("failed:")));
  for (int i = 0; i < 3; ++i) {
    EXPECT_TRUE(fs::exists(out_dir / ("scan_" + std::to_string(i) + ".json"))) << i;
  }
  EXPECT_THAT(r.output, HasSubstr("3 ok, 0 skipped"));
}

}  // namespace
}  // namespace symscape::client
