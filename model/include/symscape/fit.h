// Fitting the model to a point cloud (paper Section 5, Eq. 11-12).
#ifndef SYMSCAPE_FIT_H_
#define SYMSCAPE_FIT_H_

#include <functional>
#include <optional>
#include <string>
#include <vector>

#include "absl/status/status.h"
#include "absl/status/statusor.h"
#include "symscape/body_model.h"
#include "symscape/point_cloud.h"
#include "symscape/pose.h"
#include "symscape/types.h"

namespace symscape {

enum class SymmetryMode { kSymmetric, kLearned, kFree };
enum class Units { kAuto, kMetres, kMillimetres, kCentimetres };
enum class UpAxis { kAuto, kX, kY, kZ, kMinusX, kMinusY, kMinusZ };

const char* SymmetryModeName(SymmetryMode m);
absl::StatusOr<SymmetryMode> ParseSymmetryMode(const std::string& s);
const char* UnitsName(Units u);
absl::StatusOr<Units> ParseUnits(const std::string& s);
const char* UpAxisName(UpAxis a);
absl::StatusOr<UpAxis> ParseUpAxis(const std::string& s);

// Progress report passed to FitOptions::progress between iterations.
struct FitProgress {
  std::string stage;             // "coarse", "fine", "refit", "registration"
  int iteration = 0;             // within the stage
  double scan_to_model_mm = -1;  // current mean distance
};

// The body as one stage of the fit left it (FitOptions::snapshot, diagnostics).
struct FitSnapshot {
  // "align": the chosen start as placed, before any articulated iteration; "start": after the
  // start trials and the front/back check; "coarse-first": when the coarse stage's first phase
  // (kCoarseShapeComponents) converged, only when a second phase with all shape components
  // follows; "coarse": after the coarse stage; "limb-search" and
  // "chain-search" and "transplant-search": right after each limb search of a rescue round (whole
  // parts, two-part chains, library limbs), "limb-refit", "chain-refit" and "transplant-refit":
  // after their refits (a transplant that moves no limb has neither); "rescue": after the limb
  // rescue (kept or not); "wrists": after the wrist search; "fine": after the fine stage (as it
  // was before the stage when the stage is undone); "final": the result (after the refit, when it
  // runs).
  std::string stage;
  Vertices mesh;  // T(β, θ) in the scan's frame and units
};

// Symmetric shape components: FitOptions::shape_components' default (the tools and the server
// take at most the model's count), and how many of them the start trials and the coarse stage's
// first phase fit (coarse to fine: the coarse stage's second phase and the fine stage fit all).
// 40 against 30 (fit-bench, the nine sets of deploy/bench/fit-accuracy.sh): median M_abs wider
// posed set 8.07 -> 8.02 mm, posed 7.38 -> 7.19 and 7.25 -> 7.18, from the true pose 7.96 -> 7.78
// and 7.43 -> 7.20, shapes 3.51 -> 3.37, single views 4.80 -> 4.74 and 5.02 -> 4.86, every scan
// still oriented; CPU per fit the same within noise (one interleaved round: 0.99 on posed scans
// and on rest scans).
inline constexpr int kDefaultShapeComponents = 40;
inline constexpr int kCoarseShapeComponents = 20;
// kDefaultShapeComponents, or the model's count when it has fewer: the shape components of a fit
// that asks for none (the tools, the server).
int DefaultShapeComponents(const BodyModel& model);

// Controls Fit(). Defaults suit a full-body scan.
struct FitOptions {
  // Symmetric shape components used, 0..model's count; the start trials and the coarse stage's
  // first phase use at most kCoarseShapeComponents of them.
  int shape_components = kDefaultShapeComponents;
  SymmetryMode symmetry = SymmetryMode::kSymmetric;
  Units units = Units::kAuto;
  UpAxis up_axis = UpAxis::kAuto;
  bool partial = false;  // single-view scan: scan->model terms only
  // Alternation iterations over all stages, >= 1. 45: the coarse stage may take the whole budget
  // (posed scans) and the fine stage gets what is left; with 30 the posed scans whose coarse
  // stage ran to the cap got no fine stage (fit-bench: posed #125 7.50 -> 6.35 mm, second posed
  // set #62 7.13 -> 5.91, single view #125 5.19 -> 4.33 with 45; fits that converge are unchanged).
  // 70: posed #75 (standing02) still ran its coarse stage to the cap of 45 (8.76 mm, no fine
  // stage); it converges after 54 coarse iterations at 7.59 mm. 90: 11 of the wider posed set's 39
  // scans and 4 of the 16 posed ones still ran to the cap of 70; with 90 the medians went 7.91 ->
  // 7.52 mm (wider set), 7.19 -> 6.78 (posed; #75 7.19 -> 6.47). Rest scans and single views
  // converge well before any of these caps.
  int max_iterations = 90;
  double time_limit_s = 30.0;         // wall-clock budget, > 0
  double robust_loss_scale_m = 0.02;  // Cauchy/Huber scale for point residuals, > 0
  bool return_registration = false;   // also compute the free-form registration V
  // Multiplies the Gaussian shape prior (from the model's variances), >= 0; 0 = no prior.
  double shape_prior_weight = 1.0;
  // β steps against the points per stitch of the shape components' displacements, >= 1. The steps
  // in between reuse them for J^T J, with the exact gradient and a line search; 1 makes every
  // step the exact Gauss-Newton step. 4: both posed benchmark sets at or below the exact step's
  // median M_abs, 14-15% fewer instructions per fit; 8 was faster but moved two posed scans by
  // 2-9 mm. After this many steps (above 1) they are stitched again only once some part has
  // turned by more than 3° since they were.
  int shape_displacement_steps = 4;
  int max_points = 200000;  // larger clouds are rejected (ResourceExhausted)
  int num_threads = 1;      // >= 1
  // Before the articulated iterations, swing every limb to its best-scoring direction about its
  // joint (internal/fit_limb_search.h), for scans far from the rest pose. Off by default: on the
  // default model it does not yet improve the held-out posed scans and it disturbs near-rest fits.
  bool search_limbs = false;
  // Also start from the model's pose library (ModelData::pose_library): each training pose is
  // tried as a start, with its own orientation search, and the short articulated fits of the best
  // starts decide; the fits start from the row as the model fits it (pose_library_fitted) where
  // the file has it. Without a library (older model files) the fit starts from the rest pose only.
  bool pose_hypotheses = true;
  // After the coarse stage, when more than 0.3% of the scanned surface is over 5 cm from the
  // model (a limb the model does not cover), search the limbs again (library limbs, swings, bent
  // chains) and refit; the result is kept only when it scores better. Costs one correspondence
  // pass on scans the coarse stage explains.
  bool rescue_limbs = true;
  // Then, on full scans, turn each forearm about its own axis and each hand to where the arm's
  // points fit best (stage "wrists"): the articulated ICP leaves both near where they started.
  bool search_wrists = true;
  // When the fit starts from a library pose (or from the rest pose on a scan found posed), also
  // fit that pose turned 180° about the up axis for a few iterations and keep the better-scoring
  // one (posed scans can be matched facing backwards).
  bool front_back_check = true;
  // When the fit starts from a library pose whose mirror image is not in the library (a nearly
  // symmetric pose: the library drops mirrors that close), also fit the mirror image for a few
  // iterations and keep the better-scoring one.
  bool mirror_check = true;
  // Before anything else, find large planes beside the body (a floor or platform under the feet,
  // a wall behind) and leave their points out of the fit (internal/fit_planes.h); the summary
  // counts them. Off: every point is fitted as body surface.
  bool remove_planes = true;

  // Diagnostics (fit-bench --start-from-truth, tests): a known placement and pose to start from.
  // The orientation search and the start trials are skipped, so that the articulated stages can
  // be measured apart from the search that normally finds their start. Never set by a user-facing
  // path; the scan's units are still resolved as usual.
  struct Start {
    // x_model = rotation * x_metric + translation (x_metric: the scan in metres, scan axes).
    Eigen::Matrix3d rotation = Eigen::Matrix3d::Identity();
    Eigen::Vector3d translation = Eigen::Vector3d::Zero();
    Pose pose;  // model frame; its translation places the root part's centroid
    // Shape to start from (the mean shape when empty); resized to the fit's shape components.
    Eigen::VectorXd shape;
  };
  std::optional<Start> start;
  // Polled between iterations; returning true stops the fit (termination kCancelled).
  std::function<bool()> should_stop;
  // Called between iterations (may be empty).
  std::function<void(const FitProgress&)> progress;
  // Diagnostics (fit-bench --stages): called with the body after each stage (may be empty; the
  // fit's result is the same either way).
  std::function<void(const FitSnapshot&)> snapshot;

  // InvalidArgument naming the first field out of range.
  absl::Status Validate(const BodyModel& model) const;
};

struct DistanceStats {
  double mean_mm = -1, median_mm = -1, p95_mm = -1;
};

// One stage of a fit, in order: "align" (the orientation search's and the start trials'
// iterations), "coarse", "limbs" (the limb rescue's refit iterations), "wrists" (the wrist
// search's candidate bodies), "fine", "refit" (posed full scans) and "registration" (when V is
// returned). Only the coarse and fine iterations count against FitOptions::max_iterations.
struct StageTiming {
  std::string stage;
  int iterations = 0;
  double seconds = 0;
};

// Always returned with the result: non-convergence is data, not an error.
struct FitSummary {
  enum class Termination { kNotRun, kConverged, kIterationLimit, kTimeLimit, kCancelled };
  Termination termination = Termination::kNotRun;
  std::string message;
  std::vector<StageTiming> stages;
  // Of the points fitted (the scan without the planes removed, see FitOptions::remove_planes).
  DistanceStats scan_to_model, model_to_scan;  // model_to_scan stays -1 for partial scans
  double outlier_fraction = 0;
  int planes_removed = 0;        // floors and walls found and left out
  int plane_points_removed = 0;  // scan points on them
  double seconds = 0;
  // Alignment found: scan frame -> model frame is x_model = scale * R_align * x_scan + t_align.
  double scale = 1;
  Eigen::Matrix3d rotation = Eigen::Matrix3d::Identity();
  Eigen::Vector3d translation = Eigen::Vector3d::Zero();
  Units units_used = Units::kMetres;
  UpAxis up_axis_used = UpAxis::kY;
  // The start the fit kept: -1 for the rest pose, 0..n-1 for row n of the model's pose library;
  // n and above are the fit's own starts appended after the model's rows (the arms-out pose).
  int start_pose = -1;
  bool start_mirrored = false;  // the fit started from the mirror image of that library pose
  int start_hypotheses = 0;     // starts (orientation and pose) given a short articulated fit
};
const char* TerminationName(FitSummary::Termination t);

struct FitResult {
  ShapeParams shape;
  Pose pose;              // in the model frame
  Vertices mesh;          // T(β, θ) in the scan's frame and units
  Vertices registration;  // V in the scan's frame and units (empty unless asked)
  Vertices neutral;       // T(β, 0) in metres, model frame
  FitSummary summary;
};

// Builds what every fit against `model` shares (the mean body, its posed references from the pose
// library, the alignment search's KD-trees) and keeps it with the model; the first Fit() does it
// otherwise, and pays for it. Thread-safe; later calls return at once. A server calls it when it
// loads its model, so that the first request is not slower than the others. FailedPrecondition
// for a model the fit cannot use (no per-face shape space).
absl::Status WarmFitCache(const BodyModel& model);

// Fits `model` to `scan`. Errors: InvalidArgument (empty/tiny cloud, non-finite values, degenerate
// or absurdly sized cloud, bad options), ResourceExhausted (too many points).
absl::StatusOr<FitResult> Fit(const BodyModel& model, const PointCloud& scan,
                              const FitOptions& options);

}  // namespace symscape

#endif  // SYMSCAPE_FIT_H_
