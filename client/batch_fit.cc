#include "client/batch_fit.h"

#include <fcntl.h>
#include <sys/stat.h>
#include <unistd.h>

#include <algorithm>
#include <atomic>
#include <cctype>
#include <cerrno>
#include <chrono>
#include <condition_variable>
#include <filesystem>
#include <fstream>
#include <map>
#include <mutex>
#include <set>
#include <sstream>
#include <thread>
#include <utility>

#include <nlohmann/json.hpp>

#include "absl/strings/ascii.h"
#include "absl/strings/match.h"
#include "absl/strings/str_cat.h"
#include "absl/strings/str_format.h"
#include "absl/strings/str_split.h"
#include "symscape/array_file.h"
#include "symscape/scan_io.h"

namespace symscape::client {
namespace {

namespace fs = std::filesystem;
using Clock = std::chrono::steady_clock;

// Extensions a directory walk picks up. Explicit files may use any extension the reader knows
// (.txt and .pts too): in a directory those are more often notes than scans.
bool IsScanFileName(const fs::path& path) {
  const std::string ext = absl::AsciiStrToLower(path.extension().string());
  return ext == ".ply" || ext == ".pcd" || ext == ".obj" || ext == ".xyz";
}

absl::Status FsError(const std::error_code& ec, const std::string& what) {
  // std::filesystem reports OS errors in the generic (errno) category.
  return absl::ErrnoToStatus(ec.value(), what);
}

// The key under which a path is deduplicated and compared with outputs.
std::string CanonicalKey(const fs::path& path) {
  std::error_code ec;
  const fs::path canonical = fs::weakly_canonical(fs::absolute(path), ec);
  return ec ? fs::absolute(path).lexically_normal().string() : canonical.string();
}

class ScanCollector {
 public:
  ScanCollector(bool recursive, std::string exclude_key)
      : recursive_(recursive), exclude_key_(std::move(exclude_key)) {}

  // `origin` prefixes errors: "" for a command-line argument, "list.txt:3: " for a list entry.
  absl::Status AddPath(const std::string& path, const std::string& origin) {
    if (path.empty()) return absl::InvalidArgumentError(absl::StrCat(origin, "empty scan path"));
    std::error_code ec;
    const fs::file_status status = fs::status(path, ec);
    if (ec || !fs::exists(status)) {
      if (ec && ec != std::errc::no_such_file_or_directory) {
        return FsError(ec, absl::StrCat(origin, "cannot read '", path, "'"));
      }
      return absl::NotFoundError(absl::StrCat(origin, "scan '", path, "' does not exist"));
    }
    if (fs::is_directory(status)) return AddDirectory(path, origin);
    if (!ScanFormatFromPath(path).ok()) {
      return absl::InvalidArgumentError(absl::StrCat(
          origin, "'", path, "' is not a scan file (.ply, .pcd, .obj, .xyz, .txt, .pts)"));
    }
    return AddScan(fs::path(path), fs::path(path).stem().string());
  }

  absl::Status AddList(const std::string& list_path) {
    std::ifstream in(list_path);
    if (!in) {
      const int error = errno;
      std::error_code ec;
      if (!fs::exists(list_path, ec)) {
        return absl::NotFoundError(absl::StrCat("scan list '", list_path, "' does not exist"));
      }
      return absl::ErrnoToStatus(error, absl::StrCat("cannot read scan list '", list_path, "'"));
    }
    std::string line;
    int number = 0;
    while (std::getline(in, line)) {
      ++number;
      const std::string entry(absl::StripAsciiWhitespace(line));
      if (entry.empty() || entry[0] == '#') continue;
      if (absl::Status s = AddPath(entry, absl::StrCat(list_path, ":", number, ": ")); !s.ok()) {
        return s;
      }
    }
    if (in.bad()) {
      return absl::DataLossError(absl::StrCat("reading scan list '", list_path, "' failed"));
    }
    return absl::OkStatus();
  }

  absl::StatusOr<std::vector<ScanInput>> Take() && {
    if (scans_.empty()) {
      return absl::InvalidArgumentError(
          "no scans to fit: the inputs name no .ply, .pcd, .obj or .xyz file");
    }
    return std::move(scans_);
  }

 private:
  absl::Status AddDirectory(const std::string& dir, const std::string& origin) {
    if (CanonicalKey(dir) == exclude_key_) {
      return absl::InvalidArgumentError(
          absl::StrCat(origin, "'", dir,
                       "' is the output directory: give the scans and the outputs separate "
                       "directories (the meshes are .ply files too)"));
    }
    // (output stem, path) pairs, sorted by stem so a batch runs in a stable, readable order.
    std::vector<std::pair<std::string, fs::path>> found;
    std::error_code ec;
    if (recursive_) {
      fs::recursive_directory_iterator it(dir, fs::directory_options::none, ec);
      for (; !ec && it != fs::recursive_directory_iterator(); it.increment(ec)) {
        const fs::directory_entry& entry = *it;
        std::error_code entry_ec;
        if (entry.is_directory(entry_ec)) {
          // Outputs of an earlier run below the inputs must not become inputs.
          if (CanonicalKey(entry.path()) == exclude_key_) it.disable_recursion_pending();
          continue;
        }
        if (!entry.is_regular_file(entry_ec) || !IsScanFileName(entry.path())) continue;
        const fs::path relative = entry.path().lexically_relative(dir);
        found.emplace_back((relative.parent_path() / relative.stem()).generic_string(),
                           entry.path());
      }
    } else {
      fs::directory_iterator it(dir, ec);
      for (; !ec && it != fs::directory_iterator(); it.increment(ec)) {
        std::error_code entry_ec;
        if (!it->is_regular_file(entry_ec) || !IsScanFileName(it->path())) continue;
        found.emplace_back(it->path().stem().string(), it->path());
      }
    }
    if (ec) return FsError(ec, absl::StrCat(origin, "cannot list directory '", dir, "'"));
    std::sort(found.begin(), found.end());
    for (const auto& [stem, path] : found) {
      if (absl::Status s = AddScan(path, stem); !s.ok()) return s;
    }
    return absl::OkStatus();
  }

  absl::Status AddScan(const fs::path& path, const std::string& stem) {
    if (!seen_.insert(CanonicalKey(path)).second) return absl::OkStatus();  // named twice
    const auto [it, inserted] = stems_.emplace(stem, path.string());
    if (!inserted) {
      return absl::InvalidArgumentError(
          absl::StrCat("'", it->second, "' and '", path.string(), "' would both be written as '",
                       stem, ".ply/.json': rename one or fit them in separate batches"));
    }
    scans_.push_back({path.string(), stem});
    return absl::OkStatus();
  }

  bool recursive_;
  std::string exclude_key_;
  std::set<std::string> seen_;
  std::map<std::string, std::string> stems_;  // stem -> the scan that took it
  std::vector<ScanInput> scans_;
};

struct InputStamp {
  uint64_t bytes = 0;
  int64_t mtime_ns = 0;
};

absl::StatusOr<InputStamp> StampOf(const std::string& path) {
  struct stat st;
  if (stat(path.c_str(), &st) != 0) {
    return absl::ErrnoToStatus(errno, absl::StrCat("cannot stat '", path, "'"));
  }
  return InputStamp{static_cast<uint64_t>(st.st_size),
                    static_cast<int64_t>(st.st_mtim.tv_sec) * 1000000000 + st.st_mtim.tv_nsec};
}

// What a report must match to count as current: the options that change the fit. The call
// timeout and the in-flight count do not.
nlohmann::json RequestFingerprint(const FitCommand& fit) {
  return {{"units", fit.units},
          {"up_axis", fit.up_axis},
          {"shape_components", fit.shape_components},
          {"max_iterations", fit.max_iterations},
          {"time_limit_s", fit.time_limit_s},
          {"partial", fit.partial},
          {"registration", fit.registration},
          {"keep_planes", fit.keep_planes}};
}

struct Context {
  const BatchFitCommand* command = nullptr;
  BodyModelClient* client = nullptr;
  fs::path out_dir;
  Faces faces;
  std::string model_digest;
  nlohmann::json request;
};

fs::path MeshPath(const Context& ctx, const ScanInput& in) {
  return ctx.out_dir / (in.stem + ".ply");
}
fs::path RegistrationPath(const Context& ctx, const ScanInput& in) {
  return ctx.out_dir / (in.stem + ".registration.ply");
}
fs::path ReportPath(const Context& ctx, const ScanInput& in) {
  return ctx.out_dir / (in.stem + ".json");
}

void MetricsFromReport(const nlohmann::json& j, ScanResult* r) {
  const nlohmann::json& s = j.at("summary");
  r->points = j.at("points").get<int>();
  r->termination = s.at("termination").get<std::string>();
  r->scan_to_model_mean_mm = s.at("scan_to_model").at("mean_mm").get<double>();
  r->scan_to_model_median_mm = s.at("scan_to_model").at("median_mm").get<double>();
  r->scan_to_model_p95_mm = s.at("scan_to_model").at("p95_mm").get<double>();
  r->model_to_scan_mean_mm = s.at("model_to_scan").at("mean_mm").get<double>();
  r->outlier_fraction = s.at("outlier_fraction").get<double>();
  r->planes_removed = s.at("planes_removed").get<int>();
  r->plane_points_removed = s.at("plane_points_removed").get<int>();
  r->solver_s = s.at("seconds").get<double>();
  r->round_trip_ms = j.at("round_trip_ms").get<double>();
  r->has_metrics = true;
}

// True when the scan's report exists, was written for this input, request and model, and every
// mesh it lists is there with its recorded size. Anything unreadable or odd means "refit".
bool CompleteFromEarlierRun(const Context& ctx, const ScanInput& in, ScanResult* result) {
  const fs::path report_path = ReportPath(ctx, in);
  std::ifstream file(report_path);
  if (!file) return false;
  const nlohmann::json j = nlohmann::json::parse(file, nullptr, /*allow_exceptions=*/false);
  if (j.is_discarded() || !j.is_object()) return false;
  absl::StatusOr<InputStamp> stamp = StampOf(in.path);
  if (!stamp.ok()) return false;
  try {
    const nlohmann::json& batch = j.at("batch");
    if (batch.at("input").at("bytes").get<uint64_t>() != stamp->bytes ||
        batch.at("input").at("mtime_ns").get<int64_t>() != stamp->mtime_ns ||
        batch.at("request") != ctx.request ||
        batch.at("model_digest").get<std::string>() != ctx.model_digest) {
      return false;
    }
    const nlohmann::json& outputs = batch.at("outputs");
    if (!outputs.is_array() || outputs.empty()) return false;
    for (const nlohmann::json& o : outputs) {
      std::error_code ec;
      const fs::path mesh = report_path.parent_path() / o.at("file").get<std::string>();
      const uintmax_t size = fs::file_size(mesh, ec);
      if (ec || size != o.at("bytes").get<uint64_t>()) return false;
    }
    MetricsFromReport(j, result);
  } catch (const nlohmann::json::exception&) {
    return false;
  }
  result->outcome = ScanOutcome::kSkipped;
  return true;
}

bool Retryable(absl::StatusCode code) {
  return code == absl::StatusCode::kResourceExhausted || code == absl::StatusCode::kUnavailable;
}

struct WrittenMesh {
  std::string file;  // relative to the report's directory
  uintmax_t bytes = 0;
};

absl::StatusOr<WrittenMesh> WriteDurableMesh(const fs::path& path, const Vertices& vertices,
                                             const Faces& faces) {
  if (absl::Status s = WriteMesh(path.string(), vertices, faces); !s.ok()) return s;
  std::error_code ec;
  const uintmax_t bytes = fs::file_size(path, ec);
  if (ec) return FsError(ec, absl::StrCat("cannot stat ", path.string()));
  return WrittenMesh{path.filename().string(), bytes};
}

// Fits one scan and writes its outputs. `*write_error` is set when the failure was in writing.
ScanResult FitOne(const Context& ctx, const ScanInput& in, bool* write_error) {
  const FitCommand& fit = ctx.command->fit;
  ScanResult result;
  result.input = in;
  result.mesh = MeshPath(ctx, in).string();
  result.report = ReportPath(ctx, in).string();
  auto fail = [&](absl::Status status) {
    result.outcome = ScanOutcome::kFailed;
    result.status = std::move(status);
    return result;
  };

  // The stamp before the read: a scan rewritten while it is read gets refitted next time.
  absl::StatusOr<InputStamp> stamp = StampOf(in.path);
  if (!stamp.ok()) return fail(stamp.status());
  absl::StatusOr<PointCloud> cloud = ReadPointCloud(in.path);
  if (!cloud.ok()) return fail(cloud.status());
  absl::StatusOr<v1::FitRequest> request = MakeFitRequest(fit, *cloud);
  if (!request.ok()) return fail(request.status());
  result.points = cloud->size();
  cloud = PointCloud();  // the request holds the points now

  absl::StatusOr<v1::FitResponse> response;
  double round_trip_ms = 0;
  for (;;) {
    ++result.attempts;
    const Clock::time_point t0 = Clock::now();
    response = ctx.client->Fit(*request, fit.timeout_s);
    round_trip_ms = std::chrono::duration<double, std::milli>(Clock::now() - t0).count();
    if (response.ok() || !Retryable(response.status().code()) ||
        result.attempts > ctx.command->retries) {
      break;
    }
    const double backoff_s = std::min(8.0, 0.5 * static_cast<double>(1 << (result.attempts - 1)));
    std::this_thread::sleep_for(std::chrono::duration<double>(backoff_s));
  }
  if (!response.ok()) return fail(response.status());
  absl::StatusOr<Vertices> mesh = UnpackMesh(response->mesh());
  if (!mesh.ok()) return fail(mesh.status());
  absl::StatusOr<Vertices> registration;
  const bool has_registration = fit.registration && response->registration().num_vertices() > 0;
  if (has_registration) {
    registration = UnpackMesh(response->registration());
    if (!registration.ok()) return fail(registration.status());
  }

  // From here on a failure is the output location's, not the scan's.
  auto write_failed = [&](const absl::Status& status) {
    *write_error = true;
    return fail(status);
  };
  const fs::path report_path = ReportPath(ctx, in);
  std::error_code ec;
  fs::create_directories(report_path.parent_path(), ec);
  if (ec) {
    return write_failed(
        FsError(ec, absl::StrCat("cannot create directory ", report_path.parent_path().string())));
  }
  // An older report goes first: until the new one is in place the scan must read as not done,
  // whatever happens to the meshes in between.
  if (unlink(report_path.c_str()) != 0 && errno != ENOENT) {
    return write_failed(
        absl::ErrnoToStatus(errno, absl::StrCat("cannot remove the old ", report_path.string())));
  }
  nlohmann::json outputs = nlohmann::json::array();
  absl::StatusOr<WrittenMesh> written = WriteDurableMesh(MeshPath(ctx, in), *mesh, ctx.faces);
  if (!written.ok()) return write_failed(written.status());
  outputs.push_back({{"file", written->file}, {"bytes", written->bytes}});
  if (has_registration) {
    written = WriteDurableMesh(RegistrationPath(ctx, in), *registration, ctx.faces);
    if (!written.ok()) return write_failed(written.status());
    outputs.push_back({{"file", written->file}, {"bytes", written->bytes}});
  }
  nlohmann::json report = FitReportJson(in.path, result.points, *response, round_trip_ms);
  report["batch"] = {{"input", {{"bytes", stamp->bytes}, {"mtime_ns", stamp->mtime_ns}}},
                     {"request", ctx.request},
                     {"model_digest", ctx.model_digest},
                     {"attempts", result.attempts},
                     {"outputs", outputs}};
  if (absl::Status s = WriteFileAtomically(report_path.string(), report.dump(2) + "\n"); !s.ok()) {
    return write_failed(s);
  }
  MetricsFromReport(report, &result);
  result.outcome = ScanOutcome::kOk;
  return result;
}

std::string CsvField(const std::string& s, char separator) {
  if (separator == '\t') {
    std::string t = s;
    std::replace_if(
        t.begin(), t.end(), [](char c) { return c == '\t' || c == '\n' || c == '\r'; }, ' ');
    return t;
  }
  if (s.find_first_of(",\"\n\r") == std::string::npos) return s;
  std::string quoted = "\"";
  for (const char c : s) {
    if (c == '"') quoted += '"';
    quoted += c;
  }
  return quoted + "\"";
}

std::string Number(double v, bool known) { return known ? absl::StrFormat("%.6g", v) : ""; }

std::string SummaryTable(const BatchFitReport& report, char separator) {
  const std::vector<std::string> header = {"scan",
                                           "stem",
                                           "status",
                                           "code",
                                           "message",
                                           "points",
                                           "attempts",
                                           "termination",
                                           "scan_to_model_mean_mm",
                                           "scan_to_model_median_mm",
                                           "scan_to_model_p95_mm",
                                           "model_to_scan_mean_mm",
                                           "outlier_fraction",
                                           "planes_removed",
                                           "plane_points_removed",
                                           "solver_s",
                                           "round_trip_ms",
                                           "mesh",
                                           "report"};
  std::string out;
  for (size_t i = 0; i < header.size(); ++i) {
    absl::StrAppend(&out, i > 0 ? std::string(1, separator) : "", header[i]);
  }
  out += "\n";
  for (const ScanResult& r : report.scans) {
    const bool m = r.has_metrics;
    const bool has_outputs = r.outcome == ScanOutcome::kOk || r.outcome == ScanOutcome::kSkipped;
    const std::vector<std::string> row = {
        r.input.path,
        r.input.stem,
        ScanOutcomeName(r.outcome),
        r.status.ok() ? "" : absl::StatusCodeToString(r.status.code()),
        std::string(r.status.message()),
        r.points > 0 ? absl::StrCat(r.points) : "",
        absl::StrCat(r.attempts),
        r.termination,
        Number(r.scan_to_model_mean_mm, m),
        Number(r.scan_to_model_median_mm, m),
        Number(r.scan_to_model_p95_mm, m),
        Number(r.model_to_scan_mean_mm, m),
        Number(r.outlier_fraction, m),
        m ? absl::StrCat(r.planes_removed) : "",
        m ? absl::StrCat(r.plane_points_removed) : "",
        Number(r.solver_s, m),
        Number(r.round_trip_ms, m),
        has_outputs ? r.mesh : "",
        has_outputs ? r.report : ""};
    for (size_t i = 0; i < row.size(); ++i) {
      absl::StrAppend(&out, i > 0 ? std::string(1, separator) : "", CsvField(row[i], separator));
    }
    out += "\n";
  }
  return out;
}

void PrintTable(const BatchFitReport& report, std::ostream& out) {
  size_t width = 4;
  for (const ScanResult& r : report.scans) width = std::max(width, r.input.stem.size());
  width = std::min<size_t>(width, 40);
  const int w = static_cast<int>(width);
  out << absl::StrFormat("%-*s  %-8s %8s %9s %9s %9s %8s  %s\n", w, "scan", "status", "points",
                         "s2m mean", "s2m p95", "m2s mean", "solver", "termination / error");
  out << absl::StrFormat("%-*s  %-8s %8s %9s %9s %9s %8s\n", w, "", "", "", "mm", "mm", "mm", "s");
  for (const ScanResult& r : report.scans) {
    std::string stem = r.input.stem;
    if (stem.size() > width) stem = "..." + stem.substr(stem.size() - width + 3);
    const std::string note = r.status.ok() ? r.termination
                                           : absl::StrCat(absl::StatusCodeToString(r.status.code()),
                                                          ": ", r.status.message());
    if (r.has_metrics) {
      out << absl::StrFormat("%-*s  %-8s %8d %9.2f %9.2f %9.2f %8.2f  %s\n", w, stem,
                             ScanOutcomeName(r.outcome), r.points, r.scan_to_model_mean_mm,
                             r.scan_to_model_p95_mm, r.model_to_scan_mean_mm, r.solver_s, note);
    } else {
      out << absl::StrFormat("%-*s  %-8s %8s %9s %9s %9s %8s  %s\n", w, stem,
                             ScanOutcomeName(r.outcome),
                             r.points > 0 ? absl::StrCat(r.points) : "-", "-", "-", "-", "-", note);
    }
  }
  const int attempted = report.ok + report.failed;
  out << absl::StrFormat(
      "batch: %d scans: %d ok, %d skipped (already done), %d failed, %d not run; %d attempted "
      "in %.1f s: %.2f scans/s with %d in flight\n",
      static_cast<int>(report.scans.size()), report.ok, report.skipped, report.failed,
      report.not_run, attempted, report.seconds,
      report.seconds > 0 ? attempted / report.seconds : 0.0, report.in_flight);
  if (!report.stopped.ok())
    out << "stopped after a write error: " << report.stopped.message() << "\n";
  if (report.summary_status.ok()) {
    out << "summary: " << report.summary << "\n";
  } else {
    out << "summary not written: " << report.summary_status.message() << "\n";
  }
}

}  // namespace

const char* ScanOutcomeName(ScanOutcome outcome) {
  switch (outcome) {
    case ScanOutcome::kOk:
      return "ok";
    case ScanOutcome::kSkipped:
      return "skipped";
    case ScanOutcome::kFailed:
      return "failed";
    case ScanOutcome::kNotRun:
      return "not-run";
  }
  return "?";
}

absl::StatusOr<std::vector<ScanInput>> CollectScans(const std::vector<std::string>& inputs,
                                                    const std::vector<std::string>& list_files,
                                                    bool recursive,
                                                    const std::string& exclude_dir) {
  ScanCollector collector(recursive, exclude_dir.empty() ? "" : CanonicalKey(exclude_dir));
  for (const std::string& input : inputs) {
    absl::Status s = input.size() > 1 && input[0] == '@' ? collector.AddList(input.substr(1))
                                                         : collector.AddPath(input, "");
    if (!s.ok()) return s;
  }
  for (const std::string& list : list_files) {
    if (absl::Status s = collector.AddList(list); !s.ok()) return s;
  }
  return std::move(collector).Take();
}

int CountServers(const std::string& server) {
  if (absl::StrContains(server, "://")) return 1;  // a URI: its resolver decides, unknown here
  int n = 0;
  for (absl::string_view entry : absl::StrSplit(server, ',')) {
    if (!absl::StripAsciiWhitespace(entry).empty()) ++n;
  }
  return std::max(n, 1);
}

absl::Status BatchFitCommand::Validate() const {
  if (out_dir.empty()) {
    return absl::InvalidArgumentError(
        "--out-dir: required for a batch (it receives <stem>.ply, <stem>.json and the summary)");
  }
  if (!fit.out_mesh.empty() || !fit.report_json.empty()) {
    return absl::InvalidArgumentError(
        "--out and --report name one scan's outputs; a batch writes <stem>.ply and <stem>.json "
        "in --out-dir");
  }
  if (fit.progress) {
    return absl::InvalidArgumentError(
        "--progress streams one fit's iterations; a batch shows its own progress (done, rate, "
        "ETA) on stderr");
  }
  if (in_flight < 0 || in_flight > 1024) {
    return absl::InvalidArgumentError(
        absl::StrCat("--in-flight: ", in_flight, " is not in 0 (auto) .. 1024"));
  }
  if (retries < 0 || retries > 10) {
    return absl::InvalidArgumentError(absl::StrCat("--retries: ", retries, " is not in 0 .. 10"));
  }
  if (!(progress_interval_s > 0)) {
    return absl::InvalidArgumentError("progress interval: must be > 0 seconds");
  }
  if (!summary.empty()) {
    const std::string ext = absl::AsciiStrToLower(fs::path(summary).extension().string());
    if (ext != ".csv" && ext != ".tsv") {
      return absl::InvalidArgumentError(
          absl::StrCat("--summary: '", summary, "' does not end in .csv or .tsv"));
    }
  }
  if (inputs.empty() && list_files.empty()) {
    return absl::InvalidArgumentError("fit: no scans given (files, directories or @list files)");
  }
  return absl::OkStatus();
}

bool IsBatch(const BatchFitCommand& command) {
  if (command.inputs.size() > 1 || !command.list_files.empty() || !command.out_dir.empty()) {
    return true;
  }
  if (command.inputs.size() == 1) {
    const std::string& in = command.inputs[0];
    std::error_code ec;
    return (in.size() > 1 && in[0] == '@') || fs::is_directory(in, ec);
  }
  return false;
}

absl::StatusOr<BatchFitReport> RunBatchFit(BodyModelClient& client, const BatchFitCommand& command,
                                           std::ostream& out, std::ostream& progress) {
  if (absl::Status s = command.Validate(); !s.ok()) return s;
  // The fit flags before anything touches the disk or the server.
  if (absl::Status s = MakeFitRequest(command.fit, PointCloud()).status(); !s.ok()) return s;

  Context ctx;
  ctx.command = &command;
  ctx.client = &client;
  ctx.out_dir = fs::path(command.out_dir);
  std::error_code ec;
  fs::create_directories(ctx.out_dir, ec);
  if (ec) return FsError(ec, absl::StrCat("--out-dir: cannot create '", command.out_dir, "'"));
  if (access(command.out_dir.c_str(), W_OK | X_OK) != 0) {
    return absl::ErrnoToStatus(errno,
                               absl::StrCat("--out-dir: cannot write to '", command.out_dir, "'"));
  }

  absl::StatusOr<std::vector<ScanInput>> scans =
      CollectScans(command.inputs, command.list_files, command.recursive, command.out_dir);
  if (!scans.ok()) return scans.status();

  BatchFitReport report;
  report.summary =
      command.summary.empty() ? (ctx.out_dir / "summary.csv").string() : command.summary;
  // No output may land on an input: "fit out/a.ply --out-dir out" would replace the scan.
  {
    std::map<std::string, std::string> inputs;
    for (const ScanInput& in : *scans) inputs.emplace(CanonicalKey(in.path), in.path);
    std::vector<std::string> outputs = {report.summary};
    for (const ScanInput& in : *scans) {
      outputs.push_back(MeshPath(ctx, in).string());
      outputs.push_back(ReportPath(ctx, in).string());
      if (command.fit.registration) outputs.push_back(RegistrationPath(ctx, in).string());
    }
    for (const std::string& o : outputs) {
      if (auto it = inputs.find(CanonicalKey(o)); it != inputs.end()) {
        return absl::InvalidArgumentError(absl::StrCat("output '", o,
                                                       "' would overwrite the scan '", it->second,
                                                       "': choose another --out-dir"));
      }
    }
  }

  absl::StatusOr<v1::GetModelInfoResponse> info = client.GetModelInfo(30);
  if (!info.ok()) return info.status();
  absl::StatusOr<Faces> faces = FacesFromInfo(*info);
  if (!faces.ok()) return faces.status();
  ctx.faces = std::move(*faces);
  ctx.model_digest = info->model_digest();
  ctx.request = RequestFingerprint(command.fit);

  const size_t n = scans->size();
  report.scans.resize(n);
  std::vector<size_t> todo;
  for (size_t i = 0; i < n; ++i) {
    ScanResult& r = report.scans[i];
    r.input = (*scans)[i];
    r.mesh = MeshPath(ctx, r.input).string();
    r.report = ReportPath(ctx, r.input).string();
    if (!command.force && CompleteFromEarlierRun(ctx, r.input, &r)) {
      ++report.skipped;
    } else {
      todo.push_back(i);
    }
  }

  if (command.in_flight > 0) {
    report.in_flight = command.in_flight;
  } else {
    const int workers = static_cast<int>(std::max<uint32_t>(info->limits().workers(), 1));
    const int queued = info->limits().queue_capacity() > 0 ? 1 : 0;
    report.in_flight = CountServers(command.server) * (workers + queued);
  }
  const int threads =
      static_cast<int>(std::min<size_t>(static_cast<size_t>(report.in_flight), todo.size()));

  // Workers take the next scan until none is left or a write error stops the batch. The calling
  // thread draws the progress.
  std::atomic<size_t> next{0};
  std::atomic<bool> stop{false};
  std::atomic<int> ok{0}, failed{0};
  std::mutex mu;
  std::condition_variable cv;
  int finished_threads = 0;
  std::vector<bool> started(n, false);
  ProgressReporter reporter(progress, command.progress_style, command.progress_interval_s);
  const Clock::time_point t0 = Clock::now();
  std::vector<std::thread> pool;
  pool.reserve(static_cast<size_t>(threads));
  for (int t = 0; t < threads; ++t) {
    pool.emplace_back([&] {
      for (;;) {
        if (stop.load()) break;
        const size_t k = next.fetch_add(1);
        if (k >= todo.size()) break;
        const size_t i = todo[k];
        {
          std::lock_guard<std::mutex> lock(mu);
          started[i] = true;
        }
        bool write_error = false;
        ScanResult r = FitOne(ctx, report.scans[i].input, &write_error);
        (r.outcome == ScanOutcome::kOk ? ok : failed).fetch_add(1);
        std::lock_guard<std::mutex> lock(mu);
        if (write_error && !stop.exchange(true)) report.stopped = r.status;
        report.scans[i] = std::move(r);
        cv.notify_all();
      }
      std::lock_guard<std::mutex> lock(mu);
      ++finished_threads;
      cv.notify_all();
    });
  }
  const auto counts = [&] {
    ProgressCounts c;
    c.total = static_cast<int>(n);
    c.ok = ok.load();
    c.failed = failed.load();
    c.skipped = report.skipped;
    return c;
  };
  {
    std::unique_lock<std::mutex> lock(mu);
    while (finished_threads < threads) {
      cv.wait_for(lock, std::chrono::milliseconds(100));
      const ProgressCounts c = counts();
      lock.unlock();
      reporter.Update(c);
      lock.lock();
    }
  }
  for (std::thread& t : pool) t.join();
  report.seconds = std::chrono::duration<double>(Clock::now() - t0).count();
  reporter.Finish(counts());

  for (size_t i : todo) {
    if (started[i]) continue;
    report.scans[i].outcome = ScanOutcome::kNotRun;
    report.scans[i].status = absl::AbortedError(absl::StrCat(
        "not started: the batch stopped after a write error (", report.stopped.message(), ")"));
  }
  for (const ScanResult& r : report.scans) {
    if (r.outcome == ScanOutcome::kOk) ++report.ok;
    if (r.outcome == ScanOutcome::kFailed) ++report.failed;
    if (r.outcome == ScanOutcome::kNotRun) ++report.not_run;
  }
  const char separator =
      absl::AsciiStrToLower(fs::path(report.summary).extension().string()) == ".tsv" ? '\t' : ',';
  report.summary_status = WriteFileAtomically(report.summary, SummaryTable(report, separator));
  PrintTable(report, out);
  return report;
}

absl::Status RunFitCommand(BodyModelClient& client, const BatchFitCommand& command,
                           std::ostream& out, std::ostream& progress) {
  if (!IsBatch(command)) {
    FitCommand single = command.fit;
    if (single.scan.empty() && !command.inputs.empty()) single.scan = command.inputs[0];
    if (single.scan.empty()) return absl::InvalidArgumentError("fit: no scan given");
    return RunFit(client, single, out, progress);
  }
  absl::StatusOr<BatchFitReport> report = RunBatchFit(client, command, out, progress);
  if (!report.ok()) return report.status();
  if (!report->stopped.ok()) {
    return absl::Status(report->stopped.code(),
                        absl::StrCat("batch stopped after a write error: ",
                                     report->stopped.message(), " (", report->failed, " failed, ",
                                     report->not_run, " not run; summary ", report->summary, ")"));
  }
  if (report->failed > 0) {
    const ScanResult* first = nullptr;
    for (const ScanResult& r : report->scans) {
      if (r.outcome == ScanOutcome::kFailed) {
        first = &r;
        break;
      }
    }
    return absl::Status(first->status.code(),
                        absl::StrCat(report->failed, " of ", report->scans.size(),
                                     " scans failed; first: ", first->input.path, ": ",
                                     first->status.message(), " (summary ", report->summary, ")"));
  }
  return report->summary_status;
}

}  // namespace symscape::client
