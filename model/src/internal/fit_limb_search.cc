#include "internal/fit_limb_search.h"

#include <algorithm>
#include <cmath>
#include <iterator>
#include <limits>
#include <memory>
#include <numeric>
#include <vector>

#include <Eigen/Geometry>

namespace symscape::internal {
namespace {

constexpr int kSphereCandidates = 48;  // ~30° apart
constexpr double kRefineAnglesRad[] = {14 * M_PI / 180, 7 * M_PI / 180};
constexpr int kRefineDirections = 8;       // around the best direction, per refinement angle
constexpr double kTruncationM = 0.08;      // a point this far off counts as unexplained
constexpr int kScoreScanPoints = 4000;     // prefix of the scan order scored
constexpr int kMaxLocalScanPoints = 1200;  // of those, within reach of the joint
constexpr int kMaxMovingVertices = 250;
constexpr int kMaxFixedVertices = 4000;
constexpr double kReachMarginM = 0.05;
constexpr int kMinLocalScanPoints = 20;
// Scan points this close to the rest of the body are its own: a moved limb lying on them (an arm
// folded back onto its upper arm, a leg moved onto the other leg) explains nothing new, so the
// limb's mesh-to-scan term measures only the distance to the points the rest of the body leaves.
constexpr double kClaimedM = 0.03;
// The top part of a two-part chain (upper arm + forearm, thigh + shin) is scored with the best of
// these bends of its child for every direction it is tried in: swung whole, a bent arm cannot be
// laid onto a straight one (the forearm folded back keeps the limb short wherever it points).
constexpr int kBendDirections = 10;
// A part leaves where it is only for a clearly better place. A limb near its place gains a
// millimetre or two by snapping to the nearest candidate, which the articulated fit gives back
// (and a twist it may lose); a limb in the wrong place gains centimetres.
constexpr double kMinGainM = 0.003;
// A transplanted limb is tried swung about its top joint to these angles from the library's
// direction, kRingDirections around each (the library's nearest poses are 20-30° off a posed
// scan's; without the rings no library limb scored better than fight01's lost arm), then the
// best on the finer ring.
constexpr double kRingAnglesRad[] = {15 * M_PI / 180, 30 * M_PI / 180};
constexpr double kTransplantRefineRad[] = {7 * M_PI / 180};
constexpr int kRingDirections = 8;
// The first pass over every transplant placement, and over every direction and bend of a chain
// (SearchLimbs with chains), scores this many moving vertices against this many scan points
// (about a fifteenth of the full count's cost); this many of its best are scored on all of them.
constexpr int kCoarseMovingVertices = 80;
constexpr int kCoarseLocalScanPoints = 300;
constexpr size_t kTransplantFinalists = 8;
// Library limbs whose parts' local rotations are all this close are one candidate.
constexpr double kSameLimbRad = 10 * M_PI / 180;

std::vector<std::vector<int>> Children(const PartTree& tree) {
  std::vector<std::vector<int>> children(tree.size());
  for (int b = 0; b < tree.size(); ++b) {
    if (tree.parent[b] >= 0) children[tree.parent[b]].push_back(b);
  }
  return children;
}

// Every k-th row of `rows`, at most `cap` of them.
std::vector<int> Thin(const std::vector<int>& rows, int cap) {
  if (static_cast<int>(rows.size()) <= cap) return rows;
  const double step = static_cast<double>(rows.size()) / cap;
  std::vector<int> out;
  out.reserve(cap);
  for (int k = 0; k < cap; ++k) out.push_back(rows[static_cast<size_t>(k * step)]);
  return out;
}

// The first pass of a search over many placements: kCoarseMovingVertices of the full pass's moving
// rows (their indices, in order) against kCoarseLocalScanPoints of the scan points near the joint,
// with those points' distances to the fixed mesh.
struct FirstPass {
  std::vector<int> moving;
  Eigen::MatrixXd local;
  std::vector<double> fixed;
};
FirstPass ThinForFirstPass(Eigen::Index num_moving, const Eigen::MatrixXd& local,
                           const std::vector<double>& fixed) {
  std::vector<int> all_moving(num_moving), all_local(local.rows());
  std::iota(all_moving.begin(), all_moving.end(), 0);
  std::iota(all_local.begin(), all_local.end(), 0);
  FirstPass f;
  f.moving = Thin(all_moving, kCoarseMovingVertices);
  const std::vector<int> rows = Thin(all_local, kCoarseLocalScanPoints);
  f.local.resize(rows.size(), 3);
  f.fixed.resize(rows.size());
  for (size_t k = 0; k < rows.size(); ++k) {
    f.local.row(k) = local.row(rows[k]);
    f.fixed[k] = fixed[rows[k]];
  }
  return f;
}

// Scores candidate placements of one part's moving vertices against the scan points near its
// joint. Mean over those points of the distance to the nearer of the fixed mesh and the moved
// vertices, plus the mean distance of the moved vertices to those points (with `free_only`, to
// those of them that the fixed mesh does not already explain, kClaimedM), both truncated.
class PlacementScorer {
 public:
  PlacementScorer(Eigen::MatrixXd local, std::vector<double> fixed_distance,
                  Eigen::MatrixXd moving_rel, Eigen::Vector3d pivot, double m2s_weight,
                  bool free_only)
      : local_(std::move(local)),
        fixed_(std::move(fixed_distance)),
        moving_rel_(std::move(moving_rel)),
        pivot_(pivot),
        m2s_weight_(m2s_weight),
        local_sq_(local_.rowwise().squaredNorm()) {
    free_.resize(fixed_.size());
    for (size_t i = 0; i < fixed_.size(); ++i) free_[i] = !free_only || fixed_[i] > kClaimedM;
  }

  double Score(const Eigen::Matrix3d& R) {
    moved_ = (moving_rel_ * R.transpose()).rowwise() + pivot_.transpose();
    return ScoreMoved();
  }
  // The moving vertices placed as `moved` (same rows as moving_rel).
  double ScorePlaced(const Eigen::MatrixXd& moved) {
    moved_ = moved;
    return ScoreMoved();
  }

 private:
  double ScoreMoved() {
    const Eigen::VectorXd moved_sq = moved_.rowwise().squaredNorm();
    cross_.noalias() = local_ * moved_.transpose();
    const Eigen::Index nl = local_.rows(), nm = moved_.rows();
    col_min_.setConstant(nm, kTruncationM * kTruncationM);
    double s2m = 0;
    for (Eigen::Index i = 0; i < nl; ++i) {
      double row_min = fixed_[i] * fixed_[i];
      // Each distance once: a free point's also goes into the column minima (model to scan).
      if (free_[i]) {
        for (Eigen::Index j = 0; j < nm; ++j) {
          const double d2 = local_sq_[i] + moved_sq[j] - 2 * cross_(i, j);
          row_min = std::min(row_min, d2);
          col_min_[j] = std::min(col_min_[j], d2);
        }
      } else {
        for (Eigen::Index j = 0; j < nm; ++j) {
          row_min = std::min(row_min, local_sq_[i] + moved_sq[j] - 2 * cross_(i, j));
        }
      }
      s2m += std::sqrt(std::max(0.0, row_min));
    }
    double m2s = 0;
    for (Eigen::Index j = 0; j < nm; ++j) m2s += std::sqrt(std::max(0.0, col_min_[j]));
    return s2m / static_cast<double>(nl) + m2s_weight_ * m2s / static_cast<double>(nm);
  }

  Eigen::MatrixXd local_;
  std::vector<double> fixed_;  // truncated
  std::vector<char> free_;     // not explained by the fixed mesh
  Eigen::MatrixXd moving_rel_;
  Eigen::Vector3d pivot_;
  double m2s_weight_;
  Eigen::VectorXd local_sq_;
  Eigen::MatrixXd moved_, cross_;
  Eigen::VectorXd col_min_;
};

Eigen::Matrix3d Swing(const Eigen::Vector3d& from, const Eigen::Vector3d& to) {
  return Eigen::Quaterniond::FromTwoVectors(from, to).toRotationMatrix();
}

// Truncated distance of every row of `local` to the rows `fixed` of `work` (thinned); false when
// there is nothing to measure against.
bool FixedDistances(const Vertices& work, const std::vector<int>& fixed,
                    const Eigen::MatrixXd& local, std::vector<double>* distance) {
  const std::vector<int> fixed_rows = Thin(fixed, kMaxFixedVertices);
  Vertices fixed_points(fixed_rows.size(), 3);
  for (size_t k = 0; k < fixed_rows.size(); ++k) fixed_points.row(k) = work.row(fixed_rows[k]);
  PointIndex fixed_index;
  if (!fixed_index.Build(fixed_points).ok()) return false;
  std::vector<int> nearest;
  std::vector<double> d2;
  fixed_index.Nearest(local, nullptr, 1, &nearest, &d2);
  distance->assign(local.rows(), kTruncationM);
  for (Eigen::Index k = 0; k < local.rows(); ++k) {
    if (nearest[k] >= 0) (*distance)[k] = std::min(kTruncationM, std::sqrt(d2[k]));
  }
  return true;
}

// The scan points within `reach` (plus the margin) of the joint `p`, taken in the scan's shuffled
// order, at most kMaxLocalScanPoints of them; no rows when fewer than kMinLocalScanPoints are.
Eigen::MatrixXd ScanPointsNear(const Vertices& scan, const std::vector<int>& scan_order, int ns,
                               const Eigen::Vector3d& p, double reach) {
  std::vector<int> near;
  for (int k = 0; k < ns; ++k) {
    const int row = scan_order[k];
    if ((scan.row(row).transpose() - p).norm() < reach + kReachMarginM) near.push_back(row);
    if (static_cast<int>(near.size()) >= kMaxLocalScanPoints) break;
  }
  if (static_cast<int>(near.size()) < kMinLocalScanPoints) return Eigen::MatrixXd(0, 3);
  Eigen::MatrixXd local(near.size(), 3);
  for (size_t k = 0; k < near.size(); ++k) local.row(k) = scan.row(near[k]);
  return local;
}

// What both searches work on: the inputs' tree, scan and vertex parts, the parts' children, the
// size of the scored scan sample, the mesh-to-scan weight, and the result with working copies of
// the mesh and the pivots, which a search updates as it moves each limb (a later limb is scored
// against the body as the earlier ones left it).
struct LimbSearchState {
  explicit LimbSearchState(const LimbSearchInputs& inputs)
      : in(inputs),
        tree(*in.tree),
        scan(*in.scan),
        vertex_part(*in.vertex_part),
        nb(tree.size()),
        nv(static_cast<int>(in.mesh->rows())),
        children(Children(tree)),
        ns(std::min<int>(kScoreScanPoints, static_cast<int>(in.scan_order->size()))),
        m2s_weight(in.partial ? 0.5 : 1.0),
        work(*in.mesh),
        pivots(*in.pivots) {
    result.world_delta.assign(nb, Eigen::Matrix3d::Identity());
  }

  LimbSearchResult Search();                                   // SearchLimbs
  LimbSearchResult Transplant(const LimbTransplantInputs& t);  // TransplantLimbs

  const LimbSearchInputs& in;
  const PartTree& tree;
  const Vertices& scan;
  const std::vector<int>& vertex_part;
  const int nb;
  const int nv;
  const std::vector<std::vector<int>> children;
  const int ns;
  const double m2s_weight;
  LimbSearchResult result;
  Vertices work;
  Vertices pivots;
};

}  // namespace

std::vector<Eigen::Vector3d> SphereDirections(int n) {
  std::vector<Eigen::Vector3d> dirs;
  dirs.reserve(std::max(n, 0));
  const double golden = M_PI * (3.0 - std::sqrt(5.0));
  for (int i = 0; i < n; ++i) {
    const double y = 1.0 - 2.0 * (i + 0.5) / n;
    const double r = std::sqrt(std::max(0.0, 1.0 - y * y));
    const double phi = golden * i;
    dirs.emplace_back(r * std::cos(phi), y, r * std::sin(phi));
  }
  return dirs;
}

std::vector<int> LimbSearchOrder(const PartTree& tree) {
  const int nb = tree.size();
  const std::vector<std::vector<int>> children = Children(tree);
  // A chain: every part of the subtree has at most one child. Parents precede children
  // (PartTree::Validate), so one backward pass settles it.
  std::vector<char> chain(nb, 0);
  for (int b = nb - 1; b >= 0; --b) {
    chain[b] = children[b].empty() || (children[b].size() == 1 && chain[children[b][0]]);
  }
  std::vector<int> order;
  for (int b = 0; b < nb; ++b) {
    const int parent = tree.parent[b];
    if (parent < 0 || !chain[b] || chain[parent]) continue;
    for (int c = b; children[c].size() == 1; c = children[c][0]) order.push_back(c);
  }
  return order;
}

LimbSearchResult SearchLimbs(const LimbSearchInputs& in) { return LimbSearchState(in).Search(); }

LimbSearchResult LimbSearchState::Search() {
  const std::vector<Eigen::Vector3d> sphere = SphereDirections(kSphereCandidates);

  for (const int b : LimbSearchOrder(tree)) {
    // The part and everything below it move together.
    std::vector<char> in_subtree(nb, 0);
    in_subtree[b] = 1;
    for (int c = b + 1; c < nb; ++c)
      in_subtree[c] = tree.parent[c] >= 0 && in_subtree[tree.parent[c]];
    std::vector<int> moving, fixed;
    for (int i = 0; i < nv; ++i) {
      const int part = vertex_part[i];
      (part >= 0 && part < nb && in_subtree[part] ? moving : fixed).push_back(i);
    }
    if (moving.empty() || fixed.empty()) continue;
    const Eigen::Vector3d p = pivots.row(b).transpose();
    Eigen::Vector3d u = pivots.row(children[b][0]).transpose() - p;
    if (!(u.norm() > 1e-6)) continue;
    u.normalize();
    // The top of a two-part chain: its child (with the child's own subtree, the lower group) may
    // also bend at its joint, so each direction of the top part is scored with its best bend.
    const int child = children[b][0];
    const bool chain = in.chains && children[child].size() == 1;
    std::vector<char> in_lower(nb, 0);
    if (chain) {
      in_lower[child] = 1;
      for (int c = child + 1; c < nb; ++c)
        in_lower[c] = tree.parent[c] >= 0 && in_lower[tree.parent[c]];
    }
    const auto lower_vertex = [&](int i) {
      const int part = vertex_part[i];
      return part >= 0 && part < nb && in_lower[part];
    };
    const Eigen::Vector3d p2 = pivots.row(child).transpose();
    const Eigen::Vector3d e = p2 - p;  // top joint to the bend joint
    Eigen::Vector3d u2 = Eigen::Vector3d::Zero();
    if (chain) u2 = pivots.row(children[child][0]).transpose() - p2;
    const bool bends = chain && u2.norm() > 1e-6;
    if (bends) u2.normalize();
    double reach = 0, lower_reach = 0;
    for (int i : moving) {
      reach = std::max(reach, (work.row(i).transpose() - p).norm());
      if (bends && lower_vertex(i)) {
        lower_reach = std::max(lower_reach, (work.row(i).transpose() - p2).norm());
      }
    }
    // A folded chain reaches as far as it would straightened.
    if (bends) reach = std::max(reach, e.norm() + lower_reach);

    const Eigen::MatrixXd local = ScanPointsNear(scan, *in.scan_order, ns, p, reach);
    if (local.rows() == 0) continue;

    // Distance of each scan point to the rest of the body, which the candidates leave in place.
    std::vector<double> fixed_distance;
    if (!FixedDistances(work, fixed, local, &fixed_distance)) continue;

    // Moving rows relative to the top joint: the top part's first, then the lower group's.
    std::vector<int> moving_rows = Thin(moving, kMaxMovingVertices);
    if (bends) {
      std::stable_partition(moving_rows.begin(), moving_rows.end(),
                            [&](int i) { return !lower_vertex(i); });
    }
    const Eigen::Index num_upper = bends ? std::count_if(moving_rows.begin(), moving_rows.end(),
                                                         [&](int i) { return !lower_vertex(i); })
                                         : static_cast<Eigen::Index>(moving_rows.size());
    Eigen::MatrixXd moving_rel(moving_rows.size(), 3);
    for (size_t k = 0; k < moving_rows.size(); ++k) {
      moving_rel.row(k) = work.row(moving_rows[k]) - p.transpose();
    }
    const Eigen::Index num_lower = static_cast<Eigen::Index>(moving_rows.size()) - num_upper;
    // The lower group relative to the bend joint.
    const Eigen::MatrixXd lower_rel = moving_rel.bottomRows(num_lower).rowwise() - e.transpose();
    const Eigen::MatrixXd upper_rel = moving_rel.topRows(num_upper);
    // A chain's first pass over the sphere's directions, each with every bend, scores a thinner set
    // of the moving rows against a thinner set of the scan points, as TransplantLimbs does; the
    // kTransplantFinalists best are scored in full. (Scored in full, the chain search took 2.8-3.0
    // s of a rescue round's 4.3-4.6 s on posed #0 and second-set #112.)
    std::unique_ptr<PlacementScorer> coarse_scorer;
    Eigen::MatrixXd coarse_upper_rel, coarse_lower_rel;
    if (bends) {
      FirstPass thin = ThinForFirstPass(moving_rel.rows(), local, fixed_distance);
      // Thin keeps the rows in order, so the top part's rows still come first.
      const Eigen::Index coarse_upper = std::count_if(thin.moving.begin(), thin.moving.end(),
                                                      [&](int r) { return r < num_upper; });
      Eigen::MatrixXd coarse_rel(thin.moving.size(), 3);
      for (size_t k = 0; k < thin.moving.size(); ++k) {
        coarse_rel.row(k) = moving_rel.row(thin.moving[k]);
      }
      coarse_upper_rel = coarse_rel.topRows(coarse_upper);
      coarse_lower_rel =
          coarse_rel.bottomRows(coarse_rel.rows() - coarse_upper).rowwise() - e.transpose();
      coarse_scorer = std::make_unique<PlacementScorer>(
          std::move(thin.local), std::move(thin.fixed), std::move(coarse_rel), p, m2s_weight,
          /*free_only=*/in.chains);
    }
    PlacementScorer scorer(std::move(local), std::move(fixed_distance), std::move(moving_rel), p,
                           m2s_weight, /*free_only=*/in.chains);

    const double stay = scorer.Score(Eigen::Matrix3d::Identity());
    ++result.candidates;
    double best = stay;
    Eigen::Vector3d best_dir = u;
    Eigen::Matrix3d best_R = Eigen::Matrix3d::Identity();
    Eigen::Matrix3d best_lower_R =
        Eigen::Matrix3d::Identity();  // world rotation of the lower group
    const std::vector<Eigen::Vector3d> bend_dirs =
        bends ? SphereDirections(kBendDirections) : std::vector<Eigen::Vector3d>();
    Eigen::MatrixXd moved(upper_rel.rows() + lower_rel.rows(), 3);
    Eigen::MatrixXd coarse_moved(coarse_upper_rel.rows() + coarse_lower_rel.rows(), 3);
    // The chain with its top part swung by R and its lower group turned by RL, scored on all the
    // points or on the first pass's.
    const auto score_bent = [&](const Eigen::Matrix3d& R, const Eigen::Matrix3d& RL, bool coarse) {
      const Eigen::MatrixXd& up = coarse ? coarse_upper_rel : upper_rel;
      const Eigen::MatrixXd& low = coarse ? coarse_lower_rel : lower_rel;
      Eigen::MatrixXd& m = coarse ? coarse_moved : moved;
      m.topRows(up.rows()) = (up * R.transpose()).rowwise() + p.transpose();
      m.bottomRows(low.rows()) = (low * RL.transpose()).rowwise() + (p + R * e).transpose();
      ++result.candidates;
      return (coarse ? *coarse_scorer : scorer).ScorePlaced(m);
    };
    // The lower group's turns tried with a direction d of the top part: the bend as it is,
    // straight, and bent towards each of bend_dirs.
    const auto bends_of = [&](const Eigen::Vector3d& d, const Eigen::Matrix3d& R) {
      const Eigen::Vector3d moved_u2 = R * u2;
      std::vector<Eigen::Matrix3d> out = {R, Swing(moved_u2, d) * R};
      for (const Eigen::Vector3d& b2 : bend_dirs) out.push_back(Swing(moved_u2, b2) * R);
      return out;
    };
    const auto consider = [&](const Eigen::Vector3d& d) {
      const Eigen::Matrix3d R = Swing(u, d);
      if (!bends) {
        const double s = scorer.Score(R);
        ++result.candidates;
        if (s < best) {
          best = s;
          best_dir = d;
          best_R = R;
        }
        return;
      }
      for (const Eigen::Matrix3d& RL : bends_of(d, R)) {
        const double s = score_bent(R, RL, /*coarse=*/false);
        if (s < best) {
          best = s;
          best_dir = d;
          best_R = R;
          best_lower_R = RL;
        }
      }
    };
    if (!bends) {
      for (const Eigen::Vector3d& d : sphere) consider(d);
    } else {
      struct Bent {
        double score;
        Eigen::Vector3d d;
        Eigen::Matrix3d R, RL;
      };
      std::vector<Bent> first;
      for (const Eigen::Vector3d& d : sphere) {
        const Eigen::Matrix3d R = Swing(u, d);
        for (const Eigen::Matrix3d& RL : bends_of(d, R)) {
          first.push_back({score_bent(R, RL, /*coarse=*/true), d, R, RL});
        }
      }
      std::stable_sort(first.begin(), first.end(),
                       [](const Bent& x, const Bent& y) { return x.score < y.score; });
      first.resize(std::min<size_t>(first.size(), kTransplantFinalists));
      for (const Bent& f : first) {
        const double s = score_bent(f.R, f.RL, /*coarse=*/false);
        if (s < best) {
          best = s;
          best_dir = f.d;
          best_R = f.R;
          best_lower_R = f.RL;
        }
      }
    }
    for (const double angle : kRefineAnglesRad) {
      const Eigen::Vector3d centre = best_dir;
      const Eigen::Vector3d e1 = centre.unitOrthogonal(), e2 = centre.cross(e1);
      for (int k = 0; k < kRefineDirections; ++k) {
        const double phi = 2 * M_PI * k / kRefineDirections;
        consider(std::cos(angle) * centre +
                 std::sin(angle) * (std::cos(phi) * e1 + std::sin(phi) * e2));
      }
    }
    if (!(best < stay - kMinGainM)) continue;

    ++result.parts_moved;
    if (!bends) {
      for (int c = 0; c < nb; ++c) {
        if (!in_subtree[c]) continue;
        result.world_delta[c] = best_R * result.world_delta[c];
        if (c != b) pivots.row(c) = (p + best_R * (pivots.row(c).transpose() - p)).transpose();
      }
      for (int i : moving) work.row(i) = (p + best_R * (work.row(i).transpose() - p)).transpose();
      continue;
    }
    const Eigen::Vector3d bend_joint = p + best_R * e;
    const auto place = [&](int part, const Eigen::Vector3d& x) -> Eigen::Vector3d {
      return in_lower[part] ? Eigen::Vector3d(bend_joint + best_lower_R * (x - p2))
                            : Eigen::Vector3d(p + best_R * (x - p));
    };
    for (int c = 0; c < nb; ++c) {
      if (!in_subtree[c]) continue;
      result.world_delta[c] = (in_lower[c] ? best_lower_R : best_R) * result.world_delta[c];
      if (c != b) pivots.row(c) = place(c, pivots.row(c).transpose()).transpose();
    }
    for (int i : moving) work.row(i) = place(vertex_part[i], work.row(i).transpose()).transpose();
  }
  return result;
}

std::vector<int> LimbChainTops(const PartTree& tree) {
  const std::vector<std::vector<int>> children = Children(tree);
  std::vector<int> tops;
  for (const int b : LimbSearchOrder(tree)) {
    // The first part of its chain with a grandchild: a limb of three parts or more.
    const int parent = tree.parent[b];
    const bool first = parent >= 0 && children[parent].size() != 1;
    const int child = children[b][0];
    if (first && children[child].size() == 1) tops.push_back(b);
  }
  return tops;
}

LimbSearchResult TransplantLimbs(const LimbTransplantInputs& t) {
  return LimbSearchState(*t.search).Transplant(t);
}

LimbSearchResult LimbSearchState::Transplant(const LimbTransplantInputs& t) {
  const std::vector<std::vector<Eigen::Matrix3d>>& locals = *t.locals;
  std::vector<Eigen::Matrix3d> world = *t.world;

  for (const auto& candidate : locals) {
    if (static_cast<int>(candidate.size()) != nb) return result;
  }
  const auto stopped = [&t] { return t.should_stop && t.should_stop(); };
  for (const int top : LimbChainTops(tree)) {
    if (stopped()) break;
    // The limb's parts, from the top down (each but the last has exactly one child).
    std::vector<int> chain;
    for (int c = top;; c = children[c][0]) {
      chain.push_back(c);
      if (children[c].size() != 1) break;
    }
    std::vector<int> slot(nb, -1);  // position of a part in `chain`
    for (size_t k = 0; k < chain.size(); ++k) slot[chain[k]] = static_cast<int>(k);
    if (children[chain.back()].size() > 1) continue;  // not a chain to its end
    std::vector<int> moving, fixed;
    for (int i = 0; i < nv; ++i) {
      const int part = vertex_part[i];
      (part >= 0 && part < nb && slot[part] >= 0 ? moving : fixed).push_back(i);
    }
    if (moving.empty() || fixed.empty()) continue;
    // However the limb bends, a vertex is no farther from the top joint than the joints' lengths
    // down to its part plus its distance from its part's joint.
    std::vector<double> along(chain.size(), 0.0);
    for (size_t k = 1; k < chain.size(); ++k) {
      along[k] = along[k - 1] + (pivots.row(chain[k]) - pivots.row(chain[k - 1])).norm();
    }
    double reach = 0;
    for (int i : moving) {
      const int k = slot[vertex_part[i]];
      reach = std::max(reach, along[k] + (work.row(i) - pivots.row(chain[k])).norm());
    }
    const Eigen::Vector3d p = pivots.row(top).transpose();
    const Eigen::MatrixXd local = ScanPointsNear(scan, *in.scan_order, ns, p, reach);
    if (local.rows() == 0) continue;
    std::vector<double> fixed_distance;
    if (!FixedDistances(work, fixed, local, &fixed_distance)) continue;

    // Moving rows relative to their own part's joint; a thinner set of them, and of the scan
    // points, for the first pass over every candidate.
    const std::vector<int> moving_rows = Thin(moving, kMaxMovingVertices);
    Eigen::MatrixXd rel(moving_rows.size(), 3);
    std::vector<int> row_slot(moving_rows.size());
    for (size_t k = 0; k < moving_rows.size(); ++k) {
      row_slot[k] = slot[vertex_part[moving_rows[k]]];
      rel.row(k) = work.row(moving_rows[k]) - pivots.row(chain[row_slot[k]]);
    }
    FirstPass thin = ThinForFirstPass(rel.rows(), local, fixed_distance);
    Eigen::MatrixXd coarse_rel(thin.moving.size(), 3);
    std::vector<int> coarse_slot(thin.moving.size());
    for (size_t k = 0; k < thin.moving.size(); ++k) {
      coarse_rel.row(k) = rel.row(thin.moving[k]);
      coarse_slot[k] = row_slot[thin.moving[k]];
    }
    PlacementScorer scorer(std::move(local), std::move(fixed_distance),
                           Eigen::MatrixXd(rel.rows(), 3), p, m2s_weight, /*free_only=*/true);
    PlacementScorer coarse_scorer(std::move(thin.local), std::move(thin.fixed),
                                  Eigen::MatrixXd(coarse_rel.rows(), 3), p, m2s_weight,
                                  /*free_only=*/true);

    // A candidate's world rotation change and joint of every limb part: the top joint stays on
    // the parent, each further joint moves with the part above it.
    const int parent = tree.parent[top];
    std::vector<Eigen::Matrix3d> delta(chain.size());
    std::vector<Eigen::Vector3d> joint(chain.size());
    const auto place = [&](const std::vector<Eigen::Matrix3d>& candidate) {
      Eigen::Matrix3d above = world[parent];
      for (size_t k = 0; k < chain.size(); ++k) {
        const Eigen::Matrix3d w = above * candidate[chain[k]];
        delta[k] = w * world[chain[k]].transpose();
        joint[k] =
            k == 0
                ? p
                : Eigen::Vector3d(
                      joint[k - 1] +
                      delta[k - 1] * (pivots.row(chain[k]) - pivots.row(chain[k - 1])).transpose());
        above = w;
      }
    };
    Eigen::MatrixXd moved(rel.rows(), 3), coarse_moved(coarse_rel.rows(), 3);
    const auto score = [&](bool coarse) {
      const Eigen::MatrixXd& r = coarse ? coarse_rel : rel;
      const std::vector<int>& rs = coarse ? coarse_slot : row_slot;
      Eigen::MatrixXd& m = coarse ? coarse_moved : moved;
      for (Eigen::Index k = 0; k < r.rows(); ++k) {
        const int s = rs[k];
        m.row(k) = (joint[s] + delta[s] * r.row(k).transpose()).transpose();
      }
      ++result.candidates;
      return (coarse ? coarse_scorer : scorer).ScorePlaced(m);
    };
    // The whole limb as placed, swung rigidly about the top joint by S.
    const auto swing = [&](const Eigen::Matrix3d& S) {
      for (size_t k = 0; k < chain.size(); ++k) {
        delta[k] = S * delta[k];
        joint[k] = p + S * (joint[k] - p);
      }
    };
    std::fill(delta.begin(), delta.end(), Eigen::Matrix3d::Identity());
    for (size_t k = 0; k < chain.size(); ++k) joint[k] = pivots.row(chain[k]).transpose();
    const double stay = score(/*coarse=*/false);
    // The top part's direction (its joint to the next), now.
    Eigen::Vector3d u = (pivots.row(chain[1]) - pivots.row(chain[0])).transpose();
    if (!(u.norm() > 1e-6)) continue;
    u.normalize();
    // A placement: a candidate, swung by S about the top joint.
    struct Placement {
      double score;
      int candidate;
      Eigen::Matrix3d S;
    };
    // Every candidate as it is and swung about the top joint to the directions of rings around
    // its own (a library limb is bent right but seldom points quite where the scan's does).
    const auto rings = [&](int c, const Eigen::Matrix3d& base, const double* angles, int num_angles,
                           bool with_centre, bool coarse, std::vector<Placement>* out) {
      place(locals[c]);
      swing(base);
      const Eigen::Vector3d centre = delta[0] * u;
      const Eigen::Vector3d e1 = centre.unitOrthogonal(), e2 = centre.cross(e1);
      const std::vector<Eigen::Matrix3d> placed_delta = delta;
      const std::vector<Eigen::Vector3d> placed_joint = joint;
      for (int a = with_centre ? -1 : 0; a < num_angles; ++a) {
        for (int k = 0; k < (a < 0 ? 1 : kRingDirections); ++k) {
          Eigen::Matrix3d S = Eigen::Matrix3d::Identity();
          if (a >= 0) {
            const double phi = 2 * M_PI * k / kRingDirections;
            S = Swing(centre, std::cos(angles[a]) * centre +
                                  std::sin(angles[a]) * (std::cos(phi) * e1 + std::sin(phi) * e2));
          }
          delta = placed_delta;
          joint = placed_joint;
          swing(S);
          out->push_back({score(coarse), c, S * base});
        }
      }
    };
    // Candidates whose limb is bent and turned like an earlier one's add nothing.
    std::vector<int> distinct;
    for (size_t c = 0; c < locals.size(); ++c) {
      bool same = false;
      for (const int d : distinct) {
        bool close = true;
        for (const int part : chain) {
          close =
              close && Eigen::AngleAxisd(locals[c][part].transpose() * locals[d][part]).angle() <
                           kSameLimbRad;
        }
        same = same || close;
      }
      if (!same) distinct.push_back(static_cast<int>(c));
    }
    std::vector<Placement> first;
    for (const int c : distinct) {
      if (stopped()) break;
      rings(c, Eigen::Matrix3d::Identity(), kRingAnglesRad,
            static_cast<int>(std::size(kRingAnglesRad)), /*with_centre=*/true, /*coarse=*/true,
            &first);
    }
    if (stopped()) break;
    const auto by_score = [](const Placement& a, const Placement& b) { return a.score < b.score; };
    std::stable_sort(first.begin(), first.end(), by_score);
    first.resize(std::min<size_t>(first.size(), kTransplantFinalists));
    // The finalists scored on all the points, the best refined on the finest ring.
    double best = stay;
    int best_candidate = -1;
    Eigen::Matrix3d best_swing = Eigen::Matrix3d::Identity();
    for (const Placement& f : first) {
      place(locals[f.candidate]);
      swing(f.S);
      const double sc = score(/*coarse=*/false);
      if (sc < best) {
        best = sc;
        best_candidate = f.candidate;
        best_swing = f.S;
      }
    }
    if (best_candidate >= 0) {
      std::vector<Placement> refined;
      rings(best_candidate, best_swing, kTransplantRefineRad,
            static_cast<int>(std::size(kTransplantRefineRad)), /*with_centre=*/false,
            /*coarse=*/false, &refined);
      for (const Placement& r : refined) {
        if (r.score < best) {
          best = r.score;
          best_swing = r.S;
        }
      }
    }
    if (best_candidate < 0 || !(best < stay - kMinGainM)) continue;

    place(locals[best_candidate]);
    swing(best_swing);
    result.parts_moved += static_cast<int>(chain.size());
    for (int i : moving) {
      const int s = slot[vertex_part[i]];
      work.row(i) =
          (joint[s] + delta[s] * (work.row(i) - pivots.row(chain[s])).transpose()).transpose();
    }
    for (size_t k = 0; k < chain.size(); ++k) {
      const int c = chain[k];
      result.world_delta[c] = delta[k] * result.world_delta[c];
      world[c] = delta[k] * world[c];
      pivots.row(c) = joint[k].transpose();
    }
  }
  return result;
}

}  // namespace symscape::internal
