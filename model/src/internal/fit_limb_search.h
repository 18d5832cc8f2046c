// Initial pose of the limbs by search (issue 4: posed scans). Articulated ICP from the rest pose
// only finds poses near it: a raised arm or a thigh bent forward is matched to the wrong scan
// points (the torso, the other leg) and stays where it is. Before the articulated iterations, every
// limb part in turn, from the torso outwards, is swung about its joint to each of a set of
// directions covering the sphere, then refined around the best; each candidate is scored by a
// truncated two-way distance between the scan and the mesh with the limb moved rigidly.
#ifndef SYMSCAPE_INTERNAL_FIT_LIMB_SEARCH_H_
#define SYMSCAPE_INTERNAL_FIT_LIMB_SEARCH_H_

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

// Unit directions spread evenly over the sphere (Fibonacci lattice), for the candidates.
std::vector<Eigen::Vector3d> SphereDirections(int n);

}  // namespace symscape::internal

#endif  // SYMSCAPE_INTERNAL_FIT_LIMB_SEARCH_H_
