#include "internal/fit_planes.h"

#include <algorithm>
#include <cmath>
#include <numeric>
#include <random>
#include <vector>

#include <Eigen/Eigenvalues>
#include <Eigen/Geometry>

#include "internal/correspondence.h"
#include "internal/fit_align.h"

namespace symscape::internal {
namespace {

constexpr int kSample = 4000;                  // points the planes are searched over
constexpr int kHypotheses = 300;               // RANSAC hypotheses per plane
constexpr int kNeighbours = 12;                // a hypothesis's other two points are among these
constexpr double kInlierExtent = 1.0 / 100;    // inlier distance, as a fraction of the extent
constexpr double kMinShare = 0.03;             // of the sample on the plane
constexpr double kMinSpreadExtent = 1.0 / 10;  // smaller in-plane spread, fraction of the extent
constexpr double kMaxOtherSide = 0.10;         // of the points off the plane (+1% of all)
constexpr int kMaxPlanes = 4;
// A candidate is a plane when its points' noise sigma (1.4826 times their median distance, over
// the points within the inlier distance) is at most this fraction of that distance: points spread
// evenly over the band give 0.74, a plane with 2 mm of noise at a body's 1.7 m extent 0.12; slabs
// along the toy body's flat box faces 0.15 and more, the widest of them 0.20.
constexpr double kMaxThickness = 0.2;
constexpr double kNoiseBands = 3;              // removal band, in the plane's noise sigmas
constexpr double kMinBandExtent = 1.0 / 2000;  // the narrowest band, fraction of the extent
// Candidates looked at: one that is not clutter (a body's flattest stretch can hold more points
// than a small floor) is set aside and the search goes on without its points.
constexpr int kMaxCandidates = 10;
// Least-squares refinements of the best hypothesis, each on the points within this many inlier
// distances of the previous plane: a hypothesis from three nearby noisy points is tilted, and
// only its points near the seed are inliers at first.
constexpr double kRefineBands[] = {1, 0.5, 0.5};

// The plane through three points, when they span one.
bool PlaneThrough(const Eigen::Vector3d& a, const Eigen::Vector3d& b, const Eigen::Vector3d& c,
                  ScanPlane* plane) {
  const Eigen::Vector3d u = b - a, v = c - a;
  const Eigen::Vector3d n = u.cross(v);
  // Nearly collinear triples (an angle under about 6°) give a badly determined normal.
  if (!(n.norm() > 0.1 * u.norm() * v.norm())) return false;
  plane->normal = n.normalized();
  plane->offset = plane->normal.dot(a);
  return true;
}

// Centroid and principal axes of points (columns of `axes`, by descending variance).
void Principal(const std::vector<Eigen::Vector3d>& pts, Eigen::Vector3d* centre,
               Eigen::Vector3d* variances, Eigen::Matrix3d* axes) {
  Eigen::Vector3d mean = Eigen::Vector3d::Zero();
  for (const Eigen::Vector3d& p : pts) mean += p;
  mean /= static_cast<double>(pts.size());
  Eigen::Matrix3d cov = Eigen::Matrix3d::Zero();
  for (const Eigen::Vector3d& p : pts) cov += (p - mean) * (p - mean).transpose();
  cov /= static_cast<double>(pts.size());
  const Eigen::SelfAdjointEigenSolver<Eigen::Matrix3d> eig(cov);
  *centre = mean;
  for (int k = 0; k < 3; ++k) {
    (*variances)[k] = std::max(0.0, eig.eigenvalues()[2 - k]);
    axes->col(k) = eig.eigenvectors().col(2 - k);
  }
}

}  // namespace

ClutterPlanes FindClutterPlanes(const Vertices& points) {
  ClutterPlanes out;
  const int n = static_cast<int>(points.rows());
  const auto keep_all = [&] {
    out.kept.resize(n);
    std::iota(out.kept.begin(), out.kept.end(), 0);
    return out;
  };
  if (n < 3) return keep_all();
  out.extent = RobustExtent(points);
  const double extent = out.extent;
  if (!(extent > 0) || !std::isfinite(extent)) return keep_all();
  const double tol = kInlierExtent * extent;

  std::vector<int> order(n);
  std::iota(order.begin(), order.end(), 0);
  std::mt19937 rng(11);
  std::shuffle(order.begin(), order.end(), rng);
  const int m = std::min(n, kSample);
  Vertices sample(m, 3);
  for (int i = 0; i < m; ++i) sample.row(i) = points.row(order[i]);
  std::vector<Eigen::Vector3d> pts(m);
  for (int i = 0; i < m; ++i) pts[i] = sample.row(i).transpose();

  PointIndex index;
  if (!index.Build(sample).ok()) return keep_all();
  const int k = std::min(kNeighbours + 1, m);
  std::vector<int> neighbours;
  std::vector<double> unused;
  index.KNearest(sample, nullptr, k, 1, &neighbours, &unused);

  std::vector<char> alive(m, 1);  // not on a plane found or a candidate set aside
  for (int p = 0; p < kMaxCandidates && static_cast<int>(out.planes.size()) < kMaxPlanes; ++p) {
    std::vector<int> live;
    for (int i = 0; i < m; ++i) {
      if (alive[i]) live.push_back(i);
    }
    if (live.size() < 3 || static_cast<double>(live.size()) < kMinShare * m) break;
    // A hypothesis scores the points within a quarter of the inlier distance, less a third of
    // those in the rest of the band: points spread evenly across it (a slab through a body, a
    // slanted or curved surface) score about nothing, a plane's points all count.
    const auto score = [&](const ScanPlane& plane) {
      int inner = 0, outer = 0;
      for (int i : live) {
        const double d = std::abs(plane.Distance(pts[i]));
        inner += d < 0.25 * tol;
        outer += d >= 0.25 * tol && d < tol;
      }
      return inner - outer / 3.0;
    };
    std::uniform_int_distribution<size_t> pick_live(0, live.size() - 1);
    std::uniform_int_distribution<int> pick_neighbour(1, k - 1);
    ScanPlane best;
    double best_score = 0;
    for (int h = 0; h < kHypotheses; ++h) {
      const int seed = live[pick_live(rng)];
      const int a = neighbours[static_cast<size_t>(seed) * k + pick_neighbour(rng)];
      const int b = neighbours[static_cast<size_t>(seed) * k + pick_neighbour(rng)];
      if (a < 0 || b < 0 || a == b || !alive[a] || !alive[b]) continue;
      ScanPlane plane;
      if (!PlaneThrough(pts[seed], pts[a], pts[b], &plane)) continue;
      const double c = score(plane);
      if (c > best_score) {
        best_score = c;
        best = plane;
      }
    }
    if (best_score < 3) break;

    // Least squares on the points within a band of the plane, then their thickness.
    Eigen::Vector3d variances = Eigen::Vector3d::Zero();
    double sigma = 0;
    std::vector<Eigen::Vector3d> on;
    const auto gather = [&](double band) {
      on.clear();
      for (int i : live) {
        if (std::abs(best.Distance(pts[i])) < band) on.push_back(pts[i]);
      }
      if (on.size() < 3) return false;
      std::vector<double> dist;
      for (const Eigen::Vector3d& x : on) dist.push_back(std::abs(best.Distance(x)));
      std::nth_element(dist.begin(), dist.begin() + dist.size() / 2, dist.end());
      sigma = 1.4826 * dist[dist.size() / 2];
      return true;
    };
    const auto refine = [&](double band) {
      if (!gather(band)) return false;
      Eigen::Vector3d centre;
      Eigen::Matrix3d axes;
      Principal(on, &centre, &variances, &axes);
      best.normal = axes.col(2);
      best.offset = best.normal.dot(centre);
      return gather(band);
    };
    bool refined = true;
    for (const double bands : kRefineBands) refined = refined && refine(bands * tol);
    // The thickness is measured over the whole inlier distance.
    refined = refined && gather(tol);
    // The largest candidate left is too small: so are the others.
    if (!refined || static_cast<double>(on.size()) < kMinShare * m) break;
    // A plane's points lie within the scanner's noise of it; a slab through a curved or slanted
    // surface fills the band evenly (sigma near 0.74 tol).
    bool clutter = sigma <= kMaxThickness * tol;
    if (clutter) {
      // Its band: kNoiseBands sigmas (at least kMinBandExtent of the extent, at most the
      // inlier distance), so that little of the body where it meets the plane (the feet on a
      // floor) goes with it; refined once more on the points within it.
      best.band = std::clamp(kNoiseBands * sigma, kMinBandExtent * extent, tol);
      clutter = refine(best.band);
      best.band = std::clamp(kNoiseBands * sigma, kMinBandExtent * extent, tol);
    }
    if (clutter) {
      // The sides are counted beyond two bands, clear of the plane's own noise.
      int above = 0, below = 0;
      for (int i = 0; i < m; ++i) {
        const double d = best.Distance(pts[i]);
        if (d >= 2 * best.band) ++above;
        if (d <= -2 * best.band) ++below;
      }
      if (below > above) {
        best.normal = -best.normal;
        best.offset = -best.offset;
        std::swap(above, below);
      }
      clutter = static_cast<double>(on.size()) >= kMinShare * m &&
                std::sqrt(variances[1]) >= kMinSpreadExtent * extent &&
                below <= kMaxOtherSide * (above + below) + 0.01 * m;
    }
    if (clutter) out.planes.push_back(best);
    for (int i : live) {
      if (std::abs(best.Distance(pts[i])) < (clutter ? best.band : tol)) alive[i] = 0;
    }
  }

  for (int i = 0; i < n; ++i) {
    const Eigen::Vector3d x = points.row(i).transpose();
    bool on_plane = false;
    for (const ScanPlane& plane : out.planes) {
      on_plane = on_plane || std::abs(plane.Distance(x)) < plane.band;
    }
    if (!on_plane) out.kept.push_back(i);
  }
  return out;
}

}  // namespace symscape::internal
