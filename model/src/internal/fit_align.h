// Scan normalisation for the fit: validation, unit detection and the automatic initial alignment
// (up axis, facing, placement) by a small search over candidate orientations, each scored by a
// coarse similarity ICP against the model's mean body.
#ifndef SYMSCAPE_INTERNAL_FIT_ALIGN_H_
#define SYMSCAPE_INTERNAL_FIT_ALIGN_H_

#include <functional>
#include <vector>

#include <Eigen/Core>

#include "absl/status/status.h"
#include "absl/status/statusor.h"
#include "internal/correspondence.h"
#include "symscape/fit.h"
#include "symscape/point_cloud.h"

namespace symscape::internal {

inline constexpr int kMinScanPoints = 50;
inline constexpr double kMinBodySizeM = 0.4;
inline constexpr double kMaxBodySizeM = 3.0;

// InvalidArgument naming the problem: too few points, a non-finite coordinate or normal, normals
// not one per point, all points identical, collinear or coplanar. ResourceExhausted above
// max_points.
absl::Status ValidateScan(const PointCloud& scan, int max_points);

// The largest spread of the points along their principal axes (1st to 99th percentile), in their
// own units: a standing body's height.
double RobustExtent(const Vertices& points);

// Metres per scan unit. For Units::kAuto the unit (m, cm, mm) that makes the scan's robust
// extent a body of kMinBodySizeM..kMaxBodySizeM; for a given unit, InvalidArgument when the
// body would be absurdly small or large. `used` receives the unit.
absl::StatusOr<double> ResolveUnits(const Vertices& points, Units requested, Units* used);
// The same from the points' RobustExtent, when it is known.
absl::StatusOr<double> ResolveUnits(double extent, Units requested, Units* used);

// x_model = R x_metric + t (x_metric: scan points converted to metres, scan axes).
struct Alignment {
  Eigen::Matrix3d rotation = Eigen::Matrix3d::Identity();
  Eigen::Vector3d translation = Eigen::Vector3d::Zero();
  double score_m = 0;  // truncated mean distance after the rigid ICP
  int reference = -1;  // FindPosedAlignment: index of the posed reference; -1 the rest pose
  // The fit starts from the mirror image of the reference's library pose (its mirror check).
  bool mirrored = false;
};
struct AlignmentSearch {
  // Distinct orientations (more than 30° apart), best score first; never empty.
  std::vector<Alignment> finalists;
  int candidates = 0;  // orientations tried
  int iterations = 0;  // ICP iterations over all candidates
};

// A reference body of the orientation search, prepared once per model (fit_model_cache.h): its
// points in the model frame, their KD-tree, where a candidate puts the scan's centre, and (posed
// references) the principal axes and the rotation-invariant descriptor.
struct AlignReference {
  Vertices points;
  PointIndex index;  // over points
  Eigen::Vector3d centre = Eigen::Vector3d::Zero();
  Eigen::Vector3d variances = Eigen::Vector3d::Zero();  // principal variances, descending
  Eigen::Matrix3d axes = Eigen::Matrix3d::Identity();   // principal axes (columns)
  std::vector<double> histogram;                        // radial distribution of the points
};
struct AlignReferences {
  // The mean body in the rest pose, subsampled to about 2000 vertices; centre: the centroid of
  // all its vertices (axes and histogram are not used).
  AlignReference rest;
  // The mean body posed (the pose library, then rest) at fixed area-weighted surface samples.
  std::vector<AlignReference> posed;
};
// Prepares the references from the mean body at rest (all vertices) and the posed bodies (moved
// into the references' points). InvalidArgument for an empty body.
absl::Status PrepareAlignReferences(const Vertices& rest_mesh, std::vector<Vertices> posed,
                                    AlignReferences* out);

struct AlignInputs {
  const Vertices* scan = nullptr;          // metres, scan axes
  const PointIndex* scan_index = nullptr;  // over *scan
  const AlignReferences* references = nullptr;
  UpAxis up_hint = UpAxis::kAuto;
  bool partial = false;
  int num_threads = 1;
  std::function<bool()> should_stop;  // may be empty
};
// The search against the rest-pose reference.
absl::StatusOr<AlignmentSearch> FindAlignment(const AlignInputs& in);

// The same search against the posed references (`in.references->posed`). A posed body's principal
// axes are not a standing one's: the candidate orientations map the scan's long axes onto each
// reference's own principal axes. References are first ranked by a rotation-invariant descriptor
// (the distribution of distances from the centroid) and only the `keep_references` closest are
// searched; the best `finalists` orientations over all of them get the longer ICP. Scores are
// comparable with FindAlignment's; Alignment::reference is the posed reference's index. Empty
// when there are no posed references. `skip_references`: the closest this many (doubled for a
// single view, like keep_references) are left out, for a wider search after a first one over
// them; empty when none are left. `only_reference` >= 0: that reference alone is searched (no
// ranking; keep_references and skip_references are not used).
absl::StatusOr<AlignmentSearch> FindPosedAlignment(const AlignInputs& in, int keep_references,
                                                   int finalists, int skip_references = 0,
                                                   int only_reference = -1);

// How much of a full scan the rest pose leaves unexplained. From each of `rest` (FindAlignment's
// finalists), a similarity ICP against the rest body at the posed references' area-weighted
// surface samples (their last reference is the rest pose; the scale takes out the body's size),
// then the fraction of (sampled) scan points farther than 5 cm from the body and the fraction of
// the body's samples farther than 5 cm from the scan. A posed limb leaves both: its scan points
// off the rest body and the rest body's limb off the scan. The orientation with the smallest sum
// is reported.
struct RestCoverage {
  double scan_far = 1;
  double body_far = 1;
  int iterations = 0;  // ICP iterations
};
// InvalidArgument without posed references or with `rest` empty.
absl::StatusOr<RestCoverage> MeasureRestCoverage(const AlignInputs& in,
                                                 const std::vector<Alignment>& rest);

// The scan axis (with sign) closest to `direction` (scan frame).
UpAxis NearestAxis(const Eigen::Vector3d& direction);

}  // namespace symscape::internal

#endif  // SYMSCAPE_INTERNAL_FIT_ALIGN_H_
