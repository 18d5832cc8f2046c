// `symscape-model fit`: one scan file in, the fitted meshes and a JSON report out.
#include <time.h>

#include <algorithm>
#include <chrono>
#include <cmath>
#include <cstdio>
#include <limits>
#include <memory>
#include <numeric>
#include <random>
#include <string>
#include <vector>

#include <Eigen/Geometry>
#include <Eigen/SVD>
#include <nlohmann/json.hpp>

#include "absl/strings/str_cat.h"
#include "absl/strings/str_format.h"
#include "commands.h"
#include "internal/fit_model_cache.h"
#include "internal/fit_pose_library.h"
#include "internal/kabsch.h"
#include "symscape/array_file.h"
#include "symscape/body_template.h"
#include "symscape/dataset.h"
#include "symscape/eval.h"
#include "symscape/fit.h"
#include "symscape/model_io.h"
#include "symscape/pose.h"
#include "symscape/scan_io.h"
#include "symscape/scan_synth.h"
#include "symscape/train.h"

namespace symscape::tools {
namespace {

struct FitArgs {
  std::string model, scan, out, out_registration, out_neutral, report;
  int components = -1;  // default: DefaultShapeComponents(model)
  std::string symmetry = "symmetric", units = "auto", up = "auto";
  bool partial = false;
  int max_iterations = FitOptions().max_iterations;
  double time_limit_s = FitOptions().time_limit_s;
  int threads = 1;
  double shape_prior = FitOptions().shape_prior_weight;
  double loss_scale_m = FitOptions().robust_loss_scale_m;
  bool search_limbs = false;
  bool keep_planes = false;  // FitOptions::remove_planes off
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
    rotations.push_back(
        {{"part", model.body().parts.names[b]},
         {"axis_angle",
          {r.pose.rotations[b].x(), r.pose.rotations[b].y(), r.pose.rotations[b].z()}}});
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
      {"planes_removed", s.planes_removed},
      {"plane_points_removed", s.plane_points_removed},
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
        {"threads", args.threads},
        {"loss_scale_m", args.loss_scale_m},
        {"keep_planes", args.keep_planes}}},
  };
}

int RunFit(FitArgs args) {
  const auto fail = [](const std::string& what, const absl::Status& status) {
    std::fprintf(stderr, "fit: error: %s: %s\n", what.c_str(),
                 std::string(status.message()).c_str());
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

  if (args.components < 0) args.components = DefaultShapeComponents(**model);
  options.shape_components = args.components;
  options.symmetry = *symmetry;
  options.units = *units;
  options.up_axis = *up;
  options.partial = args.partial;
  options.max_iterations = args.max_iterations;
  options.time_limit_s = args.time_limit_s;
  options.num_threads = args.threads;
  options.shape_prior_weight = args.shape_prior;
  options.robust_loss_scale_m = args.loss_scale_m;
  options.search_limbs = args.search_limbs;
  options.remove_planes = !args.keep_planes;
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
  std::printf("alignment    units %s, up %s\n", UnitsName(s.units_used),
              UpAxisName(s.up_axis_used));
  std::printf("scan->model  mean %.2f  median %.2f  p95 %.2f mm\n", s.scan_to_model.mean_mm,
              s.scan_to_model.median_mm, s.scan_to_model.p95_mm);
  if (s.model_to_scan.mean_mm >= 0) {
    std::printf("model->scan  mean %.2f  median %.2f  p95 %.2f mm\n", s.model_to_scan.mean_mm,
                s.model_to_scan.median_mm, s.model_to_scan.p95_mm);
  }
  std::printf("outliers     %.1f %%\n", 100.0 * s.outlier_fraction);
  std::printf("planes       %d removed (%d points)\n", s.planes_removed, s.plane_points_removed);
  for (const StageTiming& st : s.stages) {
    std::printf("stage        %-12s %3d iterations %8.3f s\n", st.stage.c_str(), st.iterations,
                st.seconds);
  }
  std::printf("time         %.3f s\n", s.seconds);
  return 0;
}

// A fit is oriented when its body's best rigid rotation onto the truth is below this.
constexpr double kOrientedMaxDeg = 30;

// Levenberg-Marquardt iterations per round of --start-from-known's fit to the truth (as many as
// fit-bench --refit-registration's).
constexpr int kKnownStartIterations = 15;

struct BenchArgs {
  std::string model, dataset, report;
  std::string set = "both";  // shapes | poses | both
  int count = 10;            // scans per set
  int points = 30000;
  double noise_mm = 2.0;
  double outliers = 0.03;
  double floor = 0;  // ScanSynthOptions::floor_fraction
  double wall = 0;   // ScanSynthOptions::wall_fraction
  bool partial = false;
  int components = -1;
  int threads = 1;
  uint32_t seed = 1;
  double shape_prior = FitOptions().shape_prior_weight;
  double loss_scale_m = FitOptions().robust_loss_scale_m;
  int max_iterations = FitOptions().max_iterations;
  int shape_displacement_steps = FitOptions().shape_displacement_steps;
  int only = -1;  // a single test mesh of the set
  // Only the scan at this position of the selected set (from 0), synthesised exactly as in the
  // whole set's run (same seed, units, rotation and view), so that one scan of a set's run can be
  // measured or profiled on its own.
  int pick = -1;
  // Wall-clock budget per fit. On a loaded machine the default cuts fits short that take far less
  // CPU time: raise it to measure the fitter rather than the neighbours.
  double time_limit_s = FitOptions().time_limit_s;
  bool search_limbs = false;
  bool no_pose_hypotheses = false;
  bool no_limb_rescue = false;
  bool no_front_back = false;
  bool no_mirror_check = false;
  bool no_wrist_search = false;
  bool keep_planes = false;  // FitOptions::remove_planes off
  std::string write_scans;   // folder for the synthetic scans (PLY), if set
  int offset = 0;            // first test mesh of each set (a disjoint set: offset < step)
  // Diagnostic: start every fit from the true placement and the truth's Procrustes pose, so that
  // the articulated stages are measured apart from the search for their start.
  bool start_from_truth = false;
  // Diagnostic: start every fit from the true placement and the library pose nearest the truth's
  // Procrustes pose (NearestLibraryPose) with the truth's root rotation: how far the articulated
  // stages get from the best start the library has.
  bool start_from_library = false;
  // Diagnostic: start from the shape and pose that the model fits to the truth vertex to vertex
  // (FitShapeAndPoseToMesh): how far the fit's own objective takes the body from the best the
  // model can do.
  bool start_from_known = false;
  // Diagnostic: print the error of the body as each stage of the fit leaves it (FitSnapshot).
  bool stages = false;
  // Diagnostic: also return the fit's free-form registration V and print its M_abs beside the
  // model mesh's (how far the nearest-point correspondences alone take the surface).
  bool registration = false;
  bool refit_registration = false;  // with it: shape and pose refitted to V vertex to vertex
};

// CPU time of the calling thread: on a shared machine wall time measures the neighbours too.
double ThreadCpuSeconds() {
  timespec ts{};
  clock_gettime(CLOCK_THREAD_CPUTIME_ID, &ts);
  return static_cast<double>(ts.tv_sec) + 1e-9 * static_cast<double>(ts.tv_nsec);
}

// The part every vertex belongs to most (its largest skinning weight).
std::vector<int> MainParts(const BodyTemplate& body) {
  std::vector<int> main(body.num_vertices(), 0);
  for (int v = 0; v < body.num_vertices(); ++v) {
    double best = -1;
    for (const SkinInfluence& inf : body.skin_weights[v]) {
      if (inf.weight > best) best = inf.weight, main[v] = inf.part;
    }
  }
  return main;
}

// Rotation angle (degrees) of the best rigid motion (Kabsch) taking the rows `rows` of `from` onto
// the same rows of `to` (0 for fewer than 3 rows).
double RotationToDeg(const Vertices& from, const Vertices& to, const std::vector<int>& rows) {
  if (rows.size() < 3) return 0;
  return Eigen::AngleAxisd(internal::Kabsch(from, to, rows).rotation).angle() * 180.0 / M_PI;
}

// The same over all rows.
double RotationDeg(const Vertices& a, const Vertices& b) {
  std::vector<int> rows(a.rows());
  std::iota(rows.begin(), rows.end(), 0);
  return RotationToDeg(a, b, rows);
}

// One line per stage snapshot: M_abs, the rotation of the core (pelvis, abdomen, chest) against
// the truth, and the mean error of each limb chain, all in mm of the scan's metric frame.
std::string StageLine(const BodyTemplate& body, const std::vector<int>& main_part,
                      const FitSnapshot& snap, const Vertices& truth_scan, double units_per_metre) {
  const PartTree& tree = body.parts;
  const auto part = [&](const char* name) { return tree.Find(name); };
  const Eigen::VectorXd d = 1000.0 * (snap.mesh - truth_scan).rowwise().norm() / units_per_metre;
  const auto chain_error = [&](std::initializer_list<const char*> names) {
    std::vector<int> parts;
    for (const char* n : names) parts.push_back(part(n));
    double sum = 0;
    int count = 0;
    for (int v = 0; v < static_cast<int>(d.size()); ++v) {
      if (std::find(parts.begin(), parts.end(), main_part[v]) != parts.end()) sum += d[v], ++count;
    }
    return count > 0 ? sum / count : 0.0;
  };
  std::vector<int> core;
  const int pelvis = part("pelvis"), abdomen = part("abdomen"), chest = part("chest");
  for (int v = 0; v < static_cast<int>(main_part.size()); ++v) {
    if (main_part[v] == pelvis || main_part[v] == abdomen || main_part[v] == chest)
      core.push_back(v);
  }
  char line[512];
  std::snprintf(line, sizeof(line),
                "    stage %-11s M_abs %7.1f  core %5.1f deg %6.1f mm  arm.L %6.1f  arm.R %6.1f  "
                "leg.L %6.1f  leg.R %6.1f  head %6.1f  hands %6.1f mm",
                snap.stage.c_str(), d.mean(), RotationToDeg(snap.mesh, truth_scan, core),
                chain_error({"pelvis", "abdomen", "chest"}),
                chain_error({"upperarm.L", "forearm.L", "hand.L"}),
                chain_error({"upperarm.R", "forearm.R", "hand.R"}),
                chain_error({"thigh.L", "shin.L", "foot.L"}),
                chain_error({"thigh.R", "shin.R", "foot.R"}), chain_error({"neck", "head"}),
                chain_error({"hand.L", "hand.R"}));
  return line;
}

// Enclosed volume of a closed mesh (divergence theorem over its faces), m^3 for a mesh in metres.
double MeshVolume(const Vertices& v, const Faces& faces) {
  double sum = 0;
  for (int f = 0; f < faces.rows(); ++f) {
    const Eigen::Vector3d a = v.row(faces(f, 0)), b = v.row(faces(f, 1)), c = v.row(faces(f, 2));
    sum += a.dot(b.cross(c));
  }
  return std::abs(sum) / 6.0;
}

// Diagnostic for the stage lines: whether the fit bent joints or turned parts to make up for the
// body's size (the eval's shape estimate from the mean body did, issue 4). Prints the truth's
// volume and height (extent along the model's up axis, meaningful for rest bodies) against the
// mean body's, and the three joints whose parent-relative rotation differs most from the
// truth's Procrustes pose.
std::string JointLine(const BodyTemplate& body, const Vertices& mean_rest, const Vertices& truth,
                      const Pose& fitted) {
  const Pose procrustes = EstimatePose(body, truth);
  std::vector<std::pair<double, int>> joints;
  for (int b = 0; b < body.num_parts(); ++b) {
    if (body.parts.parent[b] < 0) continue;  // the root's rotation includes the scan's frame
    const Eigen::Matrix3d rf = AxisAngleToMatrix(fitted.rotations[b]);
    const Eigen::Matrix3d rt = AxisAngleToMatrix(procrustes.rotations[b]);
    joints.push_back({Eigen::AngleAxisd(rf.transpose() * rt).angle() * 180.0 / M_PI, b});
  }
  std::sort(joints.rbegin(), joints.rend());
  const auto height = [](const Vertices& v) { return v.col(1).maxCoeff() - v.col(1).minCoeff(); };
  std::string line = absl::StrFormat(
      "    size   volume %.2fx height %.2fx the mean body  | joints off the truth's",
      MeshVolume(truth, body.faces) / MeshVolume(mean_rest, body.faces),
      height(truth) / height(mean_rest));
  for (size_t k = 0; k < std::min<size_t>(3, joints.size()); ++k) {
    absl::StrAppendFormat(&line, "  %s %.1f deg", body.parts.names[joints[k].second],
                          joints[k].first);
  }
  return line;
}

// Mean angle (degrees) between the parent-relative rotations of the non-root parts of `a` and `b`:
// how far apart two poses are in their joints, whatever their root rotations.
double MeanJointAngleDeg(const PartTree& tree, const Pose& a, const Pose& b) {
  double sum = 0;
  int n = 0;
  for (int p = 0; p < tree.size(); ++p) {
    if (tree.parent[p] < 0) continue;
    const Eigen::Matrix3d d =
        AxisAngleToMatrix(a.rotations[p]).transpose() * AxisAngleToMatrix(b.rotations[p]);
    sum += Eigen::AngleAxisd(d).angle() * 180.0 / M_PI;
    ++n;
  }
  return n > 0 ? sum / n : 0.0;
}

// The library row nearest `pose` by MeanJointAngleDeg (-1 for an empty library); `deg` gets the
// distance.
int NearestLibraryPose(const PartTree& tree, const std::vector<Pose>& library, const Pose& pose,
                       double* deg) {
  int best = -1;
  *deg = std::numeric_limits<double>::infinity();
  for (size_t r = 0; r < library.size(); ++r) {
    const double d = MeanJointAngleDeg(tree, library[r], pose);
    if (d < *deg) *deg = d, best = static_cast<int>(r);
  }
  return best;
}

double Median(std::vector<double> v) {
  if (v.empty()) return -1;
  std::sort(v.begin(), v.end());
  return v[v.size() / 2];
}

// Benchmark over the dataset's held-out test registrations: each becomes a synthetic scan
// (noise, outliers, random rotation, every other one in millimetres; single-view when partial),
// is fitted, and is compared vertex to vertex with its registration (M_abs).
int RunBench(BenchArgs args) {
  const auto fail = [](const std::string& what, const absl::Status& status) {
    std::fprintf(stderr, "fit-bench: error: %s: %s\n", what.c_str(),
                 std::string(status.message()).c_str());
    return 1;
  };
  absl::StatusOr<std::shared_ptr<const BodyModel>> model = LoadModel(args.model);
  if (!model.ok()) return fail("--model", model.status());
  absl::StatusOr<Dataset> data = LoadDataset(args.dataset);
  if (!data.ok()) return fail("--dataset", data.status());
  if (data->body.num_vertices() != (*model)->num_vertices()) {
    return fail("--dataset", absl::InvalidArgumentError("dataset and model topologies differ"));
  }
  std::vector<std::pair<std::string, Vertices>> truths;
  const auto take = [&](const MeshSet& set, const char* name) {
    if (args.only >= 0) {
      if (args.only < set.num_meshes)
        truths.emplace_back(std::string(name) + "#" + std::to_string(args.only),
                            set.Mesh(args.only));
      return;
    }
    // The posed test records come in one block per subject, each in the same order of poses
    // (poses.json): a stride that is a multiple of the block would pick one pose every time, so
    // the posed set steps one record further each time.
    const int step =
        std::max(1, set.num_meshes / std::max(1, args.count)) + (&set == &data->poses.test);
    for (int i = args.offset, n = 0; i < set.num_meshes && n < args.count; i += step, ++n) {
      truths.emplace_back(std::string(name) + "#" + std::to_string(i), set.Mesh(i));
    }
  };
  if (args.set == "shapes" || args.set == "both") take(data->shapes.test_raw, "shape");
  if (args.set == "poses" || args.set == "both") take(data->poses.test, "pose");
  if (args.components < 0) args.components = DefaultShapeComponents(**model);
  {
    // What the fit derives from the model alone is built once per model (a server does it when
    // it loads the model): build it here, so that the first scan's time is like the others'.
    const double cpu0 = ThreadCpuSeconds();
    const auto wall0 = std::chrono::steady_clock::now();
    if (absl::Status s = WarmFitCache(**model); !s.ok()) return fail("--model", s);
    std::printf("fit cache    %.3f s (cpu %.3f s), once per model\n",
                std::chrono::duration<double>(std::chrono::steady_clock::now() - wall0).count(),
                ThreadCpuSeconds() - cpu0);
  }

  std::mt19937 rng(args.seed);
  std::uniform_real_distribution<double> uni(0, 2 * M_PI);
  std::vector<double> m_abs, seconds, cpu, sym, reg_m_abs, refit_m_abs;
  int oriented = 0;
  nlohmann::json rows = nlohmann::json::array();
  for (size_t i = 0; i < truths.size(); ++i) {
    ScanSynthOptions so;
    so.num_points = args.points;
    so.noise_sigma_m = args.noise_mm / 1000.0;
    so.outlier_fraction = args.outliers;
    so.floor_fraction = args.floor;
    so.wall_fraction = args.wall;
    so.random_rotation = true;
    so.units_per_metre = i % 2 == 1 ? 1000.0 : 1.0;
    so.seed = args.seed + static_cast<uint32_t>(i);
    so.partial = args.partial;
    const double yaw = uni(rng);
    if (args.pick >= 0 && static_cast<int>(i) != args.pick) continue;
    so.view_direction = Eigen::Vector3d(std::sin(yaw), 0.0, std::cos(yaw));
    absl::StatusOr<SyntheticScan> scan =
        SynthesizeScan(truths[i].second, (*model)->body().faces, so);
    if (!scan.ok()) return fail(truths[i].first, scan.status());
    if (!args.write_scans.empty()) {
      std::string name = truths[i].first;
      std::replace(name.begin(), name.end(), '#', '_');
      const std::string path = args.write_scans + "/" + name + ".ply";
      if (absl::Status s = WritePointCloud(path, scan->cloud); !s.ok()) return fail(path, s);
    }
    FitOptions o;
    o.shape_components = args.components;
    o.partial = args.partial;
    o.num_threads = args.threads;
    o.shape_prior_weight = args.shape_prior;
    o.robust_loss_scale_m = args.loss_scale_m;
    o.max_iterations = args.max_iterations;
    o.shape_displacement_steps = args.shape_displacement_steps;
    o.time_limit_s = args.time_limit_s;
    o.search_limbs = args.search_limbs;
    o.pose_hypotheses = !args.no_pose_hypotheses;
    o.rescue_limbs = !args.no_limb_rescue;
    o.front_back_check = !args.no_front_back;
    o.mirror_check = !args.no_mirror_check;
    o.search_wrists = !args.no_wrist_search;
    o.remove_planes = !args.keep_planes;
    o.max_points = std::max(o.max_points, scan->cloud.size());
    o.return_registration = args.registration;
    // The fit's own starts: the model's library and what the fit adds to it.
    absl::StatusOr<std::shared_ptr<const internal::FitModelCache>> cache =
        internal::GetFitModelCache(**model);
    if (!cache.ok()) return fail("--model", cache.status());
    const std::vector<Pose>& library = (*cache)->library;
    const Pose truth_pose = EstimatePose((*model)->body(), truths[i].second);
    double nearest_deg = 0;
    const int nearest =
        NearestLibraryPose((*model)->body().parts, library, truth_pose, &nearest_deg);
    // The true placement: the scan is R_s x_truth * u + t_s (u: scan units per metre), so in
    // metres the model frame is x = R_s^T (x_metric - t_s / u).
    const auto true_placement = [&] {
      FitOptions::Start start;
      start.rotation = scan->rotation.transpose();
      start.translation = -start.rotation * scan->translation / so.units_per_metre;
      return start;
    };
    if (args.start_from_known) {
      // The shape and pose the model reaches on the truth with known correspondences (vertex to
      // vertex, in the truth's metric frame, which is the model frame of the start).
      FitOptions::Start start = true_placement();
      ShapeParams ks;
      const double known_mm = FitShapeAndPoseToMesh(**model, truths[i].second, args.components, 0,
                                                    kKnownStartIterations, &ks, &start.pose);
      if (!std::isfinite(known_mm)) {
        return fail(truths[i].first,
                    absl::InvalidArgumentError("--start-from-known: the model cannot fit the truth "
                                               "vertex to vertex (a vertex model, or --components "
                                               "beyond the model's)"));
      }
      start.shape = ks.coefficients;
      o.start = start;
    } else if (args.start_from_truth || (args.start_from_library && nearest >= 0)) {
      // The pose is placed where the truth's centroid is.
      FitOptions::Start start = true_placement();
      start.pose = truth_pose;
      if (!args.start_from_truth) {
        // The truth's root rotation: the placement stays the truth's, only the joints change.
        const std::vector<int>& parent = (*model)->body().parts.parent;
        for (size_t p = 0; p < parent.size(); ++p) {
          if (parent[p] >= 0) start.pose.rotations[p] = library[nearest].rotations[p];
        }
      }
      start.pose.translation.setZero();
      ShapeParams mean_shape;
      mean_shape.coefficients = Eigen::VectorXd::Zero(args.components);
      absl::StatusOr<Vertices> posed = (*model)->Synthesize(mean_shape, start.pose);
      if (!posed.ok()) return fail(truths[i].first, posed.status());
      start.pose.translation =
          (truths[i].second.colwise().mean() - posed->colwise().mean()).transpose();
      o.start = start;
    }
    const Vertices truth_scan =
        ((truths[i].second * scan->rotation.transpose()) * so.units_per_metre).rowwise() +
        scan->translation.transpose();
    std::vector<std::string> stage_lines;
    if (args.stages) {
      const std::vector<int> main_part = MainParts((*model)->body());
      o.snapshot = [&, main_part](const FitSnapshot& snap) {
        stage_lines.push_back(
            StageLine((*model)->body(), main_part, snap, truth_scan, so.units_per_metre));
      };
    }
    const double cpu0 = ThreadCpuSeconds();
    absl::StatusOr<FitResult> r = Fit(**model, scan->cloud, o);
    const double cpu_s = ThreadCpuSeconds() - cpu0;
    if (!r.ok()) return fail(truths[i].first, r.status());
    const double err_mm =
        1000.0 * (r->mesh - truth_scan).rowwise().norm().mean() / so.units_per_metre;
    // Right orientation: the fitted body's best rigid rotation onto the truth is small. (Not the
    // start's alignment alone: the articulated fit turns the root, and a rest-pose start on a
    // crouched, turned stance is placed 45 degrees or more off and ends on the truth, e.g. posed
    // #50 at 13 mm M_abs and 0.2 degrees; a wrong facing or up axis ends 90 degrees or more off.)
    const double body_rotation_deg = RotationDeg(r->mesh, truth_scan);
    const bool ok = body_rotation_deg < kOrientedMaxDeg;
    oriented += ok;
    const double sym_mm = 1000.0 * SymmetryError(r->neutral, (*model)->body().vertex_mirror);
    m_abs.push_back(err_mm);
    seconds.push_back(r->summary.seconds);
    cpu.push_back(cpu_s);
    sym.push_back(sym_mm);
    const std::string start = r->summary.start_pose < 0
                                  ? std::string("rest")
                                  : absl::StrCat("library #", r->summary.start_pose,
                                                 r->summary.start_mirrored ? " mirrored" : "");
    std::printf(
        "%-12s %6d pts %s  M_abs %7.2f mm  s2m median %5.2f mm, %4.1f%% > 5 cm  %s  %6.3f s (cpu "
        "%.3f s)  %s"
        "  start %s (%d tried)  nearest library #%d (%.1f deg)\n",
        truths[i].first.c_str(), scan->cloud.size(), UnitsName(r->summary.units_used), err_mm,
        r->summary.scan_to_model.median_mm, 100.0 * r->summary.outlier_fraction,
        ok ? "oriented" : "MISORIENTED", r->summary.seconds, cpu_s, r->summary.message.c_str(),
        start.c_str(), r->summary.start_hypotheses, nearest, nearest_deg);
    if (r->summary.planes_removed > 0) {
      std::printf("    planes       %d removed, %d points\n", r->summary.planes_removed,
                  r->summary.plane_points_removed);
    }
    for (const StageTiming& st : r->summary.stages) {
      std::printf("    %-12s %3d it %6.3f s\n", st.stage.c_str(), st.iterations, st.seconds);
    }
    {
      // Where the error is: the three parts with the largest mean vertex error (each vertex
      // counted in its most-weighted part), and the rotation between fit and truth (Kabsch).
      const BodyTemplate& body = (*model)->body();
      std::vector<double> part_sum(body.num_parts(), 0.0);
      std::vector<int> part_count(body.num_parts(), 0);
      const Eigen::VectorXd d = (r->mesh - truth_scan).rowwise().norm() / so.units_per_metre;
      for (int v = 0; v < body.num_vertices(); ++v) {
        int part = 0;
        double best = -1;
        for (const SkinInfluence& inf : body.skin_weights[v]) {
          if (inf.weight > best) best = inf.weight, part = inf.part;
        }
        part_sum[part] += d[v];
        ++part_count[part];
      }
      std::vector<std::pair<double, int>> parts;
      for (int b = 0; b < body.num_parts(); ++b) {
        if (part_count[b] > 0) parts.push_back({1000.0 * part_sum[b] / part_count[b], b});
      }
      std::sort(parts.rbegin(), parts.rend());
      std::printf("    worst parts");
      for (size_t k = 0; k < std::min<size_t>(3, parts.size()); ++k) {
        std::printf("  %s %.1f mm", body.parts.names[parts[k].second].c_str(), parts[k].first);
      }
      std::printf("  | body rotation to truth %.1f deg\n", body_rotation_deg);
      if (args.registration && r->registration.rows() == truth_scan.rows()) {
        const double reg_mm =
            1000.0 * (r->registration - truth_scan).rowwise().norm().mean() / so.units_per_metre;
        reg_m_abs.push_back(reg_mm);
        std::printf("    registration V  M_abs %7.2f mm (model mesh %.2f mm)\n", reg_mm, err_mm);
        if (args.refit_registration) {
          // Shape and pose fitted to V vertex to vertex (metres; the scan's rotation goes into
          // the root): how close the model gets when V's vertices are its correspondences.
          const double rc0 = ThreadCpuSeconds();
          ShapeParams rs;
          Pose rp;
          const Vertices v_metric = r->registration / so.units_per_metre;
          FitShapeAndPoseToMesh(**model, v_metric, args.components,
                                static_cast<int>(r->shape.asym_coefficients.size()), 15, &rs, &rp);
          absl::StatusOr<Vertices> refit = (*model)->Synthesize(rs, rp);
          if (!refit.ok()) return fail(truths[i].first, refit.status());
          const double refit_mm =
              1000.0 * (*refit - truth_scan / so.units_per_metre).rowwise().norm().mean();
          refit_m_abs.push_back(refit_mm);
          std::printf("    refit to V      M_abs %7.2f mm  (cpu %.3f s)\n", refit_mm,
                      ThreadCpuSeconds() - rc0);
        }
      }
      if (args.stages) {
        ShapeParams mean_shape;
        mean_shape.coefficients = Eigen::VectorXd::Zero(args.components);
        absl::StatusOr<Vertices> mean_rest =
            (*model)->Synthesize(mean_shape, Pose::Rest(body.num_parts()));
        if (!mean_rest.ok()) return fail(truths[i].first, mean_rest.status());
        std::printf("%s\n", JointLine(body, *mean_rest, truths[i].second, r->pose).c_str());
      }
      for (const std::string& line : stage_lines) std::printf("%s\n", line.c_str());
    }
    std::fflush(stdout);
    rows.push_back({{"scan", truths[i].first},
                    {"points", scan->cloud.size()},
                    {"m_abs_mm", err_mm},
                    {"seconds", r->summary.seconds},
                    {"cpu_seconds", cpu_s},
                    {"oriented", ok},
                    {"start_pose", r->summary.start_pose},
                    {"start_mirrored", r->summary.start_mirrored},
                    {"nearest_library_pose", nearest},
                    {"nearest_library_deg", nearest_deg},
                    {"termination", TerminationName(r->summary.termination)},
                    {"planes_removed", r->summary.planes_removed},
                    {"plane_points_removed", r->summary.plane_points_removed},
                    {"neutral_symmetry_mm", sym_mm}});
  }
  // The slowest fit's CPU time: what a time limit has to leave room for.
  const double slowest_cpu = cpu.empty() ? 0.0 : *std::max_element(cpu.begin(), cpu.end());
  std::printf(
      "scans %zu  median M_abs %.2f mm  median time %.3f s (cpu %.3f s)  slowest cpu %.3f s  "
      "oriented %d/%zu  median neutral symmetry error %.4f mm\n",
      m_abs.size(), Median(m_abs), Median(seconds), Median(cpu), slowest_cpu, oriented,
      m_abs.size(), Median(sym));
  if (!reg_m_abs.empty()) {
    std::printf("registration V  median M_abs %.2f mm\n", Median(reg_m_abs));
    if (!refit_m_abs.empty()) {
      std::printf("refit to V      median M_abs %.2f mm\n", Median(refit_m_abs));
    }
  }
  if (!args.report.empty()) {
    const nlohmann::json report = {{"scans", rows},
                                   {"median_m_abs_mm", Median(m_abs)},
                                   {"median_seconds", Median(seconds)},
                                   {"median_cpu_seconds", Median(cpu)},
                                   {"slowest_cpu_seconds", slowest_cpu},
                                   {"oriented", oriented},
                                   {"partial", args.partial},
                                   {"points", args.points},
                                   {"max_iterations", args.max_iterations},
                                   {"loss_scale_m", args.loss_scale_m},
                                   {"registration", args.registration}};
    if (absl::Status s = WriteFileAtomically(args.report, report.dump(2) + "\n"); !s.ok()) {
      return fail("--report", s);
    }
  }
  return 0;
}

struct LibraryArgs {
  std::string model, dataset, out;
  int threads = 0;
};

// Adds (or replaces) the pose library of a trained model from the dataset it was trained on, so
// that a model trained before the library existed need not be trained again.
int RunPoseLibrary(const LibraryArgs& args) {
  const auto fail = [](const std::string& what, const absl::Status& status) {
    std::fprintf(stderr, "pose-library: error: %s: %s\n", what.c_str(),
                 std::string(status.message()).c_str());
    return 1;
  };
  absl::StatusOr<ModelData> data = ReadModelData(args.model);
  if (!data.ok()) return fail("--model", data.status());
  absl::StatusOr<Dataset> dataset = LoadDataset(args.dataset);
  if (!dataset.ok()) return fail("--dataset", dataset.status());
  if (dataset->body.num_vertices() != data->body.num_vertices() ||
      dataset->body.num_parts() != data->body.num_parts()) {
    return fail("--dataset", absl::InvalidArgumentError(
                                 "dataset and model templates differ (vertices or parts)"));
  }
  if (!data->manifest_digest.empty() && data->manifest_digest != dataset->manifest_digest) {
    return fail("--dataset",
                absl::InvalidArgumentError(
                    "the model was trained on another dataset (manifest digests differ)"));
  }
  // The rows as the model itself fits them too; the data is written below with both libraries.
  const auto start = std::chrono::steady_clock::now();
  absl::StatusOr<int> refitted =
      internal::AddPoseLibrary(dataset->body, dataset->poses, args.threads, &*data);
  if (!refitted.ok()) return fail("--model", refitted.status());
  if (data->pose_library_fitted.rows() > 0) {
    std::printf("pose library: %d of %d rows refitted with the model in %.1f s\n", *refitted,
                static_cast<int>(data->pose_library.rows()),
                std::chrono::duration<double>(std::chrono::steady_clock::now() - start).count());
  }
  if (absl::Status s = SaveModel(*data, args.out); !s.ok()) return fail("--out", s);
  std::printf("pose library: %d poses (training poses of one subject and their mirror images)\n",
              static_cast<int>(data->pose_library.rows()));
  return 0;
}

// The --components help of fit and fit-bench, from the constants the fit uses.
std::string ComponentsHelp() {
  return absl::StrCat("shape components (default: min(", kDefaultShapeComponents,
                      ", the model's count); the coarse stage fits the first ",
                      kCoarseShapeComponents, " until it converges, then all)");
}

}  // namespace

void AddFitCommand(CLI::App& app, int* exit_code) {
  auto* cmd = app.add_subcommand("fit", "Fit the model to a scan (PLY, PCD, OBJ or XYZ)");
  auto args = std::make_shared<FitArgs>();
  cmd->add_option("--model", args->model, "model file (.ssm)")->required();
  cmd->add_option("--scan", args->scan, "scan: .ply (ascii/binary), .pcd, .obj or .xyz")
      ->required();
  cmd->add_option("--out", args->out, "fitted model mesh T(beta, theta), .ply or .obj, scan frame");
  cmd->add_option("--out-registration", args->out_registration,
                  "free-form registration V, .ply or .obj, scan frame");
  cmd->add_option("--out-neutral", args->out_neutral, "neutral body T(beta, 0), metres");
  cmd->add_option("--report", args->report, "JSON report");
  cmd->add_option("--components", args->components, ComponentsHelp());
  cmd->add_option("--symmetry", args->symmetry, "symmetric | learned | free")
      ->capture_default_str();
  cmd->add_option("--units", args->units, "auto | m | mm | cm")->capture_default_str();
  cmd->add_option("--up", args->up, "auto | x | y | z | -x | -y | -z")->capture_default_str();
  cmd->add_flag("--partial", args->partial, "single-view scan: scan-to-model terms only");
  cmd->add_option("--max-iterations", args->max_iterations, "alternation iterations, >= 1")
      ->capture_default_str();
  cmd->add_option("--time-limit", args->time_limit_s, "wall-clock budget in seconds")
      ->capture_default_str();
  cmd->add_option("--threads", args->threads, "threads for correspondences and Ceres")
      ->capture_default_str();
  cmd->add_option("--shape-prior", args->shape_prior, "weight of the Gaussian shape prior, >= 0")
      ->capture_default_str();
  cmd->add_option("--loss-scale", args->loss_scale_m,
                  "robust (Cauchy) loss scale of the point residuals in metres, in (0, 1]")
      ->capture_default_str();
  cmd->add_flag("--search-limbs", args->search_limbs,
                "search every limb's direction before the articulated fit");
  cmd->add_flag("--keep-planes", args->keep_planes,
                "fit floors and walls as body surface: no plane removal");
  cmd->callback([args, exit_code] { *exit_code = RunFit(*args); });

  auto* bench = app.add_subcommand(
      "fit-bench", "Fit synthetic scans of a dataset's held-out registrations and report M_abs");
  auto b = std::make_shared<BenchArgs>();
  bench->add_option("--model", b->model, "model file (.ssm)")->required();
  bench->add_option("--dataset", b->dataset, "dataset folder (symscape-model prepare)")->required();
  bench->add_option("--set", b->set, "shapes | poses | both")
      ->capture_default_str()
      ->check(CLI::IsMember({"shapes", "poses", "both"}));
  bench->add_option("--count", b->count, "scans per set")->capture_default_str();
  bench->add_option("--points", b->points, "surface points per scan")->capture_default_str();
  bench->add_option("--noise-mm", b->noise_mm, "Gaussian noise sigma")->capture_default_str();
  bench->add_option("--outliers", b->outliers, "outlier fraction")->capture_default_str();
  bench
      ->add_option("--floor", b->floor,
                   "points on a floor disk (0.8 m radius) under the feet, as a fraction of "
                   "--points")
      ->check(CLI::Range(0.0, 1.0))
      ->capture_default_str();
  bench
      ->add_option("--wall", b->wall,
                   "points on a wall 0.3 m behind the body (2 m wide), as a fraction of --points")
      ->check(CLI::Range(0.0, 1.0))
      ->capture_default_str();
  bench->add_flag("--partial", b->partial, "single-view scans");
  bench->add_option("--components", b->components, ComponentsHelp());
  bench->add_option("--threads", b->threads, "threads per fit")->capture_default_str();
  bench->add_option("--seed", b->seed, "random seed")->capture_default_str();
  bench->add_option("--shape-prior", b->shape_prior, "shape prior weight")->capture_default_str();
  bench
      ->add_option("--shape-displacement-steps", b->shape_displacement_steps,
                   "β steps per stitch of the shape components' displacements, >= 1: at least "
                   "this many, more while no part has turned 3° (1: every step exact; "
                   "FitOptions::shape_displacement_steps)")
      ->capture_default_str();
  bench
      ->add_option("--loss-scale", b->loss_scale_m,
                   "robust (Cauchy) loss scale of the point residuals in metres, in (0, 1]")
      ->capture_default_str();
  bench->add_option("--max-iterations", b->max_iterations, "alternation iterations per fit, >= 1")
      ->capture_default_str();
  bench->add_option("--only", b->only, "fit only this test mesh of each set");
  bench->add_option("--pick", b->pick,
                    "fit only the scan at this position of the selected set (from 0), the same "
                    "synthetic scan as in the whole set's run");
  bench->add_option("--time-limit", b->time_limit_s, "wall-clock budget per fit in seconds")
      ->capture_default_str();
  bench->add_flag("--search-limbs", b->search_limbs,
                  "search every limb's direction before the articulated fit (FitOptions)");
  bench->add_flag("--no-pose-hypotheses", b->no_pose_hypotheses,
                  "start from the rest pose only, not from the model's pose library");
  bench->add_flag("--no-limb-rescue", b->no_limb_rescue,
                  "no limb rescue after the coarse stage (FitOptions::rescue_limbs)");
  bench->add_flag("--no-front-back", b->no_front_back,
                  "no front/back check of the chosen start (FitOptions::front_back_check)");
  bench->add_flag("--no-mirror-check", b->no_mirror_check,
                  "no check of a library start's missing mirror image (FitOptions::mirror_check)");
  bench->add_flag("--no-wrist-search", b->no_wrist_search,
                  "no search of the forearms' twist and the hands (FitOptions::search_wrists)");
  bench->add_flag("--keep-planes", b->keep_planes,
                  "fit floors and walls as body surface (FitOptions::remove_planes off)");
  bench->add_option("--write-scans", b->write_scans, "also write each synthetic scan (PLY) here");
  bench
      ->add_option(
          "--offset", b->offset,
          "first test mesh of each set; an offset below the set's step gives a disjoint set")
      ->capture_default_str();
  bench->add_flag("--start-from-truth", b->start_from_truth,
                  "diagnostic: start from the true placement and Procrustes pose (no search)");
  bench->add_flag(
      "--stages", b->stages,
      "diagnostic: the error (core rotation, limb chains) after every stage of each fit");
  bench->add_flag("--start-from-known", b->start_from_known,
                  "diagnostic: start from the shape and pose fitted to the truth with known "
                  "correspondences (the eval's vertex-to-vertex fit; no search)");
  bench->add_flag("--start-from-library", b->start_from_library,
                  "diagnostic: start from the true placement and the library pose nearest the "
                  "truth's joints");
  CLI::Option* registration =
      bench->add_flag("--registration", b->registration,
                      "diagnostic: also print the M_abs of the fit's free-form registration V");
  bench
      ->add_flag("--refit-registration", b->refit_registration,
                 "diagnostic (with --registration): refit shape and pose to V vertex to vertex")
      ->needs(registration);
  bench->add_option("--report", b->report, "JSON report");
  bench->callback([b, exit_code] { *exit_code = RunBench(*b); });

  auto* library = app.add_subcommand(
      "pose-library", "Add the pose library (training poses for the fit) to a trained model");
  auto l = std::make_shared<LibraryArgs>();
  library->add_option("--model", l->model, "model file (.ssm)")->required();
  library->add_option("--dataset", l->dataset, "the dataset the model was trained on")->required();
  library->add_option("--out", l->out, "model file to write (may be --model)")->required();
  library->add_option("--threads", l->threads, "threads refitting the poses (0: all cores)")
      ->capture_default_str();
  library->callback([l, exit_code] { *exit_code = RunPoseLibrary(*l); });
}

}  // namespace symscape::tools
