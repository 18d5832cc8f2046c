#include "internal/fit_align.h"

#include <algorithm>
#include <cmath>
#include <numeric>
#include <random>
#include <utility>
#include <vector>

#include <Eigen/Eigenvalues>
#include <Eigen/Geometry>
#include <Eigen/SVD>

#include "absl/strings/str_cat.h"
#include "symscape/status_macros.h"

namespace symscape::internal {
namespace {

double Percentile(std::vector<double> v, double q) {
  if (v.empty()) return 0;
  const size_t k = std::min(v.size() - 1, static_cast<size_t>(q * (v.size() - 1) + 0.5));
  std::nth_element(v.begin(), v.begin() + k, v.end());
  return v[k];
}

Eigen::Vector3d CoordinateMedian(const Vertices& p) {
  Eigen::Vector3d m;
  for (int k = 0; k < 3; ++k) {
    std::vector<double> c(p.col(k).data(), p.col(k).data() + p.rows());
    m[k] = Percentile(std::move(c), 0.5);
  }
  return m;
}

// Principal axes of the points around their median, after dropping the farthest 5% (outliers).
struct Principal {
  Eigen::Vector3d centre;
  Eigen::Vector3d variances;  // descending
  Eigen::Matrix3d axes;       // columns, right-handed
};

Principal PrincipalAxes(const Vertices& p) {
  Principal out;
  out.centre = CoordinateMedian(p);
  std::vector<double> r(p.rows());
  for (int i = 0; i < p.rows(); ++i) r[i] = (p.row(i).transpose() - out.centre).squaredNorm();
  const double cutoff = Percentile(r, 0.95);
  Eigen::Matrix3d cov = Eigen::Matrix3d::Zero();
  Eigen::Vector3d mean = Eigen::Vector3d::Zero();
  int n = 0;
  for (int i = 0; i < p.rows(); ++i) {
    if (r[i] > cutoff) continue;
    mean += p.row(i).transpose();
    ++n;
  }
  mean /= std::max(n, 1);
  for (int i = 0; i < p.rows(); ++i) {
    if (r[i] > cutoff) continue;
    const Eigen::Vector3d d = p.row(i).transpose() - mean;
    cov += d * d.transpose();
  }
  cov /= std::max(n, 1);
  out.centre = mean;
  Eigen::SelfAdjointEigenSolver<Eigen::Matrix3d> eig(cov);
  for (int k = 0; k < 3; ++k) {
    out.variances[k] = std::max(0.0, eig.eigenvalues()[2 - k]);
    out.axes.col(k) = eig.eigenvectors().col(2 - k);
  }
  if (out.axes.determinant() < 0) out.axes.col(2) *= -1;
  return out;
}

// Largest extent along the principal axes between the 1st and 99th percentiles.

struct Similarity {
  double s = 1;
  Eigen::Matrix3d R = Eigen::Matrix3d::Identity();
  Eigen::Vector3d t = Eigen::Vector3d::Zero();
  Eigen::Vector3d Apply(const Eigen::Vector3d& x) const { return s * (R * x) + t; }
  Eigen::Vector3d Inverse(const Eigen::Vector3d& y) const { return R.transpose() * (y - t) / s; }
};

// Weighted Umeyama: the similarity (or rigid motion) taking xs onto ys.
void FitSimilarity(const std::vector<Eigen::Vector3d>& xs, const std::vector<Eigen::Vector3d>& ys,
                   const std::vector<double>& w, bool with_scale, Similarity* out) {
  double W = 0;
  Eigen::Vector3d mx = Eigen::Vector3d::Zero(), my = Eigen::Vector3d::Zero();
  for (size_t i = 0; i < xs.size(); ++i) {
    W += w[i];
    mx += w[i] * xs[i];
    my += w[i] * ys[i];
  }
  if (!(W > 0)) return;
  mx /= W;
  my /= W;
  Eigen::Matrix3d C = Eigen::Matrix3d::Zero();
  double var = 0;
  for (size_t i = 0; i < xs.size(); ++i) {
    C += w[i] * (ys[i] - my) * (xs[i] - mx).transpose();
    var += w[i] * (xs[i] - mx).squaredNorm();
  }
  C /= W;
  var /= W;
  Eigen::JacobiSVD<Eigen::Matrix3d> svd(C, Eigen::ComputeFullU | Eigen::ComputeFullV);
  Eigen::Vector3d sign(1, 1, 1);
  if (svd.matrixU().determinant() * svd.matrixV().determinant() < 0) sign[2] = -1;
  out->R = svd.matrixU() * sign.asDiagonal() * svd.matrixV().transpose();
  if (with_scale && var > 0) {
    out->s = std::clamp(svd.singularValues().dot(sign) / var, 0.8, 1.25);
  } else if (!with_scale) {
    out->s = 1;
  }
  out->t = my - out->s * (out->R * mx);
}

struct IcpSetup {
  const AlignInputs* in;
  const Vertices* ref_sub;       // reference vertices used
  const PointIndex* ref_index;   // over *ref_sub
  std::vector<int> scan_sample;  // scan rows
  std::vector<int> ref_sample;   // rows of *ref_sub
};

// How RunIcp matches: the scan points the reference's points are matched to, and their index (the
// whole scan when null, or a subsample of it), and PointIndex::NearestFrom's approximation.
struct IcpMatching {
  const Vertices* back_points = nullptr;
  const PointIndex* back_index = nullptr;
  float approximation = 0;
};

// An ICP setup against one reference, with the scan's and the reference's rows in one fixed
// shuffled order (seed 12345: scan rows first, then the reference's), so the same scan always
// gets the same samples.
IcpSetup MakeIcpSetup(const AlignInputs& in, const AlignReference& ref) {
  IcpSetup setup;
  setup.in = &in;
  setup.ref_sub = &ref.points;
  setup.ref_index = &ref.index;
  std::mt19937 rng(12345);
  setup.scan_sample.resize(in.scan->rows());
  std::iota(setup.scan_sample.begin(), setup.scan_sample.end(), 0);
  std::shuffle(setup.scan_sample.begin(), setup.scan_sample.end(), rng);
  setup.ref_sample.resize(ref.points.rows());
  std::iota(setup.ref_sample.begin(), setup.ref_sample.end(), 0);
  std::shuffle(setup.ref_sample.begin(), setup.ref_sample.end(), rng);
  return setup;
}

// Runs `iterations` ICP steps from `sim`; returns the truncated mean distance (both directions
// for full scans).
double RunIcp(const IcpSetup& setup, int iterations, int sample_size, bool with_scale,
              Similarity* sim, const IcpMatching& matching = {}) {
  const AlignInputs& in = *setup.in;
  const int ns = std::min<int>(sample_size, setup.scan_sample.size());
  const int nm = in.partial ? 0 : std::min<int>(sample_size, setup.ref_sample.size());
  const std::vector<int> scan_rows(setup.scan_sample.begin(), setup.scan_sample.begin() + ns);
  const std::vector<int> ref_rows(setup.ref_sample.begin(), setup.ref_sample.begin() + nm);
  constexpr double kTruncation = 0.08;
  double score = 0;
  Vertices moved(ns, 3), ref_in_scan(nm, 3);
  // Each pass starts its searches from the previous pass's nearest points (the transform moves
  // little between passes): the same nearest points, found in fewer steps.
  std::vector<int> idx, idx_back, hints;
  std::vector<double> d2;
  for (int it = 0; it <= iterations; ++it) {
    for (int i = 0; i < ns; ++i) moved.row(i) = sim->Apply(in.scan->row(scan_rows[i]).transpose());
    hints.swap(idx);
    // The last pass only scores, and the score truncates every distance at kTruncation: points
    // farther than that need not be found.
    const bool last = it == iterations;
    setup.ref_index->NearestFrom(moved, nullptr, hints, in.num_threads, &idx, &d2,
                                 matching.approximation, last ? kTruncation : 0);
    std::vector<Eigen::Vector3d> xs, ys;
    std::vector<double> w;
    const double sigma = std::max(0.025, 0.15 * std::pow(0.7, it));
    double sum_s = 0;
    for (int i = 0; i < ns; ++i) {
      const double d = std::sqrt(d2[i]);
      sum_s += std::min(d, kTruncation);
      if (last || idx[i] < 0) continue;
      xs.push_back(in.scan->row(scan_rows[i]).transpose());
      ys.push_back(setup.ref_sub->row(idx[i]).transpose());
      w.push_back(1.0 / (1.0 + (d / sigma) * (d / sigma)));
    }
    double sum_m = 0;
    if (nm > 0) {
      for (int j = 0; j < nm; ++j)
        ref_in_scan.row(j) = sim->Inverse(setup.ref_sub->row(ref_rows[j]).transpose());
      hints.swap(idx_back);
      const Vertices& back = matching.back_points != nullptr ? *matching.back_points : *in.scan;
      (matching.back_index != nullptr ? matching.back_index : in.scan_index)
          ->NearestFrom(ref_in_scan, nullptr, hints, in.num_threads, &idx_back, &d2,
                        matching.approximation, last ? kTruncation / sim->s : 0);
      for (int j = 0; j < nm; ++j) {
        const double d = sim->s * std::sqrt(d2[j]);
        sum_m += std::min(d, kTruncation);
        if (last || idx_back[j] < 0) continue;
        xs.push_back(back.row(idx_back[j]).transpose());
        ys.push_back(setup.ref_sub->row(ref_rows[j]).transpose());
        w.push_back(1.0 / (1.0 + (d / sigma) * (d / sigma)));
      }
    }
    score = sum_s / std::max(ns, 1) + (nm > 0 ? sum_m / nm : 0.0);
    if (!last) FitSimilarity(xs, ys, w, with_scale, sim);
  }
  return score;
}

// The body's size is the shape's business: drops the scale of `sim`, re-centres it on the scan's
// centre and refines it by a rigid ICP; the result's score is the rigid ICP's.
Alignment RigidFinalist(const IcpSetup& setup, const Eigen::Vector3d& centre, Similarity sim,
                        int* iterations) {
  sim.t = sim.Apply(centre) - sim.R * centre;
  sim.s = 1;
  Alignment a;
  a.score_m = RunIcp(setup, 3, 600, /*with_scale=*/false, &sim);
  *iterations += 3;
  a.rotation = sim.R;
  a.translation = sim.t;
  return a;
}

Eigen::Vector3d AxisVector(UpAxis a) {
  switch (a) {
    case UpAxis::kX:
      return Eigen::Vector3d::UnitX();
    case UpAxis::kY:
      return Eigen::Vector3d::UnitY();
    case UpAxis::kZ:
      return Eigen::Vector3d::UnitZ();
    case UpAxis::kMinusX:
      return -Eigen::Vector3d::UnitX();
    case UpAxis::kMinusY:
      return -Eigen::Vector3d::UnitY();
    case UpAxis::kMinusZ:
      return -Eigen::Vector3d::UnitZ();
    case UpAxis::kAuto:
      break;
  }
  return Eigen::Vector3d::UnitY();
}

// Candidate up directions (scan frame): the hint, or ± every principal axis that is long enough
// to be a body's height (a T-pose's arm span rivals its height; its depth never does).
std::vector<Eigen::Vector3d> UpCandidates(const Principal& pa, UpAxis hint) {
  std::vector<Eigen::Vector3d> ups;
  if (hint != UpAxis::kAuto) {
    ups.push_back(AxisVector(hint));
    return ups;
  }
  for (int k = 0; k < 3; ++k) {
    if (k > 0 && std::sqrt(pa.variances[k] / std::max(pa.variances[0], 1e-30)) < 0.45) continue;
    ups.push_back(pa.axes.col(k));
    ups.push_back(-pa.axes.col(k));
  }
  return ups;
}

struct Candidate {
  Similarity sim;
  double score = 0;
  int reference = -1;
};

// For every up direction, 8 facings about it. `frame` takes the model axes onto the reference's:
// the scan's up goes to frame's y, its main horizontal direction (and its 8 turns) to frame's x.
void AddCandidates(const Vertices& scan, const Principal& pa,
                   const std::vector<Eigen::Vector3d>& ups, const Eigen::Matrix3d& frame,
                   const Eigen::Vector3d& ref_centre, int reference,
                   std::vector<Candidate>* candidates) {
  constexpr int kYaws = 8;
  for (const Eigen::Vector3d& up : ups) {
    // Main horizontal direction: principal axis of the points projected onto the plane ⟂ up.
    const Eigen::Matrix3d P = Eigen::Matrix3d::Identity() - up * up.transpose();
    Eigen::Matrix3d cov = Eigen::Matrix3d::Zero();
    const int step = std::max<int>(1, static_cast<int>(scan.rows() / 5000));
    for (int i = 0; i < scan.rows(); i += step) {
      const Eigen::Vector3d d = P * (scan.row(i).transpose() - pa.centre);
      cov += d * d.transpose();
    }
    Eigen::SelfAdjointEigenSolver<Eigen::Matrix3d> eig(cov);
    Eigen::Vector3d h = P * eig.eigenvectors().col(2);
    if (h.norm() < 1e-9) h = up.unitOrthogonal();
    h.normalize();
    for (int k = 0; k < kYaws; ++k) {
      const Eigen::Vector3d hk = Eigen::AngleAxisd(2 * M_PI * k / kYaws, up) * h;
      Eigen::Matrix3d R;
      R.row(0) = hk.transpose();            // -> model x (left)
      R.row(1) = up.transpose();            // -> model y (up)
      R.row(2) = hk.cross(up).transpose();  // -> model z (forward)
      Candidate c;
      c.sim.R = frame * R;
      c.sim.t = ref_centre - c.sim.R * pa.centre;
      c.reference = reference;
      candidates->push_back(c);
    }
  }
}

// Candidates closer than this to an earlier one of the same reference are the same start (the
// facings are 45° apart).
constexpr double kDuplicateCandidateRad = 15.0 * M_PI / 180.0;

// Drops the candidates from `first` on that turn the scan within kDuplicateCandidateRad of an
// earlier one from `first` on (their translations follow from the rotation). When two of a body's
// principal axes are long (arms out, a wide stance), each long scan axis as up with its facings
// maps onto each long reference axis as y with its facings: the same orientations twice. The
// search then refined two copies of one (wrong) orientation per reference and never the right
// one (#87 of the second posed set: its own library pose's right orientation ranked 3rd and 4th
// of 64, as a pair, and the scan was fitted 180° off).
void DropDuplicateCandidates(size_t first, std::vector<Candidate>* candidates) {
  std::vector<Candidate>& c = *candidates;
  size_t kept = first;
  for (size_t i = first; i < c.size(); ++i) {
    bool duplicate = false;
    for (size_t j = first; j < kept && !duplicate; ++j) {
      duplicate =
          Eigen::AngleAxisd(c[j].sim.R.transpose() * c[i].sim.R).angle() < kDuplicateCandidateRad;
    }
    if (!duplicate) c[kept++] = c[i];
  }
  c.resize(kept);
}

// The posed search's first pass (every facing of every up candidate against every kept reference,
// some 500 ICPs for a standing full scan) only ranks one reference's orientations, 45° or more
// apart: on a full scan, two iterations on 100 points per direction tell them apart, and the best
// two of each reference are refined at length. A single view's ICP has only the scan-to-model
// half, a weaker signal (at half the cost already): it keeps three iterations on 150 points.
constexpr int kPosedCoarseIterations = 2;
constexpr int kPosedCoarsePoints = 100;
// Cost. Most of the search's KD-tree queries come from orientations that are far off, whose
// points are tens of centimetres from the other surface, and such a query visits a large part of
// the tree. So the first pass and the refinement of a full scan match the references' points to
// a fixed random subsample of this many scan points (spaced about 2 cm on a body), not to all of
// them, and the first pass's queries (a single view's too, which only match scan to reference)
// may return a point up to sqrt(1 + kPosedCoarseApproximation) times farther than the nearest. The
// finalists' ICP and their scores, which compare with the rest search's, use the whole scan and
// exact queries. On posed #87 of the second set (30 references searched) the search went from 11.7
// G to 5.2 G instructions, with the same start. Without the subsample in the refinement it was 6.0
// G; the posed sets' medians were 7.59 and 7.30 mm then (7.09 and 7.31 with it), each set still
// oriented 8/8.
constexpr int kPosedCoarseScanIndexPoints = 4000;
constexpr float kPosedCoarseApproximation = 3;
constexpr int kPartialPosedCoarseIterations = 3;
constexpr int kPartialPosedCoarsePoints = 150;

// Rotation-invariant summary of a body's pose: the distribution of the points' distances from
// their centroid, in units of the median distance (so that body size does not matter).
constexpr int kRadialBins = 24;
constexpr double kRadialMax = 3.0;
std::vector<double> RadialHistogram(const Vertices& p, int max_points) {
  std::vector<double> h(kRadialBins, 0.0);
  const int step = std::max<int>(1, static_cast<int>(p.rows() / std::max(1, max_points)));
  std::vector<int> rows;
  for (int i = 0; i < p.rows(); i += step) rows.push_back(i);
  Eigen::Vector3d c = Eigen::Vector3d::Zero();
  for (const int i : rows) c += p.row(i).transpose();
  c /= std::max<size_t>(1, rows.size());
  std::vector<double> r;
  r.reserve(rows.size());
  for (const int i : rows) r.push_back((p.row(i).transpose() - c).norm());
  const double median = std::max(1e-9, Percentile(r, 0.5));
  for (const double d : r) {
    const int bin =
        std::min(kRadialBins - 1, static_cast<int>(d / median / kRadialMax * kRadialBins));
    h[bin] += 1.0 / r.size();
  }
  return h;
}

}  // namespace

absl::Status ValidateScan(const PointCloud& scan, int max_points) {
  const Eigen::Index n = scan.points.rows();
  if (n > max_points) {
    return absl::ResourceExhaustedError(
        absl::StrCat("scan has ", n, " points, more than max_points = ", max_points));
  }
  if (n < kMinScanPoints) {
    return absl::InvalidArgumentError(absl::StrCat("scan has ", n, " points; at least ",
                                                   kMinScanPoints, " are needed to fit a body"));
  }
  for (Eigen::Index i = 0; i < n; ++i) {
    if (!scan.points.row(i).allFinite()) {
      return absl::InvalidArgumentError(
          absl::StrCat("scan point ", i, " has a non-finite coordinate (NaN or Inf)"));
    }
  }
  if (scan.normals.rows() != 0) {
    if (scan.normals.rows() != n) {
      return absl::InvalidArgumentError(
          absl::StrCat("scan has ", n, " points but ", scan.normals.rows(),
                       " normals; give one normal per point or none"));
    }
    for (Eigen::Index i = 0; i < n; ++i) {
      if (!scan.normals.row(i).allFinite()) {
        return absl::InvalidArgumentError(
            absl::StrCat("scan normal ", i, " has a non-finite component (NaN or Inf)"));
      }
    }
  }
  const Eigen::Vector3d lo = scan.points.colwise().minCoeff(),
                        hi = scan.points.colwise().maxCoeff();
  const double magnitude = std::max(lo.cwiseAbs().maxCoeff(), hi.cwiseAbs().maxCoeff());
  if ((hi - lo).maxCoeff() <= 1e-12 * std::max(1.0, magnitude)) {
    return absl::InvalidArgumentError("all scan points are identical");
  }
  const Eigen::RowVector3d mean = scan.points.colwise().mean();
  const Eigen::Matrix3d cov = (scan.points.rowwise() - mean).transpose() *
                              (scan.points.rowwise() - mean) / static_cast<double>(n);
  Eigen::SelfAdjointEigenSolver<Eigen::Matrix3d> eig(cov);
  const Eigen::Vector3d ev = eig.eigenvalues().cwiseMax(0.0);  // ascending
  if (ev[1] <= 1e-10 * ev[2]) return absl::InvalidArgumentError("scan points are collinear");
  if (ev[0] <= 1e-10 * ev[2]) {
    return absl::InvalidArgumentError("scan points are coplanar: a body scan needs depth");
  }
  return absl::OkStatus();
}

double RobustExtent(const Vertices& p) {
  const Principal pa = PrincipalAxes(p);
  double extent = 0;
  for (int k = 0; k < 3; ++k) {
    std::vector<double> proj(p.rows());
    for (int i = 0; i < p.rows(); ++i)
      proj[i] = (p.row(i).transpose() - pa.centre).dot(pa.axes.col(k));
    extent = std::max(extent, Percentile(proj, 0.99) - Percentile(proj, 0.01));
  }
  return extent;
}

absl::StatusOr<double> ResolveUnits(const Vertices& points, Units requested, Units* used) {
  return ResolveUnits(RobustExtent(points), requested, used);
}

absl::StatusOr<double> ResolveUnits(double extent, Units requested, Units* used) {
  struct Candidate {
    Units units;
    double metres;
    const char* name;
  };
  const Candidate candidates[] = {{Units::kMetres, 1.0, "m"},
                                  {Units::kCentimetres, 0.01, "cm"},
                                  {Units::kMillimetres, 0.001, "mm"}};
  if (requested == Units::kAuto) {
    for (const Candidate& c : candidates) {
      const double size = extent * c.metres;
      if (size >= kMinBodySizeM && size <= kMaxBodySizeM) {
        *used = c.units;
        return c.metres;
      }
    }
    return absl::InvalidArgumentError(
        absl::StrCat("scan spans ", extent,
                     " units, which is no human body in metres, centimetres or "
                     "millimetres (a body spans ",
                     kMinBodySizeM, " to ", kMaxBodySizeM, " m)"));
  }
  for (const Candidate& c : candidates) {
    if (c.units != requested) continue;
    const double size = extent * c.metres;
    if (size < kMinBodySizeM || size > kMaxBodySizeM) {
      return absl::InvalidArgumentError(absl::StrCat(
          "scan spans ", size, " m in units '", c.name, "': not a human body (expected ",
          kMinBodySizeM, " to ", kMaxBodySizeM, " m); check the units"));
    }
    *used = c.units;
    return c.metres;
  }
  return absl::InvalidArgumentError("units is not a known unit");
}

UpAxis NearestAxis(const Eigen::Vector3d& d) {
  Eigen::Index k = 0;
  d.cwiseAbs().maxCoeff(&k);
  const bool negative = d[k] < 0;
  switch (k) {
    case 0:
      return negative ? UpAxis::kMinusX : UpAxis::kX;
    case 1:
      return negative ? UpAxis::kMinusY : UpAxis::kY;
    default:
      return negative ? UpAxis::kMinusZ : UpAxis::kZ;
  }
}

absl::Status PrepareAlignReferences(const Vertices& rest_mesh, std::vector<Vertices> posed,
                                    AlignReferences* out) {
  if (rest_mesh.rows() == 0)
    return absl::InvalidArgumentError("the reference body has no vertices");
  // A rest subsample of at most ~2000 vertices keeps every ICP query cheap.
  const int stride = std::max<int>(1, static_cast<int>(rest_mesh.rows() / 2000));
  AlignReference& rest = out->rest;
  rest.points.resize((rest_mesh.rows() + stride - 1) / stride, 3);
  for (int i = 0, r = 0; i < rest_mesh.rows(); i += stride, ++r)
    rest.points.row(r) = rest_mesh.row(i);
  if (absl::Status s = rest.index.Build(rest.points); !s.ok()) return s;
  rest.centre = rest_mesh.colwise().mean().transpose();

  out->posed = std::vector<AlignReference>(posed.size());
  for (size_t k = 0; k < posed.size(); ++k) {
    AlignReference& ref = out->posed[k];
    if (posed[k].rows() == 0) {
      return absl::InvalidArgumentError(absl::StrCat("posed reference ", k, " has no points"));
    }
    ref.points = std::move(posed[k]);
    if (absl::Status s = ref.index.Build(ref.points); !s.ok()) return s;
    const Principal p = PrincipalAxes(ref.points);
    ref.centre = p.centre;
    ref.variances = p.variances;
    ref.axes = p.axes;
    ref.histogram = RadialHistogram(ref.points, 3000);
  }
  return absl::OkStatus();
}

absl::StatusOr<AlignmentSearch> FindAlignment(const AlignInputs& in) {
  if (in.references == nullptr) return absl::InternalError("FindAlignment: no references");
  const Vertices& scan = *in.scan;
  const AlignReference& ref = in.references->rest;

  const IcpSetup setup = MakeIcpSetup(in, ref);

  const Principal pa = PrincipalAxes(scan);
  const Eigen::Vector3d& ref_centre = ref.centre;

  const std::vector<Eigen::Vector3d> ups = UpCandidates(pa, in.up_hint);
  std::vector<Candidate> candidates;
  AddCandidates(scan, pa, ups, Eigen::Matrix3d::Identity(), ref_centre, -1, &candidates);

  AlignmentSearch out;
  out.candidates = static_cast<int>(candidates.size());
  // Coarse pass over every candidate, then a longer one over the best few.
  for (Candidate& c : candidates) {
    if (in.should_stop && in.should_stop()) break;
    c.score = RunIcp(setup, 3, 150, /*with_scale=*/true, &c.sim);
    out.iterations += 3;
  }
  std::sort(candidates.begin(), candidates.end(),
            [](const Candidate& a, const Candidate& b) { return a.score < b.score; });
  const int finalists = std::min<int>(4, candidates.size());
  for (int k = 0; k < finalists; ++k) {
    if (in.should_stop && in.should_stop()) break;
    candidates[k].score = RunIcp(setup, 8, 600, /*with_scale=*/true, &candidates[k].sim);
    out.iterations += 8;
  }
  std::sort(candidates.begin(), candidates.begin() + finalists,
            [](const Candidate& a, const Candidate& b) { return a.score < b.score; });
  for (int k = 0; k < finalists; ++k) {
    Similarity best = candidates[k].sim;
    bool distinct = true;
    for (const Alignment& a : out.finalists) {
      const double angle = Eigen::AngleAxisd(a.rotation.transpose() * best.R).angle();
      distinct = distinct && angle > M_PI / 6;
    }
    if (!distinct) continue;
    out.finalists.push_back(RigidFinalist(setup, pa.centre, best, &out.iterations));
  }
  std::sort(out.finalists.begin(), out.finalists.end(),
            [](const Alignment& a, const Alignment& b) { return a.score_m < b.score_m; });
  return out;
}

absl::StatusOr<RestCoverage> MeasureRestCoverage(const AlignInputs& in,
                                                 const std::vector<Alignment>& rest) {
  if (in.references == nullptr || in.references->posed.empty()) {
    return absl::InvalidArgumentError("MeasureRestCoverage: no rest body at surface samples");
  }
  if (rest.empty()) return absl::InvalidArgumentError("MeasureRestCoverage: no rest alignment");
  const Vertices& scan = *in.scan;
  const AlignReference& ref = in.references->posed.back();  // the rest pose
  const IcpSetup setup = MakeIcpSetup(in, ref);

  constexpr double kFarM = 0.05;
  constexpr int kCoverageScanPoints = 3000;
  const int ns = std::min<int>(kCoverageScanPoints, scan.rows());
  Vertices moved(ns, 3), back(ref.points.rows(), 3);
  std::vector<int> idx;
  std::vector<double> d2;
  RestCoverage out;
  for (const Alignment& a : rest) {
    if (in.should_stop && in.should_stop()) break;
    Similarity sim;
    sim.R = a.rotation;
    sim.t = a.translation;
    RunIcp(setup, 8, 600, /*with_scale=*/true, &sim);
    out.iterations += 8;
    for (int i = 0; i < ns; ++i)
      moved.row(i) = sim.Apply(scan.row(setup.scan_sample[i]).transpose());
    ref.index.Nearest(moved, nullptr, in.num_threads, &idx, &d2);
    const double scan_far =
        std::count_if(d2.begin(), d2.end(), [](double d) { return d > kFarM * kFarM; }) /
        static_cast<double>(std::max(ns, 1));
    for (int j = 0; j < ref.points.rows(); ++j)
      back.row(j) = sim.Inverse(ref.points.row(j).transpose());
    in.scan_index->Nearest(back, nullptr, in.num_threads, &idx, &d2);
    const double far_scan = kFarM / sim.s;  // the scan's metres are the model's over s
    const double body_far =
        std::count_if(d2.begin(), d2.end(), [&](double d) { return d > far_scan * far_scan; }) /
        static_cast<double>(std::max<Eigen::Index>(back.rows(), 1));
    if (scan_far + body_far < out.scan_far + out.body_far) {
      out.scan_far = scan_far;
      out.body_far = body_far;
    }
  }
  return out;
}

absl::StatusOr<AlignmentSearch> FindPosedAlignment(const AlignInputs& in, int keep_references,
                                                   int finalists, int skip_references,
                                                   int only_reference) {
  AlignmentSearch out;
  if (in.references == nullptr) return absl::InternalError("FindPosedAlignment: no references");
  const std::vector<AlignReference>& references = in.references->posed;
  if (references.empty()) return out;
  const Vertices& scan = *in.scan;
  const Principal pa = PrincipalAxes(scan);
  const std::vector<Eigen::Vector3d> ups = UpCandidates(pa, in.up_hint);

  // Rank the references by how far their radial distribution is from the scan's (L1). A single
  // view sees about half of the body, from a centroid pulled towards the camera: its
  // distribution is only a rough guide, so more references are kept.
  const std::vector<double> scan_hist = RadialHistogram(scan, 3000);
  std::vector<std::pair<double, int>> ranked;
  for (size_t r = 0; r < references.size(); ++r) {
    const std::vector<double>& h = references[r].histogram;
    double d = 0;
    for (int k = 0; k < kRadialBins; ++k) d += std::abs(h[k] - scan_hist[k]);
    ranked.push_back({d, static_cast<int>(r)});
  }
  std::sort(ranked.begin(), ranked.end());
  if (only_reference >= 0) {
    if (only_reference >= static_cast<int>(references.size())) {
      return absl::InvalidArgumentError(
          absl::StrCat("FindPosedAlignment: no posed reference ", only_reference));
    }
    ranked.assign(1, {0.0, only_reference});
    skip_references = 0;
    keep_references = 1;
  }
  const int skip = in.partial ? 2 * skip_references : skip_references;
  ranked.erase(ranked.begin(),
               ranked.begin() + std::clamp<int>(skip, 0, static_cast<int>(ranked.size())));
  if (ranked.empty()) return out;
  const int keep =
      std::min<int>(ranked.size(), std::max(1, in.partial ? 2 * keep_references : keep_references));

  std::mt19937 rng(12345);
  std::vector<int> scan_sample(scan.rows());
  std::iota(scan_sample.begin(), scan_sample.end(), 0);
  std::shuffle(scan_sample.begin(), scan_sample.end(), rng);

  const int coarse_iterations = in.partial ? kPartialPosedCoarseIterations : kPosedCoarseIterations;
  const int coarse_points = in.partial ? kPartialPosedCoarsePoints : kPosedCoarsePoints;
  Vertices coarse_scan;
  PointIndex coarse_scan_index;
  const bool subsampled = !in.partial && scan.rows() > kPosedCoarseScanIndexPoints;
  if (subsampled) {
    coarse_scan.resize(kPosedCoarseScanIndexPoints, 3);
    for (int i = 0; i < kPosedCoarseScanIndexPoints; ++i)
      coarse_scan.row(i) = scan.row(scan_sample[i]);
    SYMSCAPE_RETURN_IF_ERROR(coarse_scan_index.Build(coarse_scan));
  }
  // The first pass's matching and the refinement's.
  IcpMatching refine_matching;
  if (subsampled) {
    refine_matching.back_points = &coarse_scan;
    refine_matching.back_index = &coarse_scan_index;
  }
  IcpMatching coarse_matching = refine_matching;
  coarse_matching.approximation = kPosedCoarseApproximation;
  std::vector<IcpSetup> setups(keep);
  std::vector<Candidate> candidates;
  for (int k = 0; k < keep; ++k) {
    const AlignReference& ref = references[ranked[k].second];
    IcpSetup& setup = setups[k];
    setup.in = &in;
    setup.ref_sub = &ref.points;
    setup.ref_index = &ref.index;
    setup.scan_sample = scan_sample;
    setup.ref_sample.resize(ref.points.rows());
    std::iota(setup.ref_sample.begin(), setup.ref_sample.end(), 0);
    std::shuffle(setup.ref_sample.begin(), setup.ref_sample.end(), rng);
    // The reference's own frames: each of its principal axes long enough to be the one the
    // scan's up candidates stand for (the same test as UpCandidates) plays the rest body's y; the
    // facings about it are all tried, so which perpendicular plays x does not matter.
    const size_t first = candidates.size();
    for (int axis = 0; axis < 3; ++axis) {
      if (axis > 0 && std::sqrt(ref.variances[axis] / std::max(ref.variances[0], 1e-30)) < 0.45)
        continue;
      Eigen::Matrix3d frame;
      frame.col(0) = ref.axes.col((axis + 1) % 3);
      frame.col(1) = ref.axes.col(axis);
      frame.col(2) = frame.col(0).cross(frame.col(1));
      AddCandidates(scan, pa, ups, frame, ref.centre, k, &candidates);
    }
    DropDuplicateCandidates(first, &candidates);
    for (size_t c = first; c < candidates.size(); ++c) {
      if (in.should_stop && in.should_stop()) break;
      candidates[c].score = RunIcp(setup, coarse_iterations, coarse_points, /*with_scale=*/true,
                                   &candidates[c].sim, coarse_matching);
      out.iterations += coarse_iterations;
    }
  }
  out.candidates = static_cast<int>(candidates.size());
  // Two short ICP iterations rank a reference's own orientations well enough, but not one
  // reference's against another's: every searched reference has its best two refined.
  std::stable_sort(
      candidates.begin(), candidates.end(), [](const Candidate& a, const Candidate& b) {
        return a.reference != b.reference ? a.reference < b.reference : a.score < b.score;
      });
  std::vector<Candidate> refined;
  for (size_t c = 0; c < candidates.size(); ++c) {
    if (c >= 2 && candidates[c - 2].reference == candidates[c].reference) continue;
    if (in.should_stop && in.should_stop()) break;
    Candidate r = candidates[c];
    r.score = RunIcp(setups[r.reference], 6, 400, /*with_scale=*/true, &r.sim, refine_matching);
    out.iterations += 6;
    refined.push_back(r);
  }
  std::sort(refined.begin(), refined.end(),
            [](const Candidate& a, const Candidate& b) { return a.score < b.score; });
  const int n = std::min<int>(finalists, refined.size());
  for (int k = 0; k < n; ++k) {
    if (in.should_stop && in.should_stop()) break;
    Candidate& c = refined[k];
    const IcpSetup& setup = setups[c.reference];
    RunIcp(setup, 4, 600, /*with_scale=*/true, &c.sim);
    out.iterations += 4;
    // As in FindAlignment, so that its score compares with FindAlignment's.
    Alignment a = RigidFinalist(setup, pa.centre, c.sim, &out.iterations);
    a.reference = ranked[c.reference].second;
    bool distinct = true;
    for (const Alignment& f : out.finalists) {
      distinct =
          distinct && (f.reference != a.reference ||
                       Eigen::AngleAxisd(f.rotation.transpose() * a.rotation).angle() > M_PI / 6);
    }
    if (distinct) out.finalists.push_back(a);
  }
  std::sort(out.finalists.begin(), out.finalists.end(),
            [](const Alignment& a, const Alignment& b) { return a.score_m < b.score_m; });
  return out;
}

}  // namespace symscape::internal
