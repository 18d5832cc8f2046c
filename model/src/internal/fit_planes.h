// Floors and walls in a scan: large planes beside the body, found before the fit and left out of
// it. A body scanner's cloud often holds the platform or floor the subject stands on and a wall
// behind them; fitted as body surface, they pull the up axis, the placement and the limbs (the
// benchmark's posed scans with a floor of 20% of their points: median M_abs 22.9 mm against 6.8).
#ifndef SYMSCAPE_INTERNAL_FIT_PLANES_H_
#define SYMSCAPE_INTERNAL_FIT_PLANES_H_

#include <vector>

#include <Eigen/Core>

#include "symscape/types.h"

namespace symscape::internal {

// A plane n·x = offset (n of unit length, towards the side the rest of the scan is on), in the
// scan's units, and the distance from it within which a point is on it.
struct ScanPlane {
  Eigen::Vector3d normal = Eigen::Vector3d::UnitY();
  double offset = 0;
  double band = 0;
  double Distance(const Eigen::Vector3d& x) const { return normal.dot(x) - offset; }
};

// What FindClutterPlanes decided: the planes it found, and every point that is not on one.
struct ClutterPlanes {
  std::vector<ScanPlane> planes;
  std::vector<int> kept;  // rows of the scan off every plane, ascending
  double extent = 0;      // RobustExtent of all the points (0 for fewer than 3)
};

// Finds planes that are clutter, not body. Thresholds are fractions of the cloud's robust extent
// E (RobustExtent; a standing body's height), so that any unit works. Candidates come from RANSAC
// over a fixed sample: each hypothesis is the plane through a sample point and two of its nearest
// neighbours, scored by the points within E / 400 of it less a third of those from there to the
// inlier distance E / 100 (an even spread scores nothing), and the best is refined by least
// squares. A candidate is clutter when all of these hold:
// - it is thin: its points' noise sigma (1.4826 times their median distance, within E / 100) is
//   at most a fifth of the inlier distance;
// - at least 3% of the sample lies on it;
// - its points spread across it: their smaller principal spread within the plane is at least
//   E / 10 (a floor around the feet or a wall; not a body's back or chest, whose flattest
//   stretches are narrower);
// - the points off it are almost all on one side (at most 10% of them, plus 1% of the sample, on
//   the other, counted beyond two bands).
// Up to 4 planes, best-scoring first; a candidate that is not clutter is set aside and the search
// goes on without its points (10 candidates at most). A plane's band is three of its noise sigmas,
// between E / 2000 and the inlier distance; every point within the band of a plane found is
// dropped. Deterministic. `points` must be finite and have at least 3 rows (ValidateScan).
ClutterPlanes FindClutterPlanes(const Vertices& points);

}  // namespace symscape::internal

#endif  // SYMSCAPE_INTERNAL_FIT_PLANES_H_
