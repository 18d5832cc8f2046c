// The subcommands of symscape-client, as functions over a connected client (main.cc parses
// flags). Each writes its human-readable report to `out` and returns the first error.
#ifndef SYMSCAPE_CLIENT_COMMANDS_H_
#define SYMSCAPE_CLIENT_COMMANDS_H_

#include <ostream>
#include <string>

#include <nlohmann/json.hpp>

#include "absl/status/status.h"
#include "absl/status/statusor.h"
#include "client/animate.h"
#include "client/bench.h"
#include "client/body_model_client.h"
#include "symscape/point_cloud.h"

namespace symscape::client {

// Health of the server ("") and of the API service; NotFound/Unavailable-style errors when not
// SERVING (so scripts can use the exit code).
absl::Status RunHealth(BodyModelClient& client, double timeout_s, std::ostream& out);

absl::Status RunInfo(BodyModelClient& client, double timeout_s, std::ostream& out);

// One scan (RunFit), and the per-scan options of a batch (client/batch_fit.h).
struct FitCommand {
  std::string scan;              // PLY/PCD/OBJ/XYZ, read on the client
  std::string out_mesh;          // .ply or .obj; empty: not written
  std::string report_json;       // empty: not written
  bool progress = false;         // FitStream with live progress on `progress_out`
  std::string units = "auto";    // auto|m|mm|cm
  std::string up_axis = "auto";  // auto|x|y|z|-x|-y|-z
  int shape_components = -1;     // < 0: server default
  int max_iterations = -1;
  double time_limit_s = -1;
  bool partial = false;
  bool registration = false;
  bool keep_planes = false;  // sends remove_planes = false: floors and walls fitted as body
  double timeout_s = 300;
};
absl::Status RunFit(BodyModelClient& client, const FitCommand& command, std::ostream& out,
                    std::ostream& progress_out);

// The FitRequest for `cloud` with the command's units, up axis and fit options (unset flags leave
// the server's defaults). InvalidArgument naming the flag for a bad --units or --up-axis.
absl::StatusOr<v1::FitRequest> MakeFitRequest(const FitCommand& command, const PointCloud& cloud);

// The JSON report of one fit: shape, pose, summary, server timing and the round trip.
nlohmann::json FitReportJson(const std::string& scan, int num_points, const v1::FitResponse& r,
                             double round_trip_ms);

struct AnimateCommand {
  std::string poses_file;  // empty: built-in walk cycle
  double fps = 0;
  int64_t frames = 600;
  std::string encoding = "i16";  // f32|i16
  std::string out_dir;           // empty: frames not written; else frame_000000.ply ...
  std::string json;              // empty: not written
  int window = 2;
  double timeout_s = 0;
};
absl::Status RunAnimateCommand(BodyModelClient& client, const AnimateCommand& command,
                               std::ostream& out);

struct BenchCommand {
  BenchConfig config;
  std::string mix = "fit=1,animate=1,synth=1";
  std::string json;
};
absl::Status RunBenchCommand(BodyModelClient& client, const BenchCommand& command,
                             std::ostream& out);

}  // namespace symscape::client

#endif  // SYMSCAPE_CLIENT_COMMANDS_H_
