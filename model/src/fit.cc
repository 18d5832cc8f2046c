// Fitting the body model to a point cloud (paper Section 5, Eq. 11-12; model.md "Reconstruction").
//
// Stages (FitSummary::stages):
//   align         units, up axis, facing and placement (internal/fit_align.h)
//   coarse        articulated ICP: correspondences on the model mesh T(β, θ), a Ceres pose solve
//                 with robust point terms (every part moved rigidly, parts tied at their joints),
//                 then a β step against the points (T is linear in β for fixed θ; see
//                 HeldShapeStep); few components first, subsampled points; once converged
//                 with kCoarseShapeComponents, on with all the shape components until it
//                 converges again
//   fine          the paper's alternation with free vertices V: correspondences on V, V by the
//                 sparse stitching solve with point terms, θ by a Ceres solve of the stitching
//                 energy against V plus point terms on the model mesh, a β step against those
//                 point terms (a single view: a linear solve against V's edges)
//   refit         a last V step, then θ fitted to V's vertices vertex to vertex, β held (full
//                 scans after a fine stage, but not scans the rest-coverage test found to be rest
//                 scans)
//   registration  a last V step against the final model (only when asked for V)
#include "symscape/fit.h"

#include <algorithm>
#include <array>
#include <chrono>
#include <cmath>
#include <cstdint>
#include <exception>
#include <limits>
#include <memory>
#include <new>
#include <numeric>
#include <random>
#include <string>
#include <vector>

#include <Eigen/Cholesky>
#include <ceres/ceres.h>

#include "absl/strings/str_cat.h"
#include "internal/correspondence.h"
#include "internal/edge_energy_cost.h"
#include "internal/fit_align.h"
#include "internal/fit_limb_search.h"
#include "internal/fit_mesh.h"
#include "internal/fit_model_cache.h"
#include "internal/fit_planes.h"
#include "internal/fit_pose_library.h"
#include "internal/fit_trials.h"
#include "internal/fit_vertex_solve.h"
#include "internal/joint_connection_cost.h"
#include "internal/joint_rotation_prior_cost.h"
#include "internal/normal_equations_cost.h"
#include "internal/point_to_surface_cost.h"
#include "symscape/eval.h"
#include "symscape/status_macros.h"

namespace symscape {
namespace {

using internal::EdgeMatrix;
using internal::FaceMatrix;
using internal::Normals;
using internal::PointIndex;
using internal::SurfacePoint;
using RowMatrix3d = Eigen::Matrix<double, 3, 3, Eigen::RowMajor>;
using Termination = FitSummary::Termination;

// --- Weights. Residuals are normalised so that each data term is worth a fixed number of
// "effective" independent observations whatever the sample size: model error is correlated
// across neighbouring points, so counting all of them would make the priors meaningless.
constexpr double kPointSigmaM = 0.01;      // point residual scale (noise plus model error)
constexpr double kEdgeSigmaM = 0.002;      // edge residual scale of the stitching energy
constexpr double kEffectivePoints = 500;   // worth of each correspondence direction
constexpr double kEffectiveEdges = 2000;   // worth of the stitching energy in θ and β solves
constexpr double kPlaneWeight = 1.0;       // point-to-plane part of a point residual
constexpr double kPointWeight = 0.3;       // point-to-point part
constexpr double kJointWeight = 100;       // joints stay connected: ≫ the point terms
constexpr double kJointPriorWeight = 3.0;  // weak pull of every joint towards the rest pose
constexpr double kVertexDataWeight = 2.0;  // V step: total point weight per vertex
constexpr double kLearnedAsymPrior = 10;   // learned mode: prior on antisymmetric coefficients
constexpr double kFreeAsymPrior = 0.01;    // free mode: weak prior
constexpr double kDeadZoneSpacings = 0.7;  // model-to-scan dead zone, in sample spacings
// Model vertices within this of a removed plane's band (or beyond it) get no model-to-scan term.
constexpr double kHiddenByPlaneM = 0.01;

// --- Schedule.
constexpr int kCoarseScanPoints = 1500;
constexpr int kCoarseModelPoints = 1500;
constexpr int kFineScanPoints = 6000;
constexpr int kFineModelPoints = 6000;
// Point terms of the fine stage's θ step (beside V's edges). 6000 were no better than 1500 from
// the true pose (10.9 mm median either way, before the points-based β step) and cost more. 3000
// against 1500 (fit-bench, with kCoarseConvergedMovedM and a budget of 45 iterations): from the
// true pose mean 8.00 -> 7.93 mm, posed sets median 11.65 -> 11.52 and 8.40 -> 8.38, held-out
// shapes 4.09 -> 4.02 (worst 4.65 -> 4.60), single view 5.75 -> 5.69 (worst 8.03 -> 7.94), within
// 0.15 mm of each other per scan, at about the same CPU time per rest scan.
constexpr int kFinePoseScanPoints = 3000;
constexpr int kFinePoseModelPoints = 3000;
// Model-to-scan targets. A scan point is isolated (a scanner's stray point; the benchmark's uniform
// outliers) when its kIsolationNeighbours-th nearest scan point is farther than kIsolationFactor
// times the median of that distance over kIsolationSample points of the scan (the scan's own
// spacing, whatever its units, density or view). A vertex whose nearest scan point is isolated is
// matched to the nearest of its kTargetCandidates nearest scan points that is not.
constexpr int kIsolationNeighbours = 4;
constexpr double kIsolationFactor = 4.0;
constexpr int kIsolationSample = 256;
constexpr int kTargetCandidates = 16;
constexpr int kStatsScanPoints = 20000;
constexpr int kStatsModelPoints = 20000;
// The β steps' held displacements are stitched again after FitOptions::shape_displacement_steps
// steps only once a part has turned by more than this since they were: until then their J^T J is
// that of a body within this turn of the current one (the steps' gradients and line searches are
// exact either way).
constexpr double kHeldBasisTurnRad = 3.0 * M_PI / 180;
// Components of the coarse β steps: the first kFewComponents for kFewComponentIterations, then
// kCoarseShapeComponents (fit.h) until the coarse stage converges (the first phase), then all
// FitOptions::shape_components until it converges again (the second phase, which the limb rescue
// keeps); the fine stage's β steps fit all of them too. The second phase stopping at the first
// phase's test (kSecondPhaseConvergedMovedM is the present one's) against 30 in the fine stage
// alone (fit-bench, the nine sets of deploy/bench/fit-accuracy.sh): median M_abs posed 7.66 -> 7.13
// mm, second posed set 7.29 -> 7.23, from the true pose 7.92 -> 7.94, wider posed set 8.43 -> 8.33
// (from the true pose 7.74 -> 7.56), shapes 4.31 -> 4.00 and 4.10 -> 4.00, single views 5.58 ->
// 4.95 and 5.25 -> 5.11, every scan still oriented; the second phase took 0-17 more coarse
// iterations on the 16 posed scans (median 4; the fine stages 17 fewer in all) and a posed fit 2-8%
// more CPU (the 16 posed scans interleaved one by one: geometric mean of the ratios 1.08 and 1.02
// in two runs of two rounds each). A second phase held to 3 iterations, or stopped at the rest
// scans' 0.5 mm, kept less of the gain (posed 7.51 mm, single view 5.34, wider set from the true
// pose 7.93 and 7.99). 30 components from the coarse stage's first iteration on (the trials kept at
// 20) gave about as much (posed 7.25, second set 7.28, wider set 8.26, from the true pose 7.50 mm;
// shapes 4.16, single view 4.93) for 24% more CPU per posed fit: the stage converged later, each
// iteration dearer. 30 in the fine stage alone against 20 everywhere had gained 7.75 -> 7.66
// (posed), 8.69 -> 8.43 (wider set) for about 5% more CPU.
constexpr int kFewComponents = 5;
constexpr int kFewComponentIterations = 2;
constexpr double kInitialLossScaleM = 0.1;
constexpr double kInitialGateM = 0.5;
constexpr size_t kMaxOrientationTrials = 4;
// Start trials of a posed full scan (not a rest scan, not a single view). fight01 (posed #50) was
// lost from every one of the 4 best-scoring starts (108 mm); from the 8 best it starts from rest
// and ends at 13.2 mm (with the fitted library rows), with every other posed benchmark scan's start
// unchanged, for 1.5-3 s more per posed fit. Only scans the rest-coverage test finds posed.
constexpr size_t kMaxPosedOrientationTrials = 8;
constexpr int kPosedReferences = 10;  // library poses given an orientation search
constexpr int kPosedFinalists = 6;    // their best orientations given the longer ICP
// A scan is clearly posed when the best library pose's rigid score is below this fraction of the
// rest pose's; it then has this many more library poses searched (the next by the descriptor).
constexpr double kPosedScanRatio = 0.8;
constexpr int kMorePosedReferences = 20;
// A full scan is a rest scan, and gets no library search, when the fractions of its points off
// the rest body and of the rest body off it (internal::RestCoverage, 5 cm; 3% of a benchmark
// scan's points are outliers) sum to less than this. Measured on synthetic scans of 40 held-out
// shapes: 0.027-0.127; of 40 held-out posed registrations: 0.115 (a near-rest pose whose fit
// starts from rest either way), then 0.18-1.16; of the 16 posed benchmark scans 0.177-0.94 but
// for the near-rest #187 (0.029).
constexpr double kRestScanUnexplained = 0.15;
constexpr double kTrialScoreRatio = 1.5;  // orientations scoring within this factor are tried
constexpr int kRigidIterations = 4;       // first coarse iterations move the body rigidly
constexpr int kCeresIterations = 10;
// The coarse stage has converged when its mean match distance changed by less than
// kCoarseConvergedRelative and the mesh moved by less than kCoarseConvergedMovedM (RMS over the
// vertices) in one iteration. At 0.5 mm the stage stopped while the limbs and the shape were still
// settling; at 0.2 mm (fit-bench, 8 scans per set, against 0.5): from the true pose mean 8.59 ->
// 8.14 mm (7 of 8 better), posed sets 11.81 -> 11.65 and 9.29 -> 8.40 median (every fitted scan
// but one better, by up to 2.2 mm), held-out shapes 4.41 -> 4.09 (worst 6.27 -> 4.65, every scan
// better), single view 6.00 -> 5.75 (worst 7.62 -> 8.03), for about 4 more iterations on a rest
// scan (CPU per fit 1.15 -> 1.49 s median on a loaded machine). 0.3 mm was in between (posed
// 11.76 and 8.82, shapes 4.26), 0.1 mm no better than 0.2 from the true pose, and a 1% relative
// test changed nothing.
// Scans the rest-coverage test finds to be rest scans keep 0.5 mm: their 4 more iterations took
// the rest-scan median CPU per fit from 1.05 to 1.24-1.27 s on a quiet machine, and on the same
// machine half an hour later from 1.31-1.44 to 1.64-1.71 s, over the 1.5 s goal, for a gain
// (shapes 4.41 -> 4.02 mm median) on a set already 2x under its 8 mm goal.
constexpr double kCoarseConvergedRelative = 0.02;
constexpr double kCoarseConvergedMovedM = 0.0002;
constexpr double kRestScanConvergedMovedM = 0.0005;
// The coarse stage's second phase (all the shape components, see kFewComponents) has converged
// when the mesh moved by less than this, on every scan, rest scans included. Against the first
// phase's test (0.2 mm, rest scans 0.5; fit-bench, the nine sets of deploy/bench/fit-accuracy.sh):
// median M_abs shapes 4.00 -> 3.51 mm and 4.00 -> 3.12 on the 40 wider shapes, single views 4.95
// -> 4.80 and 5.11 -> 5.02, wider posed set 8.33 -> 8.07 (#151 26.6 -> 9.6, #136 20.1 -> 8.4; #66
// 31.9 -> 101.2, its right arm and now its legs lost, still oriented), from the true pose 7.56 ->
// 7.43; posed 7.13 -> 7.38 (#75 7.13 -> 7.38, the rest of the set within 0.25 mm and mostly
// better), second posed set 7.23 -> 7.25. It costs rest scans 9-12 more coarse iterations (median)
// and posed scans about 5: CPU per fit, interleaved one by one in the same two rounds, 1.08 times
// fae958c's on the 16 posed scans (52b6411, the second phase at the first phase's test: 1.02) and
// 1.18 on the 8 rest scans of the shapes set (52b6411: 1.00), median 0.91 s against 0.81. At
// 0.05 mm one wider posed scan ended facing the wrong way (38/39 oriented; median 8.24 mm); with
// the fine stage's cap at 20 and its test at 0.15 mm as well the medians moved by at most 0.07 mm.
constexpr double kSecondPhaseConvergedMovedM = 0.0001;
constexpr int kMaxFineIterations = 12;
// The fine stage is undone when it leaves the fit's score (Fitter::Score) more than this many times
// what it was before the stage. On the wider posed set the stage changed the score by 0.91-1.15x,
// but for #151 with 90 iterations, whose fine stage (12 iterations) took it from 9.7 to 23.9 mm
// M_abs and its score 2.42x.
constexpr double kFineUndoScoreRatio = 1.5;
// Levenberg-Marquardt iterations of the final pose refit to the registration V (each about 0.1 s:
// 3 stitches per part for its Jacobian). From the true pose 2 iterations kept all but 0.01-0.04 mm
// of the gain of 15 (8.16 against 8.15 mm median) at 0.2-0.3 s instead of 0.4-0.8. Only the first
// differences its Jacobian; the second updates it along the first's step (Broyden): on both posed
// sets and from the true pose every scan within 0.03 mm of two differenced Jacobians but #50
// (+0.19) and #112 and #137 (+0.07, -0.09), for about 45 stitches less (1 iteration alone: #50
// +0.70, 6 scans +0.06-0.13).
constexpr int kRefitPoseIterations = 2;
constexpr int kRefitDifferencedIterations = 1;
// Limb rescue after the coarse stage. Scan points this far from the model are unexplained, and
// those that are not isolated (ClassifyScanRows) are surface that no part of the model covers: the
// rescue runs when more than kRescueUnexplained of a sample of kUnexplainedSample scan points are.
// Isolated points are outliers, which no limb should be moved onto. On the 16 posed benchmark
// scans and 39 more (--count 48 --offset 1), every fit that ended within 12 mm of the truth left
// 0.0000 of its scan such surface, and the fits that lost a hand or the feet (15-42 cm off)
// 0.0068-0.0152, but for the seated #25, whose lost hand lies on the body (0.0003).
// The rule it replaces counted every unexplained point against 4%, just over the benchmark's 3%
// uniform outliers: it did not run on four scans whose left hand ended 35-42 cm from the truth
// (3.3-3.7% unexplained, of which 0.7-1.0% surface), and a scan with more outliers would have had
// the rescue run on every fit.
constexpr double kUnexplainedM = 0.05;
constexpr int kUnexplainedSample = 6000;
constexpr double kRescueUnexplained = 0.003;
constexpr int kRescueIterations = 6;
constexpr int kRescueRounds = 2;  // a second round only after a first that scored better
// A rescue is kept only when it lowers the score by 10%: on the held-out posed scans smaller gains
// were as often limbs moved onto the wrong points (M_abs 34 and 51 mm worse) as wins of a few mm.
// Or when it lowers the score at all and covers at least half of the unexplained surface: a hand
// is too little of the body to move the score by 10%. Posed #0 of the benchmark (the left hand
// 38 cm off) went from 52.1 to 21.7 mm M_abs that way (its best refit scored 3.7% better and
// covered all of the 0.73% unexplained), and #56 and #136 of the wider set from 58.2 and 61.5 to
// 14.1 and 10.2 mm; no other fit of the posed, rest and single-view benchmark sets changed.
constexpr double kRescueMinGain = 0.9;
constexpr double kRescueCoveredFraction = 0.5;
// Wrist search, after the limb rescue: the forearm's twist about its own axis and the hand's
// orientation, which the articulated ICP leaves near where it started. A forearm is nearly a
// cylinder, so its twist barely moves the surface, but the hands hold 24% of the default body's
// vertices (fingers): started from the truth's Procrustes pose, the stages ended a median 1.8 mm
// worse than from the model's own known-correspondence fit of the truth on the wider posed set,
// and that start's forearms and hands alone (the rest Procrustes) took back 1.0 mm of it; the two
// fits' forearms differed by a median 19-22° of twist. Each arm's end is turned by coordinate
// descent over four angles (the forearm's twist, carrying the hand, and the hand about the
// forearm's axis and two axes across it), each tried at ±1 and ±2 steps of kWristStepDeg, then at
// ±1 step of half and a quarter of it (kWristLevels levels, 32 candidates; ±2 steps at every level
// fitted the wider posed set the same to 0.01 mm on average with 48, two levels 0.16 mm worse).
// Every candidate is synthesised, the whole body stitched (the pose-dependent deformation moves
// the fingers with the hand; only the faces that depend on the turned parts are deformed again),
// and scored on the arm alone. Both arms are tried in the same synthesis and kept apart. Legs
// searched the same way changed no posed scan (mean -0.03 mm), so only the arms are.
constexpr double kWristStepDeg = 20;
constexpr int kWristLevels = 3;
// The scan points scored for an arm: of the first kWristScanSample (scan_order_), those whose
// nearest mesh vertex is the arm's and within kWristRegionM; distances truncated at
// kWristTruncationM, in both directions; every kWristVertexStride-th vertex of the arm.
constexpr int kWristScanSample = 6000;
constexpr double kWristRegionM = 0.08;
constexpr double kWristTruncationM = 0.03;
constexpr int kWristVertexStride = 3;

// Front/back check of a library start: the same pose turned 180° about the up axis gets this many
// coarse iterations (at least; as many as the start trials ran) and replaces the start when it
// then scores better. Posed silhouettes seen from the front and the back differ by little (fight01
// was fitted facing backwards), and the orientation search's rigid scores do not tell them apart.
constexpr int kFlipIterations = 6;
// Start trials of one pose closer than this in rotation are the same start (the orientation
// searches keep finalists at least this far apart).
constexpr double kSameStartRad = M_PI / 6;

// The front/back check's turn: 180° about the model's up axis (+y).
Eigen::Matrix3d HalfTurnAboutUp() { return Eigen::Vector3d(-1, 1, -1).asDiagonal(); }

// The largest angle between two lists' rotations, index by index (infinite when their lengths
// differ).
double LargestTurnRad(const std::vector<Eigen::Matrix3d>& a,
                      const std::vector<Eigen::Matrix3d>& b) {
  if (a.size() != b.size()) return std::numeric_limits<double>::infinity();
  double largest = 0;
  for (size_t k = 0; k < a.size(); ++k) {
    largest = std::max(largest, Eigen::AngleAxisd(a[k].transpose() * b[k]).angle());
  }
  return largest;
}

// Adds a further orientation search's counts and finalists to `into`, keeping its finalists best
// first (a stable sort: among equal scores the earlier search's finalist stays ahead).
void MergeSearch(const internal::AlignmentSearch& from, internal::AlignmentSearch* into) {
  into->candidates += from.candidates;
  into->iterations += from.iterations;
  into->finalists.insert(into->finalists.end(), from.finalists.begin(), from.finalists.end());
  std::stable_sort(into->finalists.begin(), into->finalists.end(),
                   [](const internal::Alignment& a, const internal::Alignment& b) {
                     return a.score_m < b.score_m;
                   });
}
// Alignment::reference of the diagnostic start given in FitOptions::start.
constexpr int kGivenStart = -2;

double Now() {
  return std::chrono::duration<double>(std::chrono::steady_clock::now().time_since_epoch()).count();
}

// Time limit and cancellation, polled between iterations and inside Ceres.
class Stopper {
 public:
  Stopper(const FitOptions& options, double start) : options_(options), start_(start) {}
  bool Check() {
    if (reason_ != Termination::kNotRun) return true;
    if (options_.should_stop && options_.should_stop()) {
      reason_ = Termination::kCancelled;
    } else if (Now() - start_ > options_.time_limit_s) {
      reason_ = Termination::kTimeLimit;
    }
    return reason_ != Termination::kNotRun;
  }
  bool stopped() const { return reason_ != Termination::kNotRun; }
  Termination reason() const { return reason_; }

 private:
  const FitOptions& options_;
  double start_;
  Termination reason_ = Termination::kNotRun;
};

// Ends a Ceres solve early, keeping its best iterate.
class StopCallback : public ceres::IterationCallback {
 public:
  explicit StopCallback(Stopper* stopper) : stopper_(stopper) {}
  ceres::CallbackReturnType operator()(const ceres::IterationSummary&) override {
    return stopper_->Check() ? ceres::SOLVER_TERMINATE_SUCCESSFULLY : ceres::SOLVER_CONTINUE;
  }

 private:
  Stopper* stopper_;
};

struct ScanMatch {
  int scan = 0;
  SurfacePoint surface;
};
struct ModelMatch {
  int vertex = 0;
  int scan = 0;
  double distance = 0;
  // The nearest scan point pulled back towards the vertex by the dead zone (see Correspond).
  Eigen::Vector3d target = Eigen::Vector3d::Zero();
  Eigen::Vector3d normal = Eigen::Vector3d::Zero();  // the vertex's, on the matched surface
};
struct Matches {
  std::vector<ScanMatch> scan_to_model;
  std::vector<ModelMatch> model_to_scan;
  double mean_distance_m = 0;  // scan to model, over the kept matches
};

// What Correspond finds before its gate and dead zone, and what it was found for: a surface, a
// placement of the scan (Fitter::placement_) and the point counts. A start trial scores its body
// after each round (gate off) and its next round matches the same body again (gated): the second
// Correspond gates these instead of searching again, with the same result.
struct RawMatches {
  Vertices surface;
  uint64_t placement = 0;  // 0: none
  int num_scan = -1;
  int num_model = -1;
  std::vector<int> rows;                      // scan rows queried
  std::vector<SurfacePoint> nearest_surface;  // per row (face -1: none)
  std::vector<int> verts;                     // model vertices queried (empty for single views)
  std::vector<int> nearest;                   // per vertex, isolated scan points avoided
  std::vector<double> d2;
  Normals vertex_normals;
};

using Component = internal::ShapeComponent;

double Cauchy(double d, double scale) { return 1.0 / (1.0 + (d / scale) * (d / scale)); }

// Σ_j bary_j x(v_j) over `count` rows of x: where a point term of the β steps sits on a mesh (or
// how far it moves with a displacement field).
Eigen::Vector3d AtTerm(const Vertices& x, const int* v, const double* bary, int count) {
  Eigen::Vector3d out = bary[0] * x.row(v[0]).transpose();
  for (int j = 1; j < count; ++j) out += bary[j] * x.row(v[j]).transpose();
  return out;
}

DistanceStats Stats(std::vector<double> d_m) {
  DistanceStats s;
  if (d_m.empty()) return s;
  std::sort(d_m.begin(), d_m.end());
  s.mean_mm = 1000.0 * std::accumulate(d_m.begin(), d_m.end(), 0.0) / d_m.size();
  s.median_mm = 1000.0 * d_m[d_m.size() / 2];
  s.p95_mm = 1000.0 * d_m[std::min(d_m.size() - 1, static_cast<size_t>(0.95 * d_m.size()))];
  return s;
}

class Fitter {
 public:
  // `start`: when the fit was asked for (the time limit counts from there).
  Fitter(const BodyModel& model, const FitOptions& options,
         std::shared_ptr<const internal::FitModelCache> cache, double start)
      : model_(model),
        options_(options),
        body_(model.body()),
        cache_(std::move(cache)),
        topology_(cache_->topology),
        layout_(cache_->layout),
        library_(cache_->library),
        template_edges_(cache_->template_edges),
        start_(start),
        stopper_(options, start_) {}

  absl::StatusOr<FitResult> Run(const PointCloud& scan);

 private:
  // --- Model evaluation for the current state.
  void UpdatePose();  // Q, R, QE and edges from pose_
  // The same for the rows `faces` only: for a pose_ that changed only in parts these faces alone
  // depend on (BodyModel::FacesDependingOn).
  void UpdatePoseFaces(const std::vector<int>& faces);
  // Takes the body to `next`, which differs from pose_ only in the root's rotation and the
  // translation, without synthesising it again (see the definition).
  void MoveRigidly(const Pose& next);
  absl::Status UpdateShape();  // S and edges from shape_
  void UpdateEdges();
  Vertices Stitched(const EdgeMatrix& edges, const Eigen::Vector3d& root) const {
    return model_.Stitch(edges, root);
  }
  void Synthesize() { mesh_ = Stitched(edges_, model_.RootCentroid(pose_)); }
  // d(edges)/d(coefficient) for the current pose: R_f S^c_f Q_f ē_fk.
  EdgeMatrix ComponentEdges(const Component& c) const;

  // --- Steps.
  // `dead_zone_m` > 0 shortens model-to-scan pairs by that much and drops shorter ones.
  absl::Status Correspond(const Vertices& surface, int num_scan, int num_model, double gate,
                          double dead_zone_m, Matches* out);
  // Classifies the scan rows in `rows` that are not classified yet (isolated_).
  void ClassifyScanRows(std::vector<int> rows);
  // Replaces every isolated nearest scan point in `nearest` (of the query rows `which` of
  // `queries`) by the nearest scan point that is not isolated (-1 when none is near).
  void AvoidIsolatedTargets(const Vertices& queries, const std::vector<int>& which,
                            std::vector<int>* nearest, std::vector<double>* d2);
  // θ by the matches (made on the current mesh_: they carry its normals) and, when given, V's
  // edges; `rigid` moves the root alone (MoveRigidly).
  absl::Status PoseStep(const Matches* matches, const Vertices* target, bool rigid,
                        int* ceres_iterations);
  absl::Status ShapeStepEdges(const Vertices& target, const std::vector<Component>& comps);
  // The vertex displacements of the components for the current pose (the stitching of every
  // component's edges, in one wide solve).
  std::vector<Vertices> ShapeDisplacements(const std::vector<Component>& comps) const;
  // The normal equations of the β step against the points (J^T J and J^T r) over the first n of
  // the given displacements, with the mesh's normals given (Jtr may be null).
  void PointShapeSystemFrom(const Matches& matches, const Normals& face_normals,
                            const Normals& vertex_normals, const std::vector<Vertices>& basis,
                            int n, Eigen::MatrixXd* JtJ, Eigen::VectorXd* Jtr) const;
  // The β step against the points of the coarse and fine stages. The components' vertex
  // displacements (the bulk of a coarse iteration) are computed when the components change, after
  // a limb jump or a new start, and once FitOptions::shape_displacement_steps steps have used them
  // and some part has turned by more than kHeldBasisTurnRad since. While they are the current
  // pose's (just computed, or turned with the body by MoveRigidly) the step is the exact
  // Gauss-Newton step, and the body there is the mesh moved by them. The steps in between build
  // J^T J from the held displacements at the current matches, take the exact gradient J^T r (one
  // stitch, by the stitching's transpose) and go to the minimum of the β objective along that
  // direction (one synthesis more, which also gives the body there). So each step lowers the
  // objective for its matches, weights and normals, and a fixed point of these steps is one of
  // the exact step. The mesh is left synthesised at the new coefficients.
  // Only the displacements of `comps` are computed: a start trial dropped after its first round
  // (two iterations of 5 components) never stitches the other 15, and the step that first uses
  // all 20 computes them (only those 15 while the 5 are the current pose's). (In symmetric mode the
  // fine stage's components are the coarse stage's, and its first step may use the coarse stage's
  // displacements; with antisymmetric components it computes its own.)
  absl::Status HeldShapeStep(const Matches& matches, const std::vector<Component>& comps);
  // J^T r of PointShapeSystemFrom, by the stitching's transpose.
  void PointShapeGradient(const Matches& matches, const Normals& face_normals,
                          const Normals& vertex_normals, const std::vector<Component>& comps,
                          Eigen::VectorXd* Jtr) const;
  // The body at the coefficients `moved` of `comps`, as PointShapeQuadratic synthesises it: its
  // shape matrices and edges, its vertices' displacement from mesh_, and ‖J δ‖² of
  // PointShapeSystemFrom's J for the change δ.
  struct ShapeMove {
    FaceMatrix S;
    EdgeMatrix edges;
    Vertices displacement;
    double along = 0;
  };
  // The mesh is synthesised at `moved` (T is linear in β; the shape matrices are summed in
  // floats, as for the fit's own mesh) and compared with mesh_, which must be the current
  // synthesis.
  absl::StatusOr<ShapeMove> PointShapeQuadratic(const Matches& matches, const Normals& face_normals,
                                                const Normals& vertex_normals,
                                                const std::vector<Component>& comps,
                                                const Eigen::VectorXd& moved) const;
  // Calls fn(p, normal, z, w, vertices, bary, count) for each point term of the β steps: the mesh
  // point p (Σ bary_j mesh(vertices_j) over `count` vertices), its unit normal (from the mesh's
  // normals given), its scan target z and its weight w (the Cauchy weight's square root times the
  // direction's normalisation).
  template <typename Fn>
  void ForEachShapeTerm(const Matches& matches, const Normals& face_normals,
                        const Normals& vertex_normals, Fn fn) const;
  // The Gauss-Newton step of a β system with the shape prior: the coefficients of `comps` now,
  // the step, the prior's precisions and the right-hand side b (the step solves A δ = b).
  struct ShapeNewton {
    Eigen::VectorXd current, delta, precision, b;
    double ridge = 0;  // added to A's diagonal beside the precisions
  };
  ShapeNewton NewtonShape(const std::vector<Component>& comps, const Eigen::MatrixXd& JtJ,
                          const Eigen::VectorXd& Jtr) const;
  // The current shape with the coefficients of `comps` set to `values` (the vectors grown as
  // needed).
  ShapeParams WithCoefficients(const std::vector<Component>& comps,
                               const Eigen::VectorXd& values) const;
  // Sets them, and S and the edges.
  absl::Status SetShapeCoefficients(const std::vector<Component>& comps,
                                    const Eigen::VectorXd& values) {
    shape_ = WithCoefficients(comps, values);
    return UpdateShape();
  }
  // The normal equations of the β step against V's edges (J^T J and J^T r over `comps`).
  void EdgeShapeSystem(const Vertices& target, const std::vector<Component>& comps,
                       Eigen::MatrixXd* JtJ, Eigen::VectorXd* Jtr);
  // Takes the Newton step of these normal equations (with the prior) and sets the coefficients
  // there; `*delta` (may be null) receives the step, empty when it was not finite and not taken.
  absl::Status SolveShape(const std::vector<Component>& comps, const Eigen::MatrixXd& JtJ,
                          const Eigen::VectorXd& Jtr, Eigen::VectorXd* delta = nullptr);
  absl::Status VertexStep(const Matches& matches, Vertices* V);
  // One step of the registration V, as the fine stage takes it: V's fine correspondences with the
  // scan (into *matches) and VertexStep by them.
  absl::Status StepRegistration(double dead_zone_m, Vertices* V, Matches* matches);
  std::vector<Component> Components(int num_sym, bool with_asym) const;
  void Progress(const char* stage, int iteration, double mean_m) const;
  void PlaceOnto(const Vertices& target);
  // One coarse iteration (number k from 0): correspondences on the mesh, pose, shape.
  absl::Status CoarseIteration(int k, double dead_zone_m, double* mean_distance_m, double* moved_m);
  // The scan as placed by one alignment and the body state fitted to it: what a start trial keeps
  // between its rounds. Swapped in and out whole, so that a trial resumes exactly where it
  // stopped without placing the scan, indexing it or synthesising the body again.
  struct BodyState {
    Vertices scan;
    std::unique_ptr<PointIndex> scan_index;
    std::vector<internal::ScanPlane> scan_planes;
    uint64_t placement = 0;
    RawMatches raw_matches;
    ShapeParams shape;
    Pose pose, prior_pose;
    FaceMatrix S, Q, R;
    EdgeMatrix qe, edges;
    Vertices mesh;
    std::vector<Vertices> shape_displacements;
    std::vector<Component> shape_displacement_comps;
    int shape_displacements_age = 0;
    std::vector<Eigen::Matrix3d> shape_displacement_world;
    bool shape_displacements_exact = false;
  };
  // Calls fn(member, saved) for every body member of the fitter and its slot in *s (all of
  // BodyState but the scan and its index).
  template <typename Fn>
  void ForEachBodyMember(BodyState* s, Fn fn) {
    fn(shape_, s->shape);
    fn(pose_, s->pose);
    fn(prior_pose_, s->prior_pose);
    fn(S_, s->S);
    fn(Q_, s->Q);
    fn(R_, s->R);
    fn(qe_, s->qe);
    fn(edges_, s->edges);
    fn(mesh_, s->mesh);
    fn(shape_displacements_, s->shape_displacements);
    fn(shape_displacement_comps_, s->shape_displacement_comps);
    fn(shape_displacements_age_, s->shape_displacements_age);
    fn(shape_displacement_world_, s->shape_displacement_world);
    fn(shape_displacements_exact_, s->shape_displacements_exact);
  }
  // Copies the body members into *s; moves them back from *s (which is left empty).
  void SaveBody(BodyState* s) {
    ForEachBodyMember(s, [](const auto& member, auto& slot) { slot = member; });
  }
  void RestoreBody(BodyState* s) {
    ForEachBodyMember(s, [](auto& member, auto& slot) { member = std::move(slot); });
  }
  void SwapState(BodyState* s) {
    std::swap(scan_, s->scan);
    std::swap(scan_index_, s->scan_index);
    std::swap(scan_planes_, s->scan_planes);
    std::swap(placement_, s->placement);
    std::swap(raw_matches_, s->raw_matches);
    ForEachBodyMember(s, [](auto& member, auto& saved) { std::swap(member, saved); });
  }
  // True when `reference` names a pose of the model's library (not rest, not the given start).
  bool IsLibraryStart(int reference) const {
    return reference >= 0 && reference < static_cast<int>(library_.size());
  }
  // True when `a` and `b` start the same pose (rest for anything but a library start) turned
  // less than kSameStartRad apart: the same start, placed twice.
  bool SameStart(const internal::Alignment& a, const internal::Alignment& b) const {
    const int pa = IsLibraryStart(a.reference) ? a.reference : -1;
    const int pb = IsLibraryStart(b.reference) ? b.reference : -1;
    return pa == pb &&
           Eigen::AngleAxisd(a.rotation.transpose() * b.rotation).angle() < kSameStartRad;
  }
  // Places the scan in the model frame by `a` and resets the body to the mean shape, at rest or
  // (a.reference >= 0) in that library pose, placed where its posed reference was. Sets every
  // member of BodyState.
  absl::Status StartFrom(const Vertices& scan_metric, const internal::Alignment& a);
  // Truncated mean distance between mesh and scan (both directions unless partial).
  absl::StatusOr<double> Score();
  // The fraction of the first kUnexplainedSample scan points (scan_order_) farther than
  // kUnexplainedM from the mesh that are not isolated: scanned surface that the model leaves
  // uncovered.
  absl::StatusOr<double> UnexplainedSurface();
  // When the coarse stage leaves scanned surface unexplained (a limb of the scan that no part of
  // the model covers), moves the limbs where library limbs, swings or bent chains fit the scan
  // best and refits; the result is kept only when it scores clearly better, or better and covers
  // much of that surface. A second round runs after a first that was kept. Under the threshold
  // (kRescueUnexplained) a round is the transplant search alone, and it runs on `posed_scan`s (full
  // scans the rest-coverage test found posed) all the same. `iterations` counts the refits'
  // iterations.
  absl::Status RescueLimbs(double dead_zone_m, bool posed_scan, int* iterations);
  // Turns each arm's forearm about its axis and its hand (kWristStepDeg, kWristLevels) to where the
  // arm scores best; full scans only. Leaves the body as it was when neither arm moves. Counts the
  // candidate bodies synthesised in *candidates.
  void SearchWrists(int* candidates);
  // Swings every limb to its best-scoring direction (internal/fit_limb_search.h).
  // `chains`: the two-part chain search (LimbSearchInputs::chains).
  void SearchLimbs(bool chains = false);
  // The limb searches' inputs over the current body and scan, with the given part pivots (which
  // must outlive the result).
  internal::LimbSearchInputs LimbInputs(const Vertices& pivots) const;
  // Gives every limb chain the library pose's (or the rest pose's) joint rotations that score best
  // (internal::TransplantLimbs). Whether any limb moved.
  bool TransplantLimbs();
  // Left-multiplies every part's world rotation by its delta; the root stays where it is.
  void ApplyWorldDeltas(const std::vector<Eigen::Matrix3d>& world_delta);
  // For the current start (`*coarse_iterations` iterations into the schedule): fits the start
  // `alternative` for as many iterations (at least kFlipIterations, the current start is advanced
  // to match) and keeps whichever scores better (*alignment becomes `alternative` when it wins).
  // The alternative runs in rounds of two iterations, like the start trials, and stops after a
  // round that leaves it behind the current start at the same count by the trials' prune ratio.
  // `*scores` holds the current start's scores after each round of two it ran (the trial's); the
  // ones missing are measured as it advances, and the alternative's replace them when it wins.
  absl::Status CheckStart(const Vertices& scan_metric, double dead_zone_m,
                          const internal::Alignment& alternative, internal::Alignment* alignment,
                          int* coarse_iterations, int* align_iterations,
                          std::vector<double>* scores);
  // Joint pivots of the current mesh (the kinematic joints where a part has no pivot ring).
  Vertices CurrentPivots() const;
  // Model frame (metres) to the scan's frame and units, by the alignment the fit settled on.
  Vertices ToScan(const Vertices& v) const {
    return Vertices(((v.rowwise() - alignment_.translation.transpose()) * alignment_.rotation) /
                    metres_);
  }
  // Passes the current body to FitOptions::snapshot (diagnostics), if set.
  void Snapshot(const char* stage) const {
    if (!options_.snapshot) return;
    FitSnapshot s;
    s.stage = stage;
    s.mesh = ToScan(mesh_);
    options_.snapshot(s);
  }

  const BodyModel& model_;
  const FitOptions& options_;
  const BodyTemplate& body_;
  // Everything that depends on the model alone, shared with every other fit against it.
  const std::shared_ptr<const internal::FitModelCache> cache_;
  const internal::MeshTopology& topology_;
  const internal::PartLayout& layout_;
  const std::vector<Pose>& library_;  // the pose library
  const EdgeMatrix& template_edges_;
  double start_;
  Stopper stopper_;

  Pose prior_pose_;  // the start pose: the joint prior's reference

  // Scan in the model frame (metres), its index and fixed random sample orders.
  Vertices scan_;
  std::unique_ptr<PointIndex> scan_index_;
  // The floors and walls removed from the scan (FitOptions::remove_planes), in metres and the
  // scan's axes, and placed like scan_ (model frame).
  std::vector<internal::ScanPlane> metric_planes_, scan_planes_;
  // Which placement scan_ is (numbered by StartFrom from 1; swapped with the scan) and the last
  // correspondences found against it.
  uint64_t placement_ = 0;
  uint64_t placements_ = 0;
  RawMatches raw_matches_;
  // The scan's index in metres (scan_index_ shares its tree).
  PointIndex metric_index_;
  std::vector<int> scan_order_, vertex_order_;
  // Per scan row (the same rows in every placement of the scan): -1 not classified yet, 0 on a
  // surface, 1 isolated (see kIsolationNeighbours). Filled on demand, only for the rows that come
  // up as model-to-scan targets.
  std::vector<signed char> isolated_;
  double isolation_radius_m_ = -1;  // from the scan's median spacing, on first use
  // The alignment the fit goes on from once the start is chosen, and metres per scan unit.
  internal::Alignment alignment_;
  double metres_ = 1;

  // State.
  ShapeParams shape_;
  Pose pose_;
  FaceMatrix S_, Q_, R_;
  EdgeMatrix qe_, edges_;
  Vertices mesh_;
  // HeldShapeStep's held vertex displacements of the components shape_displacement_comps_
  // (empty when none) and the steps that have used them.
  std::vector<Vertices> shape_displacements_;
  std::vector<Component> shape_displacement_comps_;
  int shape_displacements_age_ = 0;
  // Shape components of the coarse β steps past the first few (see kFewComponents): the coarse
  // stage's first phase, and the start trials and checks before it, fit kCoarseShapeComponents;
  // its second phase and the limb rescue after it fit all FitOptions::shape_components.
  int coarse_components_ = kCoarseShapeComponents;
  // The parts' world rotations the held displacements were computed at.
  std::vector<Eigen::Matrix3d> shape_displacement_world_;
  // Whether the held displacements are those of the current pose (computed at it, or turned with
  // the body by MoveRigidly); UpdatePose() clears it.
  bool shape_displacements_exact_ = false;
  std::unique_ptr<internal::VertexSolver> vertex_solver_;
  // Robust loss scale of the point terms: annealed from large to the option's during the coarse
  // stage, so that far-off parts are pulled in before they are treated as outliers.
  double loss_scale_m_ = 0.02;
};

void Fitter::UpdateEdges() { internal::ShapeAndRotateEdges(R_, S_, qe_, &edges_); }

void Fitter::UpdatePose() {
  shape_displacements_exact_ = false;
  model_.FacePoseDeformations(pose_, &Q_, &R_);
  internal::PoseDeformEdges(Q_, template_edges_, &qe_);
  UpdateEdges();
}

void Fitter::UpdatePoseFaces(const std::vector<int>& faces) {
  shape_displacements_exact_ = false;
  model_.FacePoseDeformations(pose_, faces, &Q_, &R_);
  internal::PoseDeformEdges(Q_, template_edges_, faces, &qe_);
  internal::ShapeAndRotateEdges(R_, S_, qe_, faces, &edges_);
}

absl::Status Fitter::UpdateShape() {
  SYMSCAPE_ASSIGN_OR_RETURN(S_, model_.FaceShapes(shape_));
  UpdateEdges();
  return absl::OkStatus();
}

EdgeMatrix Fitter::ComponentEdges(const Component& c) const {
  const int nf = model_.num_faces();
  EdgeMatrix out(nf, 6);
  for (int f = 0; f < nf; ++f) {
    internal::ComponentFaceEdges(model_.data(), c, R_, qe_, f, out.row(f).data());
  }
  return out;
}

std::vector<Component> Fitter::Components(int num_sym, bool with_asym) const {
  std::vector<Component> comps;
  for (int s = 0; s < num_sym; ++s) comps.push_back({false, s});
  if (with_asym && options_.symmetry != SymmetryMode::kSymmetric) {
    for (int a = 0; a < model_.num_asym_components(); ++a) comps.push_back({true, a});
  }
  return comps;
}

void Fitter::Progress(const char* stage, int iteration, double mean_m) const {
  if (!options_.progress) return;
  FitProgress p;
  p.stage = stage;
  p.iteration = iteration;
  p.scan_to_model_mm = 1000.0 * mean_m;
  options_.progress(p);
}

absl::Status Fitter::Correspond(const Vertices& surface, int num_scan, int num_model, double gate,
                                double dead_zone_m, Matches* out) {
  out->scan_to_model.clear();
  out->model_to_scan.clear();
  RawMatches& raw = raw_matches_;
  const bool model_to_scan = !options_.partial && num_model > 0;
  if (placement_ == 0 || raw.placement != placement_ || raw.num_scan != num_scan ||
      raw.num_model != num_model || raw.surface.rows() != surface.rows() ||
      raw.surface != surface) {
    raw.placement = 0;  // until complete
    PointIndex index;
    SYMSCAPE_RETURN_IF_ERROR(index.Build(surface));
    Normals face_normals;
    topology_.Normals(surface, &face_normals, &raw.vertex_normals);
    raw.rows.assign(scan_order_.begin(),
                    scan_order_.begin() + std::min<int>(num_scan, scan_order_.size()));
    std::vector<int> nearest;
    std::vector<double> d2;
    index.Nearest(scan_, &raw.rows, options_.num_threads, &nearest, &d2);
    raw.nearest_surface.resize(raw.rows.size());
    for (size_t q = 0; q < raw.rows.size(); ++q) {
      const Eigen::Vector3d z = scan_.row(raw.rows[q]).transpose();
      raw.nearest_surface[q] = topology_.ClosestOnRing(surface, face_normals, nearest[q], z);
    }
    raw.verts.clear();
    raw.nearest.clear();
    raw.d2.clear();
    if (model_to_scan) {
      raw.verts.assign(vertex_order_.begin(),
                       vertex_order_.begin() + std::min<int>(num_model, vertex_order_.size()));
      scan_index_->Nearest(surface, &raw.verts, options_.num_threads, &raw.nearest, &raw.d2);
      // An isolated scan point is no evidence of a surface there. Beyond the scan's surface (the
      // legs of a body smaller than the mean hanging below the scan's feet, a limb off to the
      // side) such points are nearer than the surface, and matched to them the vertices stay
      // where they are, while the scan-to-model terms see nothing wrong (the scan's feet lie on
      // the model's shins). Started from its true pose, #125 of the posed bench (0.8x the mean
      // body's height, uniform outliers in its bounding box) kept its feet 10-16 cm below the
      // scan's: 31.7 mm M_abs, 6.5 mm without the outliers, 6.0 mm with them and this.
      AvoidIsolatedTargets(surface, raw.verts, &raw.nearest, &raw.d2);
      // A removed floor or wall hides the body where it meets it (the soles on a floor): the
      // scan has no points there, and the nearest ones (the feet's sides) are not its surface.
      for (size_t q = 0; q < raw.verts.size(); ++q) {
        const Eigen::Vector3d v = surface.row(raw.verts[q]).transpose();
        for (const internal::ScanPlane& plane : scan_planes_) {
          if (plane.Distance(v) < plane.band + kHiddenByPlaneM) raw.nearest[q] = -1;
        }
      }
    }
    raw.surface = surface;
    raw.num_scan = num_scan;
    raw.num_model = num_model;
    raw.placement = placement_;
  }

  double sum = 0;
  for (size_t q = 0; q < raw.rows.size(); ++q) {
    const SurfacePoint& sp = raw.nearest_surface[q];
    if (sp.face < 0 || sp.distance > gate) continue;
    sum += sp.distance;
    out->scan_to_model.push_back({raw.rows[q], sp});
  }
  out->mean_distance_m = out->scan_to_model.empty() ? gate : sum / out->scan_to_model.size();

  for (size_t q = 0; q < raw.verts.size(); ++q) {
    const double d = std::sqrt(raw.d2[q]);
    if (raw.nearest[q] < 0 || d > gate) continue;
    // A vertex's nearest scan point lies, on average, half a sample spacing away even on a
    // perfect fit, and on the inside of every convex bend: pulling the vertex all the way
    // shrinks the body. Pairs within the dead zone carry no information and are dropped; the
    // others pull only by the distance beyond it.
    if (dead_zone_m > 0 && d <= dead_zone_m) continue;
    const Eigen::Vector3d v = surface.row(raw.verts[q]).transpose();
    const Eigen::Vector3d z = scan_.row(raw.nearest[q]).transpose();
    const Eigen::Vector3d target =
        dead_zone_m > 0 ? Eigen::Vector3d(z + (v - z) * (dead_zone_m / d)) : z;
    out->model_to_scan.push_back({raw.verts[q], raw.nearest[q], d, target,
                                  raw.vertex_normals.row(raw.verts[q]).transpose()});
  }
  return absl::OkStatus();
}

void Fitter::ClassifyScanRows(std::vector<int> rows) {
  if (isolated_.size() != static_cast<size_t>(scan_.rows())) isolated_.assign(scan_.rows(), -1);
  std::vector<int> nn;
  std::vector<double> d2;
  const int k = kIsolationNeighbours + 1;  // the query point itself comes first
  if (isolation_radius_m_ < 0) {
    std::vector<int> sample(
        scan_order_.begin(),
        scan_order_.begin() + std::min<size_t>(kIsolationSample, scan_order_.size()));
    scan_index_->KNearest(scan_, &sample, k, options_.num_threads, &nn, &d2);
    std::vector<double> far(sample.size());
    for (size_t i = 0; i < sample.size(); ++i) far[i] = d2[k * i + k - 1];
    std::nth_element(far.begin(), far.begin() + far.size() / 2, far.end());
    // A scan of fewer points than the neighbour count has no isolated points to find.
    isolation_radius_m_ = far.empty() || !std::isfinite(far[far.size() / 2])
                              ? std::numeric_limits<double>::infinity()
                              : kIsolationFactor * std::sqrt(far[far.size() / 2]);
  }
  rows.erase(std::remove_if(rows.begin(), rows.end(),
                            [this](int r) { return r < 0 || isolated_[r] >= 0; }),
             rows.end());
  std::sort(rows.begin(), rows.end());
  rows.erase(std::unique(rows.begin(), rows.end()), rows.end());
  if (rows.empty()) return;
  scan_index_->KNearest(scan_, &rows, k, options_.num_threads, &nn, &d2);
  const double r2 = isolation_radius_m_ * isolation_radius_m_;
  for (size_t i = 0; i < rows.size(); ++i) isolated_[rows[i]] = d2[k * i + k - 1] > r2 ? 1 : 0;
}

void Fitter::AvoidIsolatedTargets(const Vertices& queries, const std::vector<int>& which,
                                  std::vector<int>* nearest, std::vector<double>* d2) {
  ClassifyScanRows(*nearest);
  std::vector<int> redo, redo_rows;
  for (size_t q = 0; q < nearest->size(); ++q) {
    if ((*nearest)[q] >= 0 && isolated_[(*nearest)[q]] == 1) {
      redo.push_back(static_cast<int>(q));
      redo_rows.push_back(which[q]);
    }
  }
  if (redo.empty()) return;
  std::vector<int> nn;
  std::vector<double> nd2;
  scan_index_->KNearest(queries, &redo_rows, kTargetCandidates, options_.num_threads, &nn, &nd2);
  ClassifyScanRows(nn);
  for (size_t i = 0; i < redo.size(); ++i) {
    int& target = (*nearest)[redo[i]];
    target = -1;
    for (int j = 0; j < kTargetCandidates; ++j) {
      const int c = nn[kTargetCandidates * i + j];
      if (c >= 0 && isolated_[c] == 0) {
        target = c;
        (*d2)[redo[i]] = nd2[kTargetCandidates * i + j];
        break;
      }
    }
  }
}

// θ with β fixed. With points: every part moves by its own world rotation and translation, tied
// at the joints (or, when `rigid`, the whole body moves with the root). With `target` (V): the
// stitching energy against V's edges (Eq. 11, the paper's θ step). The fine stage gives both.
absl::Status Fitter::PoseStep(const Matches* matches, const Vertices* target, bool rigid,
                              int* ceres_iterations) {
  const PartTree& tree = body_.parts;
  const int nb = tree.size();
  const std::vector<Eigen::Matrix3d> world = WorldRotations(tree, pose_);
  const Vertices pivots = CurrentPivots();

  std::vector<Eigen::Vector3d> omega(nb), trans(nb, Eigen::Vector3d::Zero());
  for (int b = 0; b < nb; ++b) omega[b] = MatrixToAxisAngle(world[b]);

  ceres::Problem problem;
  const bool use_points = matches != nullptr;
  const int active_parts = rigid ? 1 : nb;
  for (int b = 0; b < active_parts; ++b) {
    problem.AddParameterBlock(omega[b].data(), 3);
    if (use_points) problem.AddParameterBlock(trans[b].data(), 3);
  }
  const auto part_of = [rigid](int b) { return rigid ? 0 : b; };

  if (use_points) {
    // The matches carry the normals of the mesh they were made on, this one.
    // Each term has the Cauchy loss of scale f · loss_scale_m_ on its residual; the terms of a
    // part are one residual block (internal::PartPointsCost).
    std::vector<std::vector<internal::PartPointsCost::Term>> terms(active_parts);
    const auto add_point = [&](int part, const Eigen::Vector3d& x, const Eigen::Vector3d& n,
                               const Eigen::Vector3d& z, double f) {
      const Eigen::Matrix3d Rt = world[part].transpose();
      const Eigen::Vector3d c = pivots.row(part).transpose();
      internal::PartPointsCost::Term t;
      t.offset = Rt * (x - c);
      t.normal = Rt * n;
      t.pivot_minus_target = c - z;
      t.plane_weight = f * kPlaneWeight;
      t.point_weight = f * kPointWeight;
      t.loss_scale = f * loss_scale_m_;
      terms[part].push_back(t);
    };
    if (!matches->scan_to_model.empty()) {
      const double f = std::sqrt(kEffectivePoints / matches->scan_to_model.size()) / kPointSigmaM;
      for (const ScanMatch& m : matches->scan_to_model) {
        add_point(part_of(body_.face_part[m.surface.face]), m.surface.point, m.surface.normal,
                  scan_.row(m.scan).transpose(), f);
      }
    }
    if (!matches->model_to_scan.empty()) {
      const double f = std::sqrt(kEffectivePoints / matches->model_to_scan.size()) / kPointSigmaM;
      for (const ModelMatch& m : matches->model_to_scan) {
        add_point(part_of(layout_.vertex_part[m.vertex]), mesh_.row(m.vertex).transpose(), m.normal,
                  m.target, f);
      }
    }
    for (int b = 0; b < active_parts; ++b) {
      if (terms[b].empty()) continue;
      // Ceres sees a part's normal equations (7 residuals), not its 4 per term: the same steps.
      problem.AddResidualBlock(new internal::NormalEquationsCost<internal::PartPointsCost>(
                                   std::make_unique<internal::PartPointsCost>(std::move(terms[b]))),
                               nullptr, omega[b].data(), trans[b].data());
    }
    const double wj = std::sqrt(kJointWeight * kEffectivePoints) / kPointSigmaM;
    for (int b = 1; b < active_parts; ++b) {
      const int a = tree.parent[b];
      const Eigen::Vector3d pa = pivots.row(a).transpose(), pb = pivots.row(b).transpose();
      problem.AddResidualBlock(
          internal::JointConnectionCost::Create(world[a].transpose() * (pb - pa), pa, pb, wj),
          nullptr, omega[a].data(), trans[a].data(), trans[b].data());
    }
  }
  for (int b = 1; b < active_parts; ++b) {
    const int a = tree.parent[b];
    // Towards the pose the fit started from (the rest pose, or the library pose it was started
    // in): a library start is the better guess for the parts the scan does not pin down.
    problem.AddResidualBlock(internal::JointRotationPriorCost::Create(
                                 AxisAngleToMatrix(prior_pose_.rotations[b]), kJointPriorWeight),
                             nullptr, omega[a].data(), omega[b].data());
  }
  if (target != nullptr) {
    // Eq. (11) with β and V fixed: the stitching energy against V's edges.
    internal::EdgeEnergyCost::Accumulator acc(nb);
    const ModelData& d = model_.data();
    const int nf = model_.num_faces();
    const double c = kEffectiveEdges / (2.0 * nf) / (kEdgeSigmaM * kEdgeSigmaM);
    int parts[kMaxBlendParts];
    double weights[kMaxBlendParts];
    for (int f = 0; f < nf; ++f) {
      int n = 0;
      for (int j = 0; j < kMaxBlendParts; ++j) {
        if (d.blend_parts(f, j) < 0 || d.blend_weights(f, j) <= 0) continue;
        parts[n] = d.blend_parts(f, j);
        weights[n] = d.blend_weights(f, j);
        ++n;
      }
      const Eigen::Vector3d v1 = target->row(body_.faces(f, 0)).transpose();
      for (int k = 0; k < 2; ++k) {
        const Eigen::Vector3d dk = target->row(body_.faces(f, 1 + k)).transpose() - v1;
        const Eigen::Vector3d u = (Eigen::Map<const RowMatrix3d>(S_.row(f).data()) *
                                   qe_.block<1, 3>(f, 3 * k).transpose());
        acc.Add(parts, weights, n, u, dk, c);
      }
    }
    double constant = 0;
    ceres::CostFunction* cost = internal::EdgeEnergyCost::Create(acc, &constant);
    if (cost->num_residuals() > 0) {
      std::vector<double*> blocks;
      for (int b = 0; b < nb; ++b) blocks.push_back(omega[b].data());
      problem.AddResidualBlock(cost, nullptr, blocks);
    } else {
      delete cost;
    }
  }

  ceres::Solver::Options so;
  so.max_num_iterations = kCeresIterations;
  so.num_threads = options_.num_threads;
  so.logging_type = ceres::SILENT;
  so.minimizer_progress_to_stdout = false;
  so.function_tolerance = 1e-5;
  if (ceres::IsSparseLinearAlgebraLibraryTypeAvailable(ceres::SUITE_SPARSE)) {
    so.linear_solver_type = ceres::SPARSE_NORMAL_CHOLESKY;
    so.sparse_linear_algebra_library_type = ceres::SUITE_SPARSE;
  } else if (ceres::IsSparseLinearAlgebraLibraryTypeAvailable(ceres::EIGEN_SPARSE)) {
    so.linear_solver_type = ceres::SPARSE_NORMAL_CHOLESKY;
    so.sparse_linear_algebra_library_type = ceres::EIGEN_SPARSE;
  } else {
    so.linear_solver_type = ceres::DENSE_QR;
  }
  StopCallback callback(&stopper_);
  so.callbacks.push_back(&callback);
  ceres::Solver::Summary summary;
  ceres::Solve(so, &problem, &summary);
  if (ceres_iterations != nullptr) *ceres_iterations += static_cast<int>(summary.iterations.size());
  if (!summary.IsSolutionUsable()) return absl::OkStatus();  // keep the old pose

  std::vector<Eigen::Matrix3d> world_new(nb);
  for (int b = 0; b < nb; ++b) world_new[b] = AxisAngleToMatrix(omega[b]);
  if (rigid) {
    const Eigen::Matrix3d delta = world_new[0] * world[0].transpose();
    for (int b = 1; b < nb; ++b) world_new[b] = delta * world[b];
  }
  Pose next = pose_;
  // A rigid step turns the root alone: the joints keep their rotations.
  for (int b = 0; b < (rigid ? 1 : nb); ++b) {
    const int a = tree.parent[b];
    next.rotations[b] = MatrixToAxisAngle(
        a < 0 ? world_new[b] : Eigen::Matrix3d(world_new[a].transpose() * world_new[b]));
  }
  if (!next.rotations[0].allFinite()) return absl::OkStatus();
  if (use_points) {
    // Where the root part's centroid goes under the root's new rigid motion.
    const Eigen::Vector3d c0 = model_.RootCentroid(pose_);
    const Eigen::Vector3d p0 = pivots.row(0).transpose();
    const Eigen::Vector3d target_centroid =
        world_new[0] * (world[0].transpose() * (c0 - p0)) + p0 + trans[0];
    next.translation.setZero();
    next.translation = target_centroid - model_.RootCentroid(next);
  }
  for (const auto& r : next.rotations) {
    if (!r.allFinite()) return absl::OkStatus();
  }
  if (rigid) {
    MoveRigidly(next);
    return absl::OkStatus();
  }
  pose_ = next;
  UpdatePose();
  return absl::OkStatus();
}

// Every part's world rotation is the root's times its chain of joints, so a new root rotation
// turns every part by the same G: R_f (a blend of the parts' world rotations, linear in them)
// becomes G R_f, Q_f (a function of the joints' rotations, never the root's) stays, the edges
// R_f S_f Q_f ē turn by G, and so does their stitch (the normal equations act on each coordinate
// alike; vertex 0 stays at the origin). Placed, the mesh turns by G about the root centroid, which
// goes where the new pose puts it. The held β displacements (stitched edges, placed at the origin)
// turn by G too. The same body as UpdatePose() and a synthesis would give, up to rounding.
void Fitter::MoveRigidly(const Pose& next) {
  const Eigen::Matrix3d G =
      AxisAngleToMatrix(next.rotations[0]) * AxisAngleToMatrix(pose_.rotations[0]).transpose();
  const Eigen::RowVector3d from = model_.RootCentroid(pose_).transpose();
  const Eigen::RowVector3d to = model_.RootCentroid(next).transpose();
  pose_ = next;
  const Eigen::Matrix3d Gt = G.transpose();
  for (int f = 0; f < static_cast<int>(R_.rows()); ++f) {
    Eigen::Map<RowMatrix3d> r(R_.row(f).data());
    r = (G * r).eval();
    for (int k = 0; k < 2; ++k) {
      Eigen::Map<Eigen::RowVector3d> e(edges_.row(f).data() + 3 * k);
      e = (e * Gt).eval();
    }
  }
  mesh_ = ((mesh_.rowwise() - from) * Gt).rowwise() + to;
  for (Vertices& d : shape_displacements_) d = d * Gt;
  for (Eigen::Matrix3d& w : shape_displacement_world_) w = G * w;
}

Fitter::ShapeNewton Fitter::NewtonShape(const std::vector<Component>& comps,
                                        const Eigen::MatrixXd& JtJ,
                                        const Eigen::VectorXd& Jtr) const {
  const int n = static_cast<int>(comps.size());
  const ModelData& d = model_.data();
  ShapeNewton out;
  Eigen::MatrixXd A = JtJ;
  out.b = -Jtr;
  out.current.resize(n);
  out.precision.resize(n);
  for (int i = 0; i < n; ++i) {
    const Component& c = comps[i];
    const Eigen::VectorXd& coeffs = c.asym ? shape_.asym_coefficients : shape_.coefficients;
    out.current[i] = c.index < coeffs.size() ? coeffs[c.index] : 0.0;
    const double variance = std::max(
        1e-20,
        static_cast<double>(c.asym ? d.asym_variances[c.index] : d.shape_variances[c.index]));
    double precision = options_.shape_prior_weight / variance;
    if (c.asym) {
      precision *= options_.symmetry == SymmetryMode::kFree ? kFreeAsymPrior : kLearnedAsymPrior;
    }
    out.precision[i] = precision;
    A(i, i) += precision;
    out.b[i] -= precision * out.current[i];
  }
  // A tiny ridge keeps the system definite when the prior is off and a component is unseen.
  out.ridge = 1e-9 * std::max(1.0, A.diagonal().maxCoeff());
  A.diagonal().array() += out.ridge;
  out.delta = A.ldlt().solve(out.b);
  return out;
}

ShapeParams Fitter::WithCoefficients(const std::vector<Component>& comps,
                                     const Eigen::VectorXd& values) const {
  ShapeParams out = shape_;
  for (size_t i = 0; i < comps.size(); ++i) {
    const Component& c = comps[i];
    Eigen::VectorXd& coeffs = c.asym ? out.asym_coefficients : out.coefficients;
    if (coeffs.size() <= c.index) {
      const int old = static_cast<int>(coeffs.size());
      coeffs.conservativeResize(c.index + 1);
      coeffs.segment(old, c.index + 1 - old).setZero();
    }
    coeffs[c.index] = values[static_cast<Eigen::Index>(i)];
  }
  return out;
}

absl::Status Fitter::SolveShape(const std::vector<Component>& comps, const Eigen::MatrixXd& JtJ,
                                const Eigen::VectorXd& Jtr, Eigen::VectorXd* delta) {
  const ShapeNewton step = NewtonShape(comps, JtJ, Jtr);
  if (delta != nullptr) delta->resize(0);
  if (!step.delta.allFinite()) return absl::OkStatus();
  SYMSCAPE_RETURN_IF_ERROR(SetShapeCoefficients(comps, step.current + step.delta));
  if (delta != nullptr) *delta = step.delta;
  return absl::OkStatus();
}

template <typename Fn>
void Fitter::ForEachShapeTerm(const Matches& matches, const Normals& face_normals,
                              const Normals& vertex_normals, Fn fn) const {
  const double scale = loss_scale_m_;
  if (!matches.scan_to_model.empty()) {
    const double f = std::sqrt(kEffectivePoints / matches.scan_to_model.size()) / kPointSigmaM;
    for (const ScanMatch& m : matches.scan_to_model) {
      const int fc = m.surface.face;
      const double bary[3] = {m.surface.bary[0], m.surface.bary[1], m.surface.bary[2]};
      const int v[3] = {body_.faces(fc, 0), body_.faces(fc, 1), body_.faces(fc, 2)};
      const Eigen::Vector3d p = AtTerm(mesh_, v, bary, 3);
      const Eigen::Vector3d z = scan_.row(m.scan).transpose();
      const double w = std::sqrt(Cauchy((p - z).norm(), scale)) * f;
      fn(p, Eigen::Vector3d(face_normals.row(fc).transpose()), z, w, v, bary, 3);
    }
  }
  if (!matches.model_to_scan.empty()) {
    const double f = std::sqrt(kEffectivePoints / matches.model_to_scan.size()) / kPointSigmaM;
    for (const ModelMatch& m : matches.model_to_scan) {
      const double bary[1] = {1.0};
      const int v[1] = {m.vertex};
      const Eigen::Vector3d p = mesh_.row(m.vertex).transpose();
      const double w = std::sqrt(Cauchy((p - m.target).norm(), scale)) * f;
      fn(p, Eigen::Vector3d(vertex_normals.row(m.vertex).transpose()), m.target, w, v, bary, 1);
    }
  }
}

std::vector<Vertices> Fitter::ShapeDisplacements(const std::vector<Component>& comps) const {
  return internal::ComponentDisplacements(model_, *cache_, R_, qe_, comps);
}

void Fitter::PointShapeSystemFrom(const Matches& matches, const Normals& face_normals,
                                  const Normals& vertex_normals, const std::vector<Vertices>& basis,
                                  int n, Eigen::MatrixXd* JtJ, Eigen::VectorXd* Jtr) const {
  const int rows =
      4 * static_cast<int>(matches.scan_to_model.size() + matches.model_to_scan.size());
  Eigen::MatrixXd J(rows, n);
  Eigen::VectorXd r(rows);
  int row = 0;
  ForEachShapeTerm(
      matches, face_normals, vertex_normals,
      [&](const Eigen::Vector3d& p, const Eigen::Vector3d& normal, const Eigen::Vector3d& z,
          double w, const int* v, const double* bary, int count) {
        const Eigen::Vector3d e = p - z;
        for (int i = 0; i < n; ++i) {
          const Eigen::Vector3d g = AtTerm(basis[i], v, bary, count);
          J(row, i) = w * kPlaneWeight * normal.dot(g);
          for (int k = 0; k < 3; ++k) J(row + 1 + k, i) = w * kPointWeight * g[k];
        }
        r[row] = w * kPlaneWeight * normal.dot(e);
        for (int k = 0; k < 3; ++k) r[row + 1 + k] = w * kPointWeight * e[k];
        row += 4;
      });
  *JtJ = J.transpose() * J;
  if (Jtr != nullptr) *Jtr = J.transpose() * r;
}

void Fitter::PointShapeGradient(const Matches& matches, const Normals& face_normals,
                                const Normals& vertex_normals, const std::vector<Component>& comps,
                                Eigen::VectorXd* Jtr) const {
  // Σ_rows J r = Σ_terms g · F with g the term's displacement per coefficient and F its force
  // (internal::PointTermForce), spread on its vertices; the stitching's transpose carries the
  // forces to the edges, and the components' edges carry those to the coefficients
  // (internal::ComponentForceDots).
  Vertices forces = Vertices::Zero(model_.num_vertices(), 3);
  ForEachShapeTerm(
      matches, face_normals, vertex_normals,
      [&](const Eigen::Vector3d& p, const Eigen::Vector3d& normal, const Eigen::Vector3d& z,
          double w, const int* v, const double* bary, int count) {
        const Eigen::Vector3d force =
            internal::PointTermForce(normal, p - z, w, kPlaneWeight, kPointWeight);
        for (int j = 0; j < count; ++j) forces.row(v[j]) += bary[j] * force.transpose();
      });
  *Jtr = internal::ComponentForceDots(model_, *cache_, R_, qe_, comps, forces);
}

absl::StatusOr<Fitter::ShapeMove> Fitter::PointShapeQuadratic(const Matches& matches,
                                                              const Normals& face_normals,
                                                              const Normals& vertex_normals,
                                                              const std::vector<Component>& comps,
                                                              const Eigen::VectorXd& moved) const {
  ShapeMove out;
  SYMSCAPE_ASSIGN_OR_RETURN(out.S, model_.FaceShapes(WithCoefficients(comps, moved)));
  internal::ShapeAndRotateEdges(R_, out.S, qe_, &out.edges);
  out.displacement = Stitched(out.edges, model_.RootCentroid(pose_)) - mesh_;
  const Vertices& d = out.displacement;
  ForEachShapeTerm(
      matches, face_normals, vertex_normals,
      [&](const Eigen::Vector3d&, const Eigen::Vector3d& normal, const Eigen::Vector3d&, double w,
          const int* v, const double* bary, int count) {
        out.along += internal::PointTermCurvature(normal, AtTerm(d, v, bary, count), w,
                                                  kPlaneWeight, kPointWeight);
      });
  return out;
}

absl::Status Fitter::HeldShapeStep(const Matches& matches, const std::vector<Component>& comps) {
  const int n = static_cast<int>(comps.size());
  if (n == 0) return absl::OkStatus();
  Eigen::MatrixXd JtJ;
  Eigen::VectorXd Jtr;
  Normals face_normals, vertex_normals;
  topology_.Normals(mesh_, &face_normals, &vertex_normals);
  const std::vector<Eigen::Matrix3d> world = WorldRotations(body_.parts, pose_);
  if (shape_displacement_comps_ != comps || shape_displacements_.size() != comps.size() ||
      (shape_displacements_age_ >= options_.shape_displacement_steps &&
       (options_.shape_displacement_steps == 1 ||
        LargestTurnRad(world, shape_displacement_world_) > kHeldBasisTurnRad))) {
    // Components added to held displacements of the current pose (the coarse stage's first
    // iterations use the first few): only the new ones are stitched.
    const size_t held = shape_displacements_.size();
    const bool extend = shape_displacements_exact_ && held > 0 && held < comps.size() &&
                        shape_displacement_comps_.size() == held &&
                        std::equal(shape_displacement_comps_.begin(),
                                   shape_displacement_comps_.end(), comps.begin());
    if (extend) {
      std::vector<Vertices> added =
          ShapeDisplacements(std::vector<Component>(comps.begin() + held, comps.end()));
      for (Vertices& d : added) shape_displacements_.push_back(std::move(d));
    } else {
      shape_displacements_ = ShapeDisplacements(comps);
    }
    shape_displacement_comps_ = comps;
    shape_displacements_age_ = 0;
    shape_displacement_world_ = world;
    shape_displacements_exact_ = true;
  }
  ++shape_displacements_age_;
  if (shape_displacements_exact_) {
    // The displacements are the current pose's: J is exact, the objective at fixed weights is
    // the quadratic it gives, and its Newton step is the whole step. The body there is the mesh
    // moved by the displacements (affine in β), with no synthesis.
    PointShapeSystemFrom(matches, face_normals, vertex_normals, shape_displacements_, n, &JtJ,
                         &Jtr);
    Eigen::VectorXd delta;
    SYMSCAPE_RETURN_IF_ERROR(SolveShape(comps, JtJ, Jtr, &delta));
    for (Eigen::Index i = 0; i < delta.size(); ++i) mesh_ += delta[i] * shape_displacements_[i];
    return absl::OkStatus();
  }
  PointShapeSystemFrom(matches, face_normals, vertex_normals, shape_displacements_, n, &JtJ,
                       nullptr);
  PointShapeGradient(matches, face_normals, vertex_normals, comps, &Jtr);
  const ShapeNewton step = NewtonShape(comps, JtJ, Jtr);
  if (!step.delta.allFinite()) return absl::OkStatus();
  // The β objective along δ is the quadratic ‖r + α J δ‖² + Σ_i p_i (β_i + α δ_i)² (T is linear
  // in β): its minimum is at α = δ·b / (‖J δ‖² + Σ_i p_i δ_i²), b = −J^T r − p β. The exact
  // step's ridge counts too: with the prior off, a direction the matches do not see would
  // otherwise have no curvature.
  SYMSCAPE_ASSIGN_OR_RETURN(
      const ShapeMove move,
      PointShapeQuadratic(matches, face_normals, vertex_normals, comps, step.current + step.delta));
  const double curvature = move.along + step.delta.cwiseAbs2().dot(step.precision) +
                           step.ridge * step.delta.squaredNorm();
  const double slope = step.delta.dot(step.b);
  if (!(curvature > 0) || !(slope > 0)) return absl::OkStatus();
  const double alpha = slope / curvature;
  if (!std::isfinite(alpha)) return absl::OkStatus();
  // S, the edges and the placed mesh are affine in β at a fixed pose (the placement depends on
  // the pose alone): the body at α δ is α of the way to the body at δ, with no synthesis more.
  shape_ = WithCoefficients(comps, step.current + alpha * step.delta);
  S_ += alpha * (move.S - S_);
  edges_ += alpha * (move.edges - edges_);
  mesh_ += alpha * move.displacement;
  return absl::OkStatus();
}

absl::Status Fitter::ShapeStepEdges(const Vertices& target, const std::vector<Component>& comps) {
  if (comps.empty()) return absl::OkStatus();
  Eigen::MatrixXd JtJ;
  Eigen::VectorXd Jtr;
  EdgeShapeSystem(target, comps, &JtJ, &Jtr);
  return SolveShape(comps, JtJ, Jtr);
}

void Fitter::EdgeShapeSystem(const Vertices& target, const std::vector<Component>& comps,
                             Eigen::MatrixXd* JtJ, Eigen::VectorXd* Jtr) {
  const int n = static_cast<int>(comps.size());
  const int nf = model_.num_faces();
  const double w = std::sqrt(kEffectiveEdges / (2.0 * nf)) / kEdgeSigmaM;
  Eigen::MatrixXd J(6 * nf, n);
  for (int i = 0; i < n; ++i) {
    const EdgeMatrix e = ComponentEdges(comps[i]);
    J.col(i) = w * Eigen::Map<const Eigen::VectorXd>(e.data(), 6 * nf);
  }
  EdgeMatrix residual(nf, 6);
  for (int f = 0; f < nf; ++f) {
    const Eigen::RowVector3d v1 = target.row(body_.faces(f, 0));
    residual.block<1, 3>(f, 0) = edges_.block<1, 3>(f, 0) - (target.row(body_.faces(f, 1)) - v1);
    residual.block<1, 3>(f, 3) = edges_.block<1, 3>(f, 3) - (target.row(body_.faces(f, 2)) - v1);
  }
  const Eigen::VectorXd r = w * Eigen::Map<const Eigen::VectorXd>(residual.data(), 6 * nf);
  *JtJ = J.transpose() * J;
  *Jtr = J.transpose() * r;
}

absl::Status Fitter::VertexStep(const Matches& matches, Vertices* V) {
  std::vector<internal::PointConstraint> constraints;
  const double scale = loss_scale_m_;
  const size_t total = matches.scan_to_model.size() + matches.model_to_scan.size();
  if (total == 0) return absl::OkStatus();
  const double w = kVertexDataWeight * model_.num_vertices() / static_cast<double>(total);
  for (const ScanMatch& m : matches.scan_to_model) {
    internal::PointConstraint c;
    c.face = m.surface.face;
    c.bary = m.surface.bary;
    c.target = scan_.row(m.scan).transpose();
    c.weight = w * Cauchy(m.surface.distance, scale);
    constraints.push_back(c);
  }
  for (const ModelMatch& m : matches.model_to_scan) {
    internal::PointConstraint c;
    c.vertex = m.vertex;
    c.target = m.target;
    c.weight = w * Cauchy(m.distance, scale);
    constraints.push_back(c);
  }
  if (vertex_solver_ == nullptr) {
    vertex_solver_ = std::make_unique<internal::VertexSolver>(body_.faces, model_.num_vertices());
  }
  Vertices next;
  SYMSCAPE_RETURN_IF_ERROR(vertex_solver_->Solve(edges_, constraints, *V, 1e-6, &next));
  *V = std::move(next);
  return absl::OkStatus();
}

absl::Status Fitter::StepRegistration(double dead_zone_m, Vertices* V, Matches* matches) {
  SYMSCAPE_RETURN_IF_ERROR(Correspond(*V, kFineScanPoints, kFineModelPoints,
                                      5 * options_.robust_loss_scale_m, dead_zone_m, matches));
  return VertexStep(*matches, V);
}

Vertices Fitter::CurrentPivots() const {
  const int nb = body_.parts.size();
  const std::vector<Eigen::Isometry3d> part_motion =
      PartTransforms(body_.parts, body_.joints, pose_);
  Vertices fallback(nb, 3);
  for (int b = 0; b < nb; ++b) {
    fallback.row(b) = (part_motion[b] * body_.joints.row(b).transpose()).transpose();
  }
  return internal::PartPivots(layout_, mesh_, fallback);
}

internal::LimbSearchInputs Fitter::LimbInputs(const Vertices& pivots) const {
  internal::LimbSearchInputs in;
  in.tree = &body_.parts;
  in.vertex_part = &layout_.vertex_part;
  in.mesh = &mesh_;
  in.pivots = &pivots;
  in.scan = &scan_;
  in.scan_order = &scan_order_;
  in.partial = options_.partial;
  return in;
}

void Fitter::SearchLimbs(bool chains) {
  const Vertices pivots = CurrentPivots();
  internal::LimbSearchInputs in = LimbInputs(pivots);
  in.chains = chains;
  const internal::LimbSearchResult found = internal::SearchLimbs(in);
  if (found.parts_moved == 0) return;
  ApplyWorldDeltas(found.world_delta);
}

bool Fitter::TransplantLimbs() {
  const PartTree& tree = body_.parts;
  const int nb = tree.size();
  const Vertices pivots = CurrentPivots();
  const internal::LimbSearchInputs in = LimbInputs(pivots);
  const std::vector<Eigen::Matrix3d> world = WorldRotations(tree, pose_);
  // The library's limbs and the rest pose's.
  std::vector<std::vector<Eigen::Matrix3d>> locals;
  locals.reserve(library_.size() + 1);
  const Pose rest = Pose::Rest(nb);
  for (size_t k = 0; k <= library_.size(); ++k) {
    const Pose& p = k < library_.size() ? library_[k] : rest;
    std::vector<Eigen::Matrix3d> local(nb);
    for (int b = 0; b < nb; ++b) local[b] = AxisAngleToMatrix(p.rotations[b]);
    locals.push_back(std::move(local));
  }
  internal::LimbTransplantInputs t;
  t.search = &in;
  t.world = &world;
  t.locals = &locals;
  t.should_stop = [this] { return stopper_.Check(); };
  const internal::LimbSearchResult found = internal::TransplantLimbs(t);
  if (found.parts_moved == 0) return false;
  ApplyWorldDeltas(found.world_delta);
  return true;
}

void Fitter::ApplyWorldDeltas(const std::vector<Eigen::Matrix3d>& world_delta) {
  const PartTree& tree = body_.parts;
  const int nb = tree.size();
  std::vector<Eigen::Matrix3d> world = WorldRotations(tree, pose_);
  for (int b = 0; b < nb; ++b) world[b] = world_delta[b] * world[b];
  Pose next = pose_;
  for (int b = 0; b < nb; ++b) {
    const int a = tree.parent[b];
    next.rotations[b] =
        MatrixToAxisAngle(a < 0 ? world[b] : Eigen::Matrix3d(world[a].transpose() * world[b]));
    if (!next.rotations[b].allFinite()) return;
  }
  // The root does not move, so neither does the placement (the root centroid).
  pose_ = next;
  UpdatePose();
  Synthesize();
  shape_displacements_.clear();  // the limbs jumped: HeldShapeStep's are another body's
}

void Fitter::SearchWrists(int* candidates) {
  *candidates = 0;
  const PartTree& tree = body_.parts;
  // An arm: a limb chain of three parts (upper arm, forearm, hand) that does not hang off the root
  // (the legs hang off the pelvis). Its forearm and hand are turned and scored. (Scoring the upper
  // arm as well changed the wider posed set by +0.16 mm on average: #46 15.6 -> 13.2 mm, #91 10.0
  // -> 17.7.)
  struct Arm {
    int forearm = -1, hand = -1;
    std::vector<int> vertices, scored_vertices, scan_rows;
    Eigen::Vector3d forearm_axis;  // rest, unit: the forearm's joint to the hand's
    double best = std::numeric_limits<double>::infinity();
  };
  std::vector<Arm> arms;
  std::vector<int> arm_of(mesh_.rows(), -1);
  for (const int top : internal::LimbChainTops(tree)) {
    if (tree.parent[tree.parent[top]] < 0) continue;  // hangs off the root: a leg
    Arm arm;
    arm.forearm = tree.Children(top)[0];
    arm.hand = tree.Children(arm.forearm)[0];
    const Eigen::Vector3d axis =
        (body_.joints.row(arm.hand) - body_.joints.row(arm.forearm)).transpose();
    if (axis.norm() == 0) continue;
    arm.forearm_axis = axis.normalized();
    for (int v = 0; v < static_cast<int>(mesh_.rows()); ++v) {
      const int part = layout_.vertex_part[v];
      if (part == arm.forearm || part == arm.hand) {
        arm.vertices.push_back(v);
        arm_of[v] = static_cast<int>(arms.size());
      }
    }
    for (size_t k = 0; k < arm.vertices.size(); k += kWristVertexStride) {
      arm.scored_vertices.push_back(arm.vertices[k]);
    }
    if (arm.vertices.empty()) continue;
    arms.push_back(std::move(arm));
  }
  if (arms.empty()) return;
  {
    PointIndex mesh_index;
    if (!mesh_index.Build(mesh_).ok()) return;
    const std::vector<int> rows(
        scan_order_.begin(),
        scan_order_.begin() + std::min<size_t>(kWristScanSample, scan_order_.size()));
    std::vector<int> nearest;
    std::vector<double> d2;
    mesh_index.Nearest(scan_, &rows, options_.num_threads, &nearest, &d2);
    for (size_t q = 0; q < rows.size(); ++q) {
      if (nearest[q] >= 0 && d2[q] < kWristRegionM * kWristRegionM && arm_of[nearest[q]] >= 0) {
        arms[arm_of[nearest[q]]].scan_rows.push_back(rows[q]);
      }
    }
  }
  // Truncated mean distance of the arm's vertices to the scan plus that of its scan points to the
  // arm's vertices, on the current mesh.
  const auto score = [this](const Arm& arm) {
    std::vector<int> nearest;
    std::vector<double> d2;
    scan_index_->Nearest(mesh_, &arm.scored_vertices, options_.num_threads, &nearest, &d2);
    double to_scan = 0;
    for (double e : d2) to_scan += std::min(std::sqrt(e), kWristTruncationM);
    to_scan /= std::max<size_t>(1, d2.size());
    double to_arm = 0;
    if (!arm.scan_rows.empty()) {
      Vertices points(arm.vertices.size(), 3);
      for (size_t k = 0; k < arm.vertices.size(); ++k) points.row(k) = mesh_.row(arm.vertices[k]);
      PointIndex index;
      if (!index.Build(points).ok()) return std::numeric_limits<double>::infinity();
      index.Nearest(scan_, &arm.scan_rows, options_.num_threads, &nearest, &d2);
      for (double e : d2) to_arm += std::min(std::sqrt(e), kWristTruncationM);
      to_arm /= arm.scan_rows.size();
    }
    return to_scan + to_arm;
  };
  // A candidate turns the forearms and hands (and whatever hangs below them): only the faces that
  // depend on those parts' rotations are deformed again for it.
  std::vector<int> turned;
  for (const Arm& arm : arms) {
    std::vector<int> below = {arm.forearm};
    for (size_t k = 0; k < below.size(); ++k) {
      for (const int c : tree.Children(below[k])) below.push_back(c);
    }
    turned.insert(turned.end(), below.begin(), below.end());
  }
  const std::vector<int> faces = model_.FacesDependingOn(turned);
  // What a candidate changes, to put back when no arm moves.
  const Pose pose0 = pose_;
  const FaceMatrix Q0 = Q_, R0 = R_;
  const EdgeMatrix qe0 = qe_, edges0 = edges_;
  const Vertices mesh0 = mesh_;
  const bool exact0 = shape_displacements_exact_;
  const std::vector<Eigen::Matrix3d> world0 = WorldRotations(tree, pose0);
  // Per arm, degrees: the forearm's twist (the hand turning with it), then the hand about the
  // forearm's axis and about two axes across it.
  using Angles = std::array<double, 4>;
  const auto place = [&](const std::vector<Angles>& angles) {
    std::vector<Eigen::Matrix3d> world = world0;
    for (size_t i = 0; i < arms.size(); ++i) {
      const Arm& arm = arms[i];
      const Eigen::Vector3d axis = (world0[arm.forearm] * arm.forearm_axis).normalized();
      Eigen::Vector3d across = axis.cross(Eigen::Vector3d::UnitY());
      if (across.norm() < 1e-3) across = axis.cross(Eigen::Vector3d::UnitX());
      across.normalize();
      const auto turn = [&angles, i](int k, const Eigen::Vector3d& about) {
        return Eigen::AngleAxisd(angles[i][k] * M_PI / 180, about).toRotationMatrix();
      };
      const Eigen::Matrix3d twist = turn(0, axis);
      world[arm.forearm] = twist * world0[arm.forearm];
      world[arm.hand] =
          turn(1, axis) * turn(2, across) * turn(3, axis.cross(across)) * twist * world0[arm.hand];
    }
    // Only the forearms' and hands' own rotations change (relative to their parents); the parts
    // below a hand keep theirs and turn with it.
    for (const Arm& arm : arms) {
      for (const int b : {arm.forearm, arm.hand}) {
        pose_.rotations[b] =
            MatrixToAxisAngle(Eigen::Matrix3d(world[tree.parent[b]].transpose() * world[b]));
      }
    }
    UpdatePoseFaces(faces);
    Synthesize();
  };
  std::vector<Angles> best(arms.size(), Angles{0, 0, 0, 0});
  for (Arm& arm : arms) arm.best = score(arm);
  double step = kWristStepDeg;
  for (int level = 0; level < kWristLevels; ++level, step /= 2) {
    for (int k = 0; k < 4; ++k) {
      const std::vector<Angles> around = best;
      for (const int offset : {-2, -1, 1, 2}) {
        // Past the first level the best angle is within a step of where it is.
        if (level > 0 && std::abs(offset) > 1) continue;
        if (stopper_.Check()) break;
        std::vector<Angles> candidate = around;
        for (Angles& a : candidate) a[k] += offset * step;
        place(candidate);
        ++*candidates;
        for (size_t i = 0; i < arms.size(); ++i) {
          const double sc = score(arms[i]);
          if (sc < arms[i].best) arms[i].best = sc, best[i] = candidate[i];
        }
      }
    }
  }
  bool moved = false;
  for (const Angles& a : best) {
    for (const double v : a) moved = moved || v != 0;
  }
  if (moved) {
    place(best);
    shape_displacements_.clear();  // HeldShapeStep stitches them again for the new pose
  } else {
    pose_ = pose0;
    Q_ = Q0;
    R_ = R0;
    qe_ = qe0;
    edges_ = edges0;
    mesh_ = mesh0;
    shape_displacements_exact_ = exact0;
  }
}

void Fitter::PlaceOnto(const Vertices& target) {
  const Eigen::RowVector3d shift = (target - mesh_).colwise().mean();
  pose_.translation += shift.transpose();
  mesh_.rowwise() += shift;
}

absl::Status Fitter::CoarseIteration(int k, double dead_zone_m, double* mean_distance_m,
                                     double* moved_m) {
  const double scale = options_.robust_loss_scale_m;
  // The gate and the loss scale shrink from the first articulated iteration on: far-off limbs
  // must still be matched when they first may move.
  const int art = std::max(0, k - kRigidIterations);
  const double gate = std::max(5 * scale, kInitialGateM * std::pow(0.6, art));
  loss_scale_m_ = std::max(scale, kInitialLossScaleM * std::pow(0.7, art));
  // Articulated ICP only reaches poses near where it starts: with search_limbs the limbs jump to
  // their best-scoring directions once the alignment has placed the body (so that the rigid
  // iterations and the orientation trials see the limbs near their places), and again when the
  // rigid iterations have settled the torso.
  if (options_.search_limbs && (k == 0 || k == kRigidIterations)) SearchLimbs();
  Matches matches;
  SYMSCAPE_RETURN_IF_ERROR(
      Correspond(mesh_, kCoarseScanPoints, kCoarseModelPoints, gate, dead_zone_m, &matches));
  const Vertices before = mesh_;
  int ceres_iterations = 0;
  const bool rigid = k < kRigidIterations;
  SYMSCAPE_RETURN_IF_ERROR(PoseStep(&matches, nullptr, rigid, &ceres_iterations));
  if (!rigid) Synthesize();  // a rigid step moved the synthesised body along
  if (!stopper_.stopped()) {
    const int n = std::min(options_.shape_components,
                           k < kFewComponentIterations ? kFewComponents : coarse_components_);
    SYMSCAPE_RETURN_IF_ERROR(HeldShapeStep(matches, Components(n, /*with_asym=*/false)));
  }
  *mean_distance_m = matches.mean_distance_m;
  *moved_m = std::sqrt((mesh_ - before).rowwise().squaredNorm().mean());
  return absl::OkStatus();
}

absl::Status Fitter::StartFrom(const Vertices& scan_metric, const internal::Alignment& a) {
  scan_ = (scan_metric * a.rotation.transpose()).rowwise() + a.translation.transpose();
  placement_ = ++placements_;
  scan_planes_ = metric_planes_;
  for (internal::ScanPlane& plane : scan_planes_) {
    plane.normal = a.rotation * plane.normal;
    plane.offset += plane.normal.dot(a.translation);
  }
  if (metric_index_.size() == scan_metric.rows()) {
    // The scan's tree in metres serves every placement: queries go back by the placement's
    // inverse, x_metric = Rᵀ (x_model − t).
    scan_index_ = PointIndex::Moved(metric_index_, a.rotation.transpose(),
                                    -(a.rotation.transpose() * a.translation));
  } else {
    scan_index_ = std::make_unique<PointIndex>();
    SYMSCAPE_RETURN_IF_ERROR(scan_index_->Build(scan_));
  }
  const bool posed = IsLibraryStart(a.reference);
  const bool given = a.reference == kGivenStart && options_.start.has_value();
  if (given) {
    pose_ = options_.start->pose;
  } else {
    // The search placed the scan on the library pose as skinned; the fit starts from the same row
    // as the model fits it (ModelData::pose_library_fitted), which is also where the joint prior
    // pulls. Procrustes rows put the forearms' twist and the hands 20-55 degrees from where the
    // model fits a registration best; from the truth's Procrustes pose the hands of posed #0 and
    // #150 ended 25 mm off (5 mm for the model's own fit of the truth).
    pose_ = posed ? cache_->start_library[a.reference] : Pose::Rest(model_.num_parts());
    if (posed && a.mirrored) pose_ = MirrorPose(body_.parts, pose_);
  }
  prior_pose_ = pose_;
  shape_displacements_.clear();
  shape_displacements_age_ = 0;
  shape_.coefficients = Eigen::VectorXd::Zero(options_.shape_components);
  if (given) {
    const Eigen::VectorXd& start_shape = options_.start->shape;
    const int n = std::min<int>(start_shape.size(), options_.shape_components);
    shape_.coefficients.head(n) = start_shape.head(n);
  }
  shape_.asym_coefficients = Eigen::VectorXd::Zero(
      options_.symmetry == SymmetryMode::kSymmetric ? 0 : model_.num_asym_components());
  // S first, then the pose terms and the edges from both (UpdateShape would combine the new S
  // with whatever pose came before).
  SYMSCAPE_ASSIGN_OR_RETURN(S_, model_.FaceShapes(shape_));
  UpdatePose();
  Synthesize();
  if (posed) {
    // The alignment placed the scan on the skinned reference; the model's own placement of the
    // posed body (root centroid) differs from it by a shift.
    const Eigen::RowVector3d shift =
        cache_->align.posed[a.reference].points.colwise().mean() -
        internal::SurfaceSamples(*cache_, body_.faces, mesh_).colwise().mean();
    pose_.translation += shift.transpose();
    mesh_.rowwise() += shift;
  }
  return absl::OkStatus();
}

absl::StatusOr<double> Fitter::Score() {
  constexpr double kTruncationM = 0.05;
  Matches matches;
  SYMSCAPE_RETURN_IF_ERROR(Correspond(mesh_, kCoarseScanPoints, kCoarseModelPoints,
                                      std::numeric_limits<double>::infinity(), 0.0, &matches));
  double s2m = 0, m2s = 0;
  for (const ScanMatch& m : matches.scan_to_model) {
    s2m += std::min(m.surface.distance, kTruncationM);
  }
  for (const ModelMatch& m : matches.model_to_scan) m2s += std::min(m.distance, kTruncationM);
  return s2m / std::max<size_t>(1, matches.scan_to_model.size()) +
         (matches.model_to_scan.empty() ? 0.0 : m2s / matches.model_to_scan.size());
}

absl::StatusOr<double> Fitter::UnexplainedSurface() {
  Matches matches;
  SYMSCAPE_RETURN_IF_ERROR(Correspond(mesh_, kUnexplainedSample, 0,
                                      std::numeric_limits<double>::infinity(), 0.0, &matches));
  std::vector<int> far;
  for (const ScanMatch& m : matches.scan_to_model) {
    if (m.surface.distance > kUnexplainedM) far.push_back(m.scan);
  }
  ClassifyScanRows(far);
  const auto surface =
      std::count_if(far.begin(), far.end(), [this](int r) { return isolated_[r] == 0; });
  return static_cast<double>(surface) / std::max<size_t>(1, matches.scan_to_model.size());
}

absl::Status Fitter::RescueLimbs(double dead_zone_m, bool posed_scan, int* iterations) {
  const int rounds = options_.rescue_limbs ? kRescueRounds : 0;
  if (rounds == 0) return absl::OkStatus();
  const double loss_scale = loss_scale_m_;
  SYMSCAPE_ASSIGN_OR_RETURN(double unexplained, UnexplainedSurface());
  if (unexplained < kRescueUnexplained && !posed_scan) return absl::OkStatus();
  SYMSCAPE_ASSIGN_OR_RETURN(double best_score, Score());
  for (int round = 0; round < rounds; ++round) {
    if (stopper_.Check()) break;
    // Under the threshold (a posed scan, or a round after a kept one) only the transplant runs.
    const bool transplant_only = unexplained < kRescueUnexplained;
    // The body state to go back to (the scan and its index do not change here).
    BodyState saved;
    SaveBody(&saved);
    // Three searches from the same body, each refitted: every arm and leg given the joint rotations
    // it has in a library pose (TransplantLimbs): bent as bodies bend, where the free searches bend
    // a limb towards the nearest points (with it the seated #25 of the posed bench went from 45.2
    // to 17.7 mm M_abs and #112 from 131.3 to 15.3; the scans it does not win are unchanged);
    // every part swung whole; and the two-part chains with their bends scored on the points the
    // rest of the body leaves (it lays a folded arm onto a straight one, but on its own it lost
    // the legs of a seated scan that the part swing finds). The best-scoring refit goes on.
    // A transplant whose refit is kept and leaves less than kRescueUnexplained uncovered ends the
    // round: on the 55 posed scans of the three posed sets the rescue ran 17 rounds, and in each of
    // the 7 such rounds the transplant's refit also scored best of the three, while the chain
    // search alone took 2.8-3.0 s of a round's 4.3-4.6 s (posed #0, second-set #112).
    enum class Search { kTransplant, kSwing, kChains };
    BodyState first;  // the best refit so far
    double score = std::numeric_limits<double>::infinity();
    double left = 0;  // the surface the best refit leaves uncovered
    const auto kept = [&](double s, double l) {
      return s < kRescueMinGain * best_score ||
             (s < best_score && l <= (1 - kRescueCoveredFraction) * unexplained);
    };
    for (const Search search : {Search::kTransplant, Search::kSwing, Search::kChains}) {
      if (stopper_.Check() || (transplant_only && search != Search::kTransplant)) break;
      if (search != Search::kTransplant) {
        ForEachBodyMember(&saved, [](auto& member, const auto& slot) { member = slot; });
      }
      const char* name = search == Search::kSwing    ? "limb"
                         : search == Search::kChains ? "chain"
                                                     : "transplant";
      if (search == Search::kTransplant) {
        // A transplant that moves no limb is not refitted: the refit would only go on with the
        // coarse stage.
        if (!TransplantLimbs()) continue;
      } else {
        SearchLimbs(search == Search::kChains);
      }
      Snapshot(absl::StrCat(name, "-search").c_str());
      // The limbs are where the search put them: the joint prior must not pull them back.
      prior_pose_ = pose_;
      // The first articulated iterations' wide gate and loss again, so that the moved limbs are
      // matched to the points they were moved to.
      for (int k = 0; k < kRescueIterations && !stopper_.Check(); ++k) {
        double mean = 0, moved = 0;
        SYMSCAPE_RETURN_IF_ERROR(CoarseIteration(kRigidIterations + k, dead_zone_m, &mean, &moved));
        ++*iterations;
      }
      Snapshot(absl::StrCat(name, "-refit").c_str());
      SYMSCAPE_ASSIGN_OR_RETURN(const double refit, Score());
      if (search == Search::kTransplant || refit < score) {
        score = refit;
        SYMSCAPE_ASSIGN_OR_RETURN(left, UnexplainedSurface());
        SaveBody(&first);
      }
      if (search == Search::kTransplant && kept(score, left) && left < kRescueUnexplained) break;
    }
    // The best refit (none when the time ran out before the first) is kept when it scores clearly
    // better, or better and covers much of the unexplained surface.
    if (score == std::numeric_limits<double>::infinity()) {
      RestoreBody(&saved);
      break;
    }
    RestoreBody(&first);
    if (kept(score, left)) {
      unexplained = left;
      best_score = score;
      prior_pose_ = pose_;
      continue;
    }
    RestoreBody(&saved);
    break;
  }
  loss_scale_m_ = loss_scale;
  return absl::OkStatus();
}

absl::Status Fitter::CheckStart(const Vertices& scan_metric, double dead_zone_m,
                                const internal::Alignment& alternative,
                                internal::Alignment* alignment, int* coarse_iterations,
                                int* align_iterations, std::vector<double>* scores) {
  const int n = std::max(*coarse_iterations, kFlipIterations);
  double mean = 0, moved = 0;
  for (int k = *coarse_iterations; k < n && !stopper_.Check(); ++k) {
    SYMSCAPE_RETURN_IF_ERROR(CoarseIteration(k, dead_zone_m, &mean, &moved));
    ++*align_iterations;
    // The score after each round of two (not the last: that one is `score` below). `*scores`
    // holds one per round before `*coarse_iterations` (an even count).
    if ((k + 1) % 2 == 0 && k + 1 < n) {
      SYMSCAPE_ASSIGN_OR_RETURN(const double s, Score());
      scores->push_back(s);
    }
  }
  *coarse_iterations = n;
  if (stopper_.Check()) return absl::OkStatus();
  SYMSCAPE_ASSIGN_OR_RETURN(const double score, Score());
  const double loss_scale = loss_scale_m_;

  BodyState current;
  SwapState(&current);
  SYMSCAPE_RETURN_IF_ERROR(StartFrom(scan_metric, alternative));
  bool behind = false;
  std::vector<double> alternative_scores;
  for (int k = 0; k < n && !behind && !stopper_.Check(); ++k) {
    SYMSCAPE_RETURN_IF_ERROR(CoarseIteration(k, dead_zone_m, &mean, &moved));
    ++*align_iterations;
    if ((k + 1) % 2 == 0 && k + 1 < n) {
      SYMSCAPE_ASSIGN_OR_RETURN(const double s, Score());
      alternative_scores.push_back(s);
      behind = s > internal::TrialPruneRatio(k + 1) * (*scores)[(k + 1) / 2 - 1];
    }
  }
  if (!behind && !stopper_.Check()) {
    SYMSCAPE_ASSIGN_OR_RETURN(const double alternative_score, Score());
    if (alternative_score < score) {
      *alignment = alternative;
      *scores = std::move(alternative_scores);
      return absl::OkStatus();
    }
  }
  SwapState(&current);  // back to the start as it was
  loss_scale_m_ = loss_scale;
  return absl::OkStatus();
}

absl::StatusOr<FitResult> Fitter::Run(const PointCloud& input) {
  FitResult result;
  FitSummary& summary = result.summary;

  // --- align
  double t0 = Now();
  // Floors and walls first: the units, the orientation search and every stage see the body alone.
  Vertices body_points;
  const Vertices* points = &input.points;
  double extent = -1;  // of *points, when the plane search measured it
  if (options_.remove_planes) {
    const internal::ClutterPlanes clutter = internal::FindClutterPlanes(input.points);
    if (clutter.planes.empty()) {
      extent = clutter.extent;
    } else {
      const int kept = static_cast<int>(clutter.kept.size());
      summary.planes_removed = static_cast<int>(clutter.planes.size());
      summary.plane_points_removed = static_cast<int>(input.points.rows()) - kept;
      const std::string what = absl::StrCat(
          summary.plane_points_removed, " of the scan's ", input.points.rows(), " points lie on ",
          summary.planes_removed, " large plane(s) beside the body (a floor or a wall), ");
      if (kept < internal::kMinScanPoints) {
        return absl::InvalidArgumentError(
            absl::StrCat(what, "and only ", kept, " are left; a body needs at least ",
                         internal::kMinScanPoints, " (turn plane removal off to fit them all)"));
      }
      PointCloud body;
      body.points = input.points(clutter.kept, Eigen::all);
      if (absl::Status s = internal::ValidateScan(body, options_.max_points); !s.ok()) {
        return absl::InvalidArgumentError(absl::StrCat(what, "and the rest: ", s.message()));
      }
      body_points = std::move(body.points);
      points = &body_points;
      metric_planes_ = clutter.planes;  // in metres below
    }
  }
  Units units_used = Units::kMetres;
  SYMSCAPE_ASSIGN_OR_RETURN(const double metres,
                            extent >= 0
                                ? internal::ResolveUnits(extent, options_.units, &units_used)
                                : internal::ResolveUnits(*points, options_.units, &units_used));
  const Vertices scan_metric = *points * metres;
  for (internal::ScanPlane& plane : metric_planes_) {
    plane.offset *= metres;
    plane.band *= metres;
  }
  SYMSCAPE_RETURN_IF_ERROR(metric_index_.Build(scan_metric));
  const int nb = model_.num_parts();
  pose_ = Pose::Rest(nb);
  prior_pose_ = pose_;
  shape_ = ShapeParams{};
  shape_.coefficients = Eigen::VectorXd::Zero(options_.shape_components);
  shape_.asym_coefficients = Eigen::VectorXd::Zero(
      options_.symmetry == SymmetryMode::kSymmetric ? 0 : model_.num_asym_components());
  // The body state is set by StartFrom; the searches use the cache's mean body.
  internal::AlignInputs align_in;
  align_in.scan = &scan_metric;
  align_in.scan_index = &metric_index_;
  align_in.references = &cache_->align;
  align_in.up_hint = options_.up_axis;
  align_in.partial = options_.partial;
  align_in.num_threads = options_.num_threads;
  align_in.should_stop = [this] { return stopper_.Check(); };
  internal::AlignmentSearch search;
  if (options_.start.has_value()) {
    internal::Alignment given;
    given.rotation = options_.start->rotation;
    given.translation = options_.start->translation;
    given.reference = kGivenStart;
    search.finalists.push_back(given);
  } else {
    SYMSCAPE_ASSIGN_OR_RETURN(search, internal::FindAlignment(align_in));
  }
  // A full scan that the rest pose explains (few scan points off the rest body and few of the
  // body's samples off the scan) is not searched against the library: on the benchmark's rest
  // scans that search cost about a quarter of the fit and its starts more in trials, and a library
  // start that won a rest scan's trials was its worst fit (shape #25: 19.9 mm, hands bent 100°).
  // Its rest reference is still searched: the rest search's reference, the mean body's vertices,
  // crowds in the face and hands and places a small body by its head, with the feet 11 cm off,
  // and from there the fit bends the feet instead of shrinking the body (shapes #25 and #125: 38
  // and 43 mm from that start alone, 4.4 and 3.9 mm with the rest reference's start beside it).
  // Single views see half of the body, so every sample the view misses would count as uncovered:
  // they keep the whole search.
  bool rest_scan = false;
  // A full scan the rest-coverage test found posed: it gets the longer start trials. (Without the
  // test, i.e. without a library or pose hypotheses, the trials stay as for rest scans.)
  bool posed_scan = false;
  if (options_.pose_hypotheses && !options_.start.has_value() && !options_.partial &&
      !cache_->align.posed.empty()) {
    SYMSCAPE_ASSIGN_OR_RETURN(const internal::RestCoverage coverage,
                              internal::MeasureRestCoverage(align_in, search.finalists));
    search.iterations += coverage.iterations;
    rest_scan = coverage.scan_far + coverage.body_far < kRestScanUnexplained;
    posed_scan = !rest_scan;
    if (rest_scan) {
      const int rest_reference = static_cast<int>(cache_->align.posed.size()) - 1;
      SYMSCAPE_ASSIGN_OR_RETURN(
          const internal::AlignmentSearch rest_samples,
          internal::FindPosedAlignment(align_in, 1, kPosedFinalists, 0, rest_reference));
      MergeSearch(rest_samples, &search);
    }
  }
  if (options_.pose_hypotheses && !options_.start.has_value() && !rest_scan) {
    SYMSCAPE_ASSIGN_OR_RETURN(
        const internal::AlignmentSearch posed,
        internal::FindPosedAlignment(align_in, kPosedReferences, kPosedFinalists));
    // A scan that a library pose fits clearly better than the rest pose is posed, and the
    // descriptor only roughly ranks posed bodies (the library pose nearest a held-out pose's
    // joints ranked 3rd to 52nd of 75): the next references get the same orientation search.
    // (The posed references end with the rest pose, which does not count.)
    const auto library_best =
        std::find_if(posed.finalists.begin(), posed.finalists.end(),
                     [this](const internal::Alignment& a) { return IsLibraryStart(a.reference); });
    if (library_best != posed.finalists.end() &&
        library_best->score_m < kPosedScanRatio * search.finalists.front().score_m) {
      SYMSCAPE_ASSIGN_OR_RETURN(const internal::AlignmentSearch wider,
                                internal::FindPosedAlignment(align_in, kMorePosedReferences,
                                                             kPosedFinalists, kPosedReferences));
      MergeSearch(wider, &search);
    }
    MergeSearch(posed, &search);
  }

  std::mt19937 rng(7);
  scan_order_.resize(scan_metric.rows());
  std::iota(scan_order_.begin(), scan_order_.end(), 0);
  std::shuffle(scan_order_.begin(), scan_order_.end(), rng);
  vertex_order_.resize(model_.num_vertices());
  std::iota(vertex_order_.begin(), vertex_order_.end(), 0);
  std::shuffle(vertex_order_.begin(), vertex_order_.end(), rng);

  // Dead zone of model-to-scan pairs: a sample spacing, from the mean body's area and the point
  // count.
  const double dead_zone_m =
      kDeadZoneSpacings * std::sqrt(cache_->mean_area_m2 / scan_metric.rows());

  // Orientations whose rigid scores are close are told apart by a short articulated fit each
  // (facing forwards or backwards can differ by little more than the feet); the winner's fit
  // goes on from where its trial stopped.
  std::vector<internal::Alignment> trials;
  // Posed full scans get more trials: their rigid scores rank the starts only roughly.
  const size_t max_trials = posed_scan ? kMaxPosedOrientationTrials : kMaxOrientationTrials;
  for (const internal::Alignment& a : search.finalists) {
    if (trials.size() < max_trials &&
        a.score_m <= kTrialScoreRatio * search.finalists.front().score_m) {
      trials.push_back(a);
    }
  }
  int align_iterations = search.iterations;
  int coarse_iterations = 0;
  // The winning trial's iterations past internal::kTrialIterations (posed full scans, see
  // internal::kPosedTrialIterations) are the coarse stage's first and count against the stages'
  // budget, so that the winner's fit runs as many iterations in all as before: with them on top,
  // posed #25 of the 8-scan set (the same start winning) went from 11.21 to 15.64 mm M_abs.
  int late_trial_iterations = 0;
  internal::Alignment alignment = trials.front();
  // Whether a start trial already fitted the winner's pose turned 180° about the up axis and lost
  // by the prune ratio: the front/back check would fit that start again. (A turned trial dropped
  // only for the count, internal::TrialProgress::outranked, was not beaten: posed #66 of the wider
  // set, the rest pose facing the right way, was 1.18x behind at 10 iterations, cut as the fourth
  // best, and the rest pose facing backwards won.)
  bool flip_tried = false;
  // The chosen start's scores after each round of two it ran as a trial.
  std::vector<double> start_scores;
  if (trials.size() > 1) {
    // Trials advance in rounds of two iterations; one that falls clearly behind is dropped.
    struct Trial {
      internal::Alignment alignment;
      BodyState state;  // while the trial is not running
      bool started = false;
      std::vector<double> scores;  // after each round
      bool alive = true;
      bool outranked = false;  // see internal::TrialProgress
      // The score after the last round and after the one before (infinity before they ran).
      double score() const {
        return scores.empty() ? std::numeric_limits<double>::infinity() : scores.back();
      }
      double previous_score() const {
        return scores.size() < 2 ? std::numeric_limits<double>::infinity()
                                 : scores[scores.size() - 2];
      }
    };
    std::vector<Trial> states(trials.size());
    for (size_t k = 0; k < trials.size(); ++k) states[k].alignment = trials[k];
    // Posed full scans: trials still settling after internal::kTrialIterations go on.
    const int extra_iterations =
        posed_scan ? internal::PosedTrialExtraIterations(options_.max_iterations) : 0;
    const auto progress = [&states] {
      std::vector<internal::TrialProgress> p;
      for (const Trial& t : states) p.push_back({t.score(), t.previous_score(), t.alive});
      return p;
    };
    int done = 0;
    while (internal::TrialsGoOn(progress(), done, extra_iterations)) {
      for (Trial& t : states) {
        if (!t.alive || stopper_.Check()) continue;
        if (t.started) {
          SwapState(&t.state);
        } else {
          SYMSCAPE_RETURN_IF_ERROR(StartFrom(scan_metric, t.alignment));
          t.started = true;
        }
        double mean = 0, moved = 0;
        for (int k = done; k < done + 2; ++k) {
          SYMSCAPE_RETURN_IF_ERROR(CoarseIteration(k, dead_zone_m, &mean, &moved));
          ++align_iterations;
        }
        SYMSCAPE_ASSIGN_OR_RETURN(const double score, Score());
        t.scores.push_back(score);
        SwapState(&t.state);
      }
      if (stopper_.stopped()) break;
      std::vector<internal::TrialProgress> pruned = progress();
      internal::PruneTrials(done + 2, &pruned);
      for (size_t k = 0; k < states.size(); ++k) {
        states[k].outranked = states[k].outranked || pruned[k].outranked;
        states[k].alive = pruned[k].alive;
      }
      // Two trials of one start pose in about the same orientation (the rest pose placed by the
      // rest search and by the posed search's rest reference) are one hypothesis placed twice:
      // the articulated fit takes both to the same body (on the benchmark's rest scans they
      // scored within 1.5% of each other after 10 iterations, 20 iterations spent on one fit),
      // unless one placement starts it off badly, which its first round shows. Only the better
      // scoring goes on. (Single views keep both: there it changed the benchmark's scans by
      // -0.15 to +0.08 mm, and their time is not the goal.)
      for (Trial& t : states) {
        for (const Trial& u : states) {
          if (options_.partial || &t == &u || !t.alive || !u.alive ||
              !SameStart(t.alignment, u.alignment)) {
            continue;
          }
          if (u.score() < t.score() || (u.score() == t.score() && &u < &t)) t.alive = false;
        }
      }
      // A dropped trial does not run again: its held β displacements (6 MB on the default body)
      // go now, not with the trials. (Were it swapped in again, the next β step would compute
      // them anew.)
      for (Trial& t : states) {
        if (!t.alive) std::vector<Vertices>().swap(t.state.shape_displacements);
      }
      done += 2;
    }
    Trial* winner = &states.front();
    for (Trial& t : states) {
      if (t.alive && t.score() < winner->score()) winner = &t;
    }
    alignment = winner->alignment;
    internal::Alignment turned = alignment;
    turned.rotation = HalfTurnAboutUp() * alignment.rotation;
    for (const Trial& t : states) {
      flip_tried = flip_tried ||
                   (&t != winner && t.started && !t.outranked && SameStart(t.alignment, turned));
    }
    if (winner->started && done > 0) {
      SwapState(&winner->state);
      start_scores = winner->scores;
      coarse_iterations = done;  // the schedule goes on after the trial's iterations
      late_trial_iterations = std::max(0, done - internal::kTrialIterations);
    } else {
      SYMSCAPE_RETURN_IF_ERROR(StartFrom(scan_metric, alignment));
    }
  } else {
    SYMSCAPE_RETURN_IF_ERROR(StartFrom(scan_metric, alignment));
  }
  if (options_.front_back_check && (IsLibraryStart(alignment.reference) || posed_scan) &&
      !flip_tried && !stopper_.Check()) {
    // Library starts, and rest starts of posed scans. On a rest scan the rest pose is the scan's
    // own pose, and the rest body's front and back are told apart by the rigid search; on a posed
    // scan the rest pose is not, and the start trials can end with it facing backwards (#66, after
    // its turned trial was outranked). Not when a trial fitted the turned start and lost
    // (5 of the 16 posed benchmark scans: pruned after 2-6 iterations at 2-4x the winner's score;
    // the check fitted them again for 0.3-0.65 s, and none won).
    // The scan turned about the vertical line through its centroid in the model frame (model up
    // is +y): the body then meets it from the other side.
    internal::Alignment flipped = alignment;
    const Eigen::Matrix3d turn = HalfTurnAboutUp();
    const Eigen::Vector3d centre = scan_.colwise().mean().transpose();
    flipped.rotation = turn * alignment.rotation;
    flipped.translation = turn * (alignment.translation - centre) + centre;
    SYMSCAPE_RETURN_IF_ERROR(CheckStart(scan_metric, dead_zone_m, flipped, &alignment,
                                        &coarse_iterations, &align_iterations, &start_scores));
  }
  if (options_.mirror_check && IsLibraryStart(alignment.reference) &&
      cache_->mirror_missing[alignment.reference] && !stopper_.Check()) {
    // The library has no row for the mirror image of this pose: it was dropped as too close to
    // the pose itself (gym01, whose mirror image is within 14° of it in every part, the shins and
    // feet furthest). From the pose itself the articulated fit does not reach its mirror image:
    // the held-out mirrored gym01 scans (wider posed #86 and #151, and #23) ended with both shins
    // 60° off and the feet 14-19 cm off.
    internal::Alignment mirrored = alignment;
    mirrored.mirrored = !alignment.mirrored;
    SYMSCAPE_RETURN_IF_ERROR(CheckStart(scan_metric, dead_zone_m, mirrored, &alignment,
                                        &coarse_iterations, &align_iterations, &start_scores));
  }
  alignment_ = alignment;
  metres_ = metres;
  if (options_.snapshot) {
    // The chosen start as it was placed, before its articulated iterations: built again from the
    // alignment, then the fit's own state is put back (only for diagnostics).
    BodyState current;
    SwapState(&current);
    SYMSCAPE_RETURN_IF_ERROR(StartFrom(scan_metric, alignment));
    Snapshot("align");
    SwapState(&current);
    Snapshot("start");
  }
  summary.scale = metres;
  summary.rotation = alignment.rotation;
  summary.translation = alignment.translation;
  summary.units_used = units_used;
  summary.up_axis_used =
      internal::NearestAxis(alignment.rotation.transpose() * Eigen::Vector3d::UnitY());
  summary.start_pose = IsLibraryStart(alignment.reference) ? alignment.reference : -1;
  summary.start_mirrored = summary.start_pose >= 0 && alignment.mirrored;
  summary.start_hypotheses = static_cast<int>(trials.size());
  summary.stages.push_back({"align", align_iterations - late_trial_iterations, Now() - t0});

  // --- coarse
  t0 = Now();
  int used = late_trial_iterations;
  // The coarse stage may use the whole iteration budget until it converges; the fine stage gets
  // what is left. It used to stop at 3/5 of the budget: a small body (0.55x the mean body's volume)
  // started from its true pose was then still gaining 1.5 mm per iteration (40 mm at the cap,
  // 31.7 with the whole budget), while converging fits (every rest scan) stop well before.
  const int coarse_cap = options_.max_iterations;
  bool coarse_converged = false;
  double last_mean = -1;
  const double scale = options_.robust_loss_scale_m;
  int coarse_done = late_trial_iterations;
  while (!coarse_converged && coarse_done < coarse_cap && !stopper_.Check()) {
    double mean = 0, moved = 0;
    SYMSCAPE_RETURN_IF_ERROR(CoarseIteration(coarse_iterations, dead_zone_m, &mean, &moved));
    ++coarse_iterations;
    ++coarse_done;
    ++used;
    // Numbered from this loop's first iteration: the winning trial's late iterations ran before
    // the stage's progress reports began.
    Progress("coarse", coarse_done - late_trial_iterations, mean);
    // Converged when the matches stopped improving and the mesh barely moved (RMS over vertices).
    const bool second_phase = coarse_components_ > kCoarseShapeComponents;
    const double converged_moved_m = second_phase ? kSecondPhaseConvergedMovedM
                                     : rest_scan  ? kRestScanConvergedMovedM
                                                  : kCoarseConvergedMovedM;
    if (coarse_iterations > kFewComponentIterations && loss_scale_m_ <= scale && last_mean > 0 &&
        std::abs(last_mean - mean) < kCoarseConvergedRelative * last_mean &&
        moved < converged_moved_m) {
      coarse_converged = true;
      if (coarse_components_ < options_.shape_components) {
        // The first phase converged: the second fits all the components from here.
        Snapshot("coarse-first");
        coarse_components_ = options_.shape_components;
        coarse_converged = false;
      }
    }
    last_mean = mean;
  }
  summary.stages.push_back({"coarse", coarse_done, Now() - t0});
  Snapshot("coarse");

  // --- limbs
  t0 = Now();
  int rescue_iterations = 0;
  // Like the start trials, a restart: its iterations do not count against the stages' budget.
  SYMSCAPE_RETURN_IF_ERROR(RescueLimbs(dead_zone_m, posed_scan, &rescue_iterations));
  summary.stages.push_back({"limbs", rescue_iterations, Now() - t0});
  Snapshot("rescue");

  // --- wrists
  t0 = Now();
  int wrist_candidates = 0;
  if (options_.search_wrists && !options_.partial && !stopper_.Check()) {
    SearchWrists(&wrist_candidates);
  }
  summary.stages.push_back({"wrists", wrist_candidates, Now() - t0});
  Snapshot("wrists");

  // --- fine
  t0 = Now();
  loss_scale_m_ = scale;
  // From here on the joint prior keeps what the scan does not pin down where the coarse stage
  // left it, not at the start pose (a library pose is only near the scan's).
  prior_pose_ = pose_;
  Vertices V = mesh_;
  bool fine_converged = false;
  int fine_iterations = 0;
  const int fine_cap = std::min(kMaxFineIterations, options_.max_iterations - used);
  // The body to go back to when the stage is undone (below); not kept when the stage cannot run.
  BodyState before_fine;
  double score_before_fine = 0;
  if (fine_cap > 0) {
    SaveBody(&before_fine);
    SYMSCAPE_ASSIGN_OR_RETURN(score_before_fine, Score());
  }
  const std::vector<Component> all = Components(options_.shape_components, /*with_asym=*/true);
  while (!fine_converged && fine_iterations < fine_cap && !stopper_.Check()) {
    const Vertices before = mesh_;
    Matches matches;
    SYMSCAPE_RETURN_IF_ERROR(StepRegistration(dead_zone_m, &V, &matches));
    // θ against V's edges alone drifts: the stitching energy sees every part's shape but not where
    // a chain of parts ends up, and V slides along the surface. From the true pose the fine stage
    // made 7 of 8 posed scans worse that way (the coarse stage's 7.7 mm to 12.1 on one, hands and
    // pelvis 20-30 mm off). The coarse stage's point terms on the model mesh, subsampled, keep the
    // parts on the scan while the edges refine them.
    Matches mesh_matches;
    SYMSCAPE_RETURN_IF_ERROR(Correspond(mesh_, kFinePoseScanPoints, kFinePoseModelPoints, 5 * scale,
                                        dead_zone_m, &mesh_matches));
    int ceres_iterations = 0;
    SYMSCAPE_RETURN_IF_ERROR(PoseStep(&mesh_matches, &V, /*rigid=*/false, &ceres_iterations));
    if (options_.partial) {
      SYMSCAPE_RETURN_IF_ERROR(ShapeStepEdges(V, all));
      Synthesize();
    } else {
      // β by the point terms on the model mesh at the new pose (their matches from before the θ
      // step, moved with the mesh), not by V's edges: V slides along the surface, and its edges
      // let β trade the parts' lengths for what the pose got wrong. From the true pose: median
      // 8.81 -> 8.20 mm, worst 13.13 -> 11.77; held-out shapes 4.61 -> 4.41 mm (worst 6.30 ->
      // 6.14). A single view keeps the edges: without the model-to-scan terms the points leave
      // the unseen side to the prior (single-view worst 7.70 -> 7.87 mm by points).
      Synthesize();
      SYMSCAPE_RETURN_IF_ERROR(HeldShapeStep(mesh_matches, all));
    }
    PlaceOnto(V);
    ++fine_iterations;
    ++used;
    Progress("fine", fine_iterations, matches.mean_distance_m);
    if (std::sqrt((mesh_ - before).rowwise().squaredNorm().mean()) < 0.0003) fine_converged = true;
  }
  // A fine stage that made the fit clearly worse is undone (its iterations still count).
  bool fine_kept = fine_iterations > 0;
  if (fine_kept && !stopper_.stopped()) {
    SYMSCAPE_ASSIGN_OR_RETURN(const double score_after_fine, Score());
    if (score_after_fine > kFineUndoScoreRatio * score_before_fine) {
      RestoreBody(&before_fine);
      V = mesh_;
      fine_kept = false;
    }
  }
  summary.stages.push_back({"fine", fine_iterations, Now() - t0});
  Snapshot("fine");

  // --- refit
  // θ refitted to V's vertices, vertex to vertex, with β held, from the fit's own pose, after V is
  // stepped once more against the final model. V is closer to the truth than the model mesh (from
  // the true pose: median 7.60 mm against 8.20, every posed scan by 0.4-1.7 mm), but its vertices
  // slide along the surface: β and θ fitted to them from V's own Procrustes pose were worse on
  // every scan (median 8.63 mm), while θ alone from the fit's pose gained on every scan (8.20 ->
  // 8.16 mm median, 0.04-0.72 mm each). Only after a fine stage (V is the model mesh before it),
  // only for full scans (a single view's V is the model's prior on the unseen side), and not for
  // rest scans: on the held-out shapes it moved M_abs by -0.09 to +0.08 mm (median 4.41 either
  // way) for 0.3 s more per fit, a quarter of a rest fit's time. (Rest scans are told apart only
  // where the rest-coverage test runs: with pose hypotheses, no given start and a pose library;
  // otherwise every full scan with a fine stage gets the refit.) The time limit and cancellation
  // are checked before each of its two steps (the LM's 2 iterations take 0.2-0.4 s).
  if (!options_.partial && !rest_scan && fine_kept) {
    t0 = Now();
    int refit_iterations = 0;
    if (!stopper_.Check()) {
      Matches matches;
      SYMSCAPE_RETURN_IF_ERROR(StepRegistration(dead_zone_m, &V, &matches));
      if (!stopper_.Check()) {
        pose_ = FitPoseWithFaceShapes(model_, S_, V, pose_, kRefitPoseIterations,
                                      kRefitDifferencedIterations);
        UpdatePose();
        Synthesize();
        refit_iterations = 1;
        Progress("refit", 1, matches.mean_distance_m);
      }
    }
    summary.stages.push_back({"refit", refit_iterations, Now() - t0});
  }

  // --- registration
  if (options_.return_registration) {
    t0 = Now();
    int reg_iterations = 0;
    if (!stopper_.stopped()) {
      Matches matches;
      SYMSCAPE_RETURN_IF_ERROR(StepRegistration(dead_zone_m, &V, &matches));
      reg_iterations = 1;
      Progress("registration", 1, matches.mean_distance_m);
    }
    summary.stages.push_back({"registration", reg_iterations, Now() - t0});
  }

  // --- summary statistics on the final model mesh.
  {
    Matches matches;
    SYMSCAPE_RETURN_IF_ERROR(Correspond(mesh_, kStatsScanPoints,
                                        options_.partial ? 0 : kStatsModelPoints,
                                        std::numeric_limits<double>::infinity(), 0.0, &matches));
    std::vector<double> s2m, m2s;
    int outliers = 0;
    for (const ScanMatch& m : matches.scan_to_model) {
      s2m.push_back(m.surface.distance);
      if (m.surface.distance > 2.5 * scale) ++outliers;
    }
    for (const ModelMatch& m : matches.model_to_scan) m2s.push_back(m.distance);
    summary.scan_to_model = Stats(s2m);
    if (!options_.partial) summary.model_to_scan = Stats(m2s);
    summary.outlier_fraction = s2m.empty() ? 0.0 : static_cast<double>(outliers) / s2m.size();
  }

  if (stopper_.stopped()) {
    summary.termination = stopper_.reason();
  } else if ((fine_cap > 0 && fine_converged) || (fine_cap <= 0 && coarse_converged)) {
    summary.termination = Termination::kConverged;
  } else {
    summary.termination = Termination::kIterationLimit;
  }
  summary.message =
      absl::StrCat(TerminationName(summary.termination), " after ", used, " iterations (",
                   coarse_done, " coarse, ", fine_iterations, " fine)");

  // --- outputs: scan frame and units for the meshes; the neutral body in metres.
  result.shape = shape_;
  result.pose = pose_;
  result.mesh = ToScan(mesh_);
  if (options_.return_registration) result.registration = ToScan(V);
  Snapshot("final");
  SYMSCAPE_ASSIGN_OR_RETURN(result.neutral, model_.Synthesize(shape_, Pose::Rest(nb)));
  summary.seconds = Now() - start_;
  return result;
}

}  // namespace

absl::Status WarmFitCache(const BodyModel& model) {
  try {
    return internal::GetFitModelCache(model).status();
  } catch (const std::bad_alloc&) {
    return absl::ResourceExhaustedError("out of memory while preparing the model for fitting");
  } catch (const std::exception& e) {
    return absl::InternalError(
        absl::StrCat("unexpected exception while preparing the model for fitting: ", e.what()));
  }
}

absl::StatusOr<FitResult> Fit(const BodyModel& model, const PointCloud& scan,
                              const FitOptions& options) {
  try {
    const double start = Now();
    SYMSCAPE_RETURN_IF_ERROR(options.Validate(model));
    SYMSCAPE_RETURN_IF_ERROR(internal::ValidateScan(scan, options.max_points));
    SYMSCAPE_ASSIGN_OR_RETURN(std::shared_ptr<const internal::FitModelCache> cache,
                              internal::GetFitModelCache(model));
    Fitter fitter(model, options, std::move(cache), start);
    return fitter.Run(scan);
  } catch (const std::bad_alloc&) {
    return absl::ResourceExhaustedError("out of memory while fitting the scan");
  } catch (const std::exception& e) {
    return absl::InternalError(absl::StrCat("unexpected exception while fitting: ", e.what()));
  } catch (...) {
    return absl::InternalError("unexpected exception while fitting");
  }
}

}  // namespace symscape
