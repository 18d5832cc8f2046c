// Initial pose of the limbs by search (issue 4: posed scans). Articulated ICP from the rest pose
// only finds poses near it: a raised arm or a thigh bent forward is matched to the wrong scan
// points (the torso, the other leg) and stays where it is. Before the articulated iterations, every
// limb part in turn, from the torso outwards, is swung about its joint to each of a set of
// directions covering the sphere, then refined around the best; each candidate is scored by a
// truncated two-way distance between the scan and the mesh with the limb moved rigidly.
#ifndef SYMSCAPE_INTERNAL_FIT_LIMB_SEARCH_H_
#define SYMSCAPE_INTERNAL_FIT_LIMB_SEARCH_H_

#include <functional>
#include <vector>

#include <Eigen/Core>

#include "internal/correspondence.h"
#include "symscape/body_template.h"
#include "symscape/types.h"

namespace symscape::internal {

// The parts searched, in search order: along every chain that hangs off a branching part (arms,
// legs, neck), each part with exactly one child (its direction is the line from its joint to its
// child's). Parents come before their children.
std::vector<int> LimbSearchOrder(const PartTree& tree);

struct LimbSearchInputs {
  const PartTree* tree = nullptr;
  const std::vector<int>* vertex_part = nullptr;  // part of every mesh vertex (PartLayout)
  const Vertices* mesh = nullptr;                 // current model mesh, model frame, metres
  const Vertices* pivots = nullptr;               // joint pivot of every part on *mesh
  const Vertices* scan = nullptr;                 // scan in the model frame, metres
  // Rows of *scan in a fixed random order; a prefix of it is the scored sample.
  const std::vector<int>* scan_order = nullptr;
  bool partial = false;  // single view: the mesh-to-scan term counts half (backs are unseen)
  // The top part of a two-part chain (upper arm, thigh) is tried with its child bent to a few
  // directions as well, each of its own directions scored with the best bend; and a moved limb's
  // mesh-to-scan term counts only the scan points the rest of the body leaves unexplained (a limb
  // folded onto its parent, or moved onto the other leg, explains nothing new).
  bool chains = false;
};

struct LimbSearchResult {
  // Per part: the world-frame rotation to left-multiply its world rotation with (identity for
  // parts that did not move; a child carries its ancestors' rotations too).
  std::vector<Eigen::Matrix3d> world_delta;
  int candidates = 0;   // candidates scored
  int parts_moved = 0;  // parts whose best candidate was not where they were
};

// Deterministic; never fails (a part without points to score stays put).
LimbSearchResult SearchLimbs(const LimbSearchInputs& in);

// Limb transplant: every limb chain of three or more parts hanging off a branching part (arm:
// upper arm, forearm, hand; leg: thigh, shin, foot) is given, in turn, the joint rotations it has
// in each of a set of whole-body poses (the pose library), relative to where its parent part is
// now, also swung whole about its top joint to rings of directions around the one it then
// points in, and is placed at the best-scoring of these. A free swing of each part finds
// directions, but a bent limb placed part by part ends with its parts pointing at the nearest
// points (a seated scan's shin laid along its thigh); the library's limbs are bent as bodies bend.
// Scored like the chain search: a moved limb's mesh-to-scan term counts only the scan points the
// rest of the body leaves unexplained.
struct LimbTransplantInputs {
  // tree, vertex_part, mesh, pivots, scan, scan_order, partial (chains is not read).
  const LimbSearchInputs* search = nullptr;
  const std::vector<Eigen::Matrix3d>* world = nullptr;  // world rotation of every part on *mesh
  // Candidate configurations: per candidate, the local rotation (relative to the parent) of every
  // part; only the limb chains' rows are read.
  const std::vector<std::vector<Eigen::Matrix3d>>* locals = nullptr;
  // Checked before each limb and between candidates; once it returns true the search stops and
  // returns the limbs it has moved so far (a limb whose search was cut short stays put). May be
  // empty.
  std::function<bool()> should_stop;
};

// Top parts of the chains TransplantLimbs moves, in tree order.
std::vector<int> LimbChainTops(const PartTree& tree);

// Deterministic; never fails (a limb without points to score stays put). parts_moved counts the
// parts of the limbs that moved.
LimbSearchResult TransplantLimbs(const LimbTransplantInputs& in);

// Unit directions spread evenly over the sphere (Fibonacci lattice), for the candidates.
std::vector<Eigen::Vector3d> SphereDirections(int n);

}  // namespace symscape::internal

#endif  // SYMSCAPE_INTERNAL_FIT_LIMB_SEARCH_H_
