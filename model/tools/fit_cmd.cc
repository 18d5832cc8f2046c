// `symscape-model fit`: one scan file in, the fitted meshes and a JSON report out.
#include <algorithm>
#include <cstdio>
#include <memory>
#include <string>

#include <nlohmann/json.hpp>

#include "commands.h"
#include "symscape/array_file.h"
#include "symscape/fit.h"
#include "symscape/model_io.h"
#include "symscape/scan_io.h"

namespace symscape::tools {
namespace {

struct FitArgs {
  std::string model, scan, out, out_registration, out_neutral, report;
  int components = -1;  // default: min(20, the model's count)
  std::string symmetry = "symmetric", units = "auto", up = "auto";
  bool partial = false;
  int max_iterations = FitOptions().max_iterations;
  double time_limit_s = FitOptions().time_limit_s;
  int threads = 1;
};

nlohmann::json StatsJson(const DistanceStats& s) {
  return {{"mean", s.mean_mm}, {"median", s.median_mm}, {"p95", s.p95_mm}};
}

nlohmann::json VectorJson(const Eigen::VectorXd& v) {
  return nlohmann::json(std::vector<double>(v.data(), v.data() + v.size()));
}

nlohmann::json Report(const FitArgs& args, const BodyModel& model, const PointCloud& scan,
                      const FitResult& r) {
  const FitSummary& s = r.summary;
  nlohmann::json stages = nlohmann::json::array();
  for (const StageTiming& st : s.stages) {
    stages.push_back({{"stage", st.stage}, {"iterations", st.iterations}, {"seconds", st.seconds}});
  }
  nlohmann::json rotations = nlohmann::json::array();
  for (int b = 0; b < static_cast<int>(r.pose.rotations.size()); ++b) {
    rotations.push_back({{"part", model.body().parts.names[b]},
                         {"axis_angle", {r.pose.rotations[b].x(), r.pose.rotations[b].y(),
                                         r.pose.rotations[b].z()}}});
  }
  nlohmann::json rot = nlohmann::json::array();
  for (int i = 0; i < 3; ++i) rot.push_back({s.rotation(i, 0), s.rotation(i, 1), s.rotation(i, 2)});
  return {
      {"scan", args.scan},
      {"model", args.model},
      {"points", scan.size()},
      {"termination", TerminationName(s.termination)},
      {"message", s.message},
      {"seconds", s.seconds},
      {"scan_to_model_mm", StatsJson(s.scan_to_model)},
      {"model_to_scan_mm", StatsJson(s.model_to_scan)},
      {"outlier_fraction", s.outlier_fraction},
      {"stages", stages},
      {"alignment",
       {{"scale", s.scale},
        {"rotation", rot},
        {"translation", {s.translation.x(), s.translation.y(), s.translation.z()}},
        {"units", UnitsName(s.units_used)},
        {"up_axis", UpAxisName(s.up_axis_used)},
        {"convention", "x_model = scale * rotation * x_scan + translation"}}},
      {"shape",
       {{"coefficients", VectorJson(r.shape.coefficients)},
        {"asym_coefficients", VectorJson(r.shape.asym_coefficients)}}},
      {"pose",
       {{"rotations", rotations},
        {"translation", {r.pose.translation.x(), r.pose.translation.y(), r.pose.translation.z()}},
        {"vector", VectorJson(r.pose.ToVector())}}},
      {"options",
       {{"components", args.components},
        {"symmetry", args.symmetry},
        {"units", args.units},
        {"up", args.up},
        {"partial", args.partial},
        {"max_iterations", args.max_iterations},
        {"time_limit_s", args.time_limit_s},
        {"threads", args.threads}}},
  };
}

int RunFit(FitArgs args) {
  const auto fail = [](const std::string& what, const absl::Status& status) {
    std::fprintf(stderr, "fit: error: %s: %s\n", what.c_str(), std::string(status.message()).c_str());
    return 1;
  };
  FitOptions options;
  absl::StatusOr<SymmetryMode> symmetry = ParseSymmetryMode(args.symmetry);
  if (!symmetry.ok()) return fail("--symmetry", symmetry.status());
  absl::StatusOr<Units> units = ParseUnits(args.units);
  if (!units.ok()) return fail("--units", units.status());
  absl::StatusOr<UpAxis> up = ParseUpAxis(args.up);
  if (!up.ok()) return fail("--up", up.status());
  absl::StatusOr<std::shared_ptr<const BodyModel>> model = LoadModel(args.model);
  if (!model.ok()) return fail("--model", model.status());
  absl::StatusOr<PointCloud> scan = ReadPointCloud(args.scan);
  if (!scan.ok()) return fail("--scan", scan.status());

  if (args.components < 0) args.components = std::min(20, (*model)->num_shape_components());
  options.shape_components = args.components;
  options.symmetry = *symmetry;
  options.units = *units;
  options.up_axis = *up;
  options.partial = args.partial;
  options.max_iterations = args.max_iterations;
  options.time_limit_s = args.time_limit_s;
  options.num_threads = args.threads;
  options.return_registration = !args.out_registration.empty();
  options.max_points = std::max(options.max_points, scan->size());

  absl::StatusOr<FitResult> result = Fit(**model, *scan, options);
  if (!result.ok()) return fail("fit", result.status());
  const Faces& faces = (*model)->body().faces;
  if (!args.out.empty()) {
    if (absl::Status s = WriteMesh(args.out, result->mesh, faces); !s.ok()) return fail("--out", s);
  }
  if (!args.out_registration.empty()) {
    if (absl::Status s = WriteMesh(args.out_registration, result->registration, faces); !s.ok()) {
      return fail("--out-registration", s);
    }
  }
  if (!args.out_neutral.empty()) {
    if (absl::Status s = WriteMesh(args.out_neutral, result->neutral, faces); !s.ok()) {
      return fail("--out-neutral", s);
    }
  }
  const nlohmann::json report = Report(args, **model, *scan, *result);
  if (!args.report.empty()) {
    if (absl::Status s = WriteFileAtomically(args.report, report.dump(2) + "\n"); !s.ok()) {
      return fail("--report", s);
    }
  }
  const FitSummary& s = result->summary;
  std::printf("points       %d\n", scan->size());
  std::printf("termination  %s (%s)\n", TerminationName(s.termination), s.message.c_str());
  std::printf("alignment    units %s, up %s\n", UnitsName(s.units_used), UpAxisName(s.up_axis_used));
  std::printf("scan->model  mean %.2f  median %.2f  p95 %.2f mm\n", s.scan_to_model.mean_mm,
              s.scan_to_model.median_mm, s.scan_to_model.p95_mm);
  if (s.model_to_scan.mean_mm >= 0) {
    std::printf("model->scan  mean %.2f  median %.2f  p95 %.2f mm\n", s.model_to_scan.mean_mm,
                s.model_to_scan.median_mm, s.model_to_scan.p95_mm);
  }
  std::printf("outliers     %.1f %%\n", 100.0 * s.outlier_fraction);
  for (const StageTiming& st : s.stages) {
    std::printf("stage        %-12s %3d iterations %8.3f s\n", st.stage.c_str(), st.iterations,
                st.seconds);
  }
  std::printf("time         %.3f s\n", s.seconds);
  return 0;
}

}  // namespace

void AddFitCommand(CLI::App& app, int* exit_code) {
  auto* cmd = app.add_subcommand("fit", "Fit the model to a scan (PLY, PCD, OBJ or XYZ)");
  auto args = std::make_shared<FitArgs>();
  cmd->add_option("--model", args->model, "model file (.ssm)")->required();
  cmd->add_option("--scan", args->scan, "scan: .ply (ascii/binary), .pcd, .obj or .xyz")->required();
  cmd->add_option("--out", args->out, "fitted model mesh T(beta, theta), .ply or .obj, scan frame");
  cmd->add_option("--out-registration", args->out_registration,
                  "free-form registration V, .ply or .obj, scan frame");
  cmd->add_option("--out-neutral", args->out_neutral, "neutral body T(beta, 0), metres");
  cmd->add_option("--report", args->report, "JSON report");
  cmd->add_option("--components", args->components,
                  "shape components (default: min(20, the model's count))");
  cmd->add_option("--symmetry", args->symmetry, "symmetric | learned | free")->capture_default_str();
  cmd->add_option("--units", args->units, "auto | m | mm | cm")->capture_default_str();
  cmd->add_option("--up", args->up, "auto | x | y | z | -x | -y | -z")->capture_default_str();
  cmd->add_flag("--partial", args->partial, "single-view scan: scan-to-model terms only");
  cmd->add_option("--max-iterations", args->max_iterations, "alternation iterations, >= 1")
      ->capture_default_str();
  cmd->add_option("--time-limit", args->time_limit_s, "wall-clock budget in seconds")
      ->capture_default_str();
  cmd->add_option("--threads", args->threads, "threads for correspondences and Ceres")
      ->capture_default_str();
  cmd->callback([args, exit_code] { *exit_code = RunFit(*args); });
}

}  // namespace symscape::tools
