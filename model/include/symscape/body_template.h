// The symmetric template body: mesh, mirror maps, parts, joints and skinning weights.
#ifndef SYMSCAPE_BODY_TEMPLATE_H_
#define SYMSCAPE_BODY_TEMPLATE_H_

#include <string>
#include <vector>

#include "absl/status/status.h"
#include "symscape/types.h"

namespace symscape {

// The kinematic tree of rigid parts. Parents come before children (index 0 is the root).
struct PartTree {
  std::vector<std::string> names;  // e.g. "pelvis", "thigh.L"
  std::vector<int> parent;         // -1 for the root
  std::vector<int> mirror;         // σb: left <-> right, centre parts map to themselves

  int size() const { return static_cast<int>(names.size()); }
  // Children of part b, in index order.
  std::vector<int> Children(int b) const;
  // Index of the part called `name`, -1 when there is none.
  int Find(const std::string& name) const;
  // InvalidArgument when sizes disagree, a parent is not earlier, or the mirror is no involution.
  absl::Status Validate() const;
};

// The 17-part tree of symscape (pelvis root, abdomen, chest, neck, head, and left/right upper
// arm, forearm, hand, thigh, shin, foot), with .L at +x.
PartTree DefaultPartTree();

// One sparse skinning influence.
struct SkinInfluence {
  int part = 0;
  double weight = 0.0;
};

// The template T̄ in metres, y up, facing +z, the body's left at +x, feet on y = 0.
// Exactly mirror-symmetric about x = 0.
struct BodyTemplate {
  Vertices vertices;               // |V| x 3
  Faces faces;                     // |F| x 3
  std::vector<int> vertex_mirror;  // σv, an involution
  // σf: face_mirror[f] = g where faces.row(g) == (σv(a), σv(c), σv(b)) for faces.row(f) == (a, b,
  // c) (same first vertex, winding flipped), so edge k of g mirrors edge 5-k of f.
  std::vector<int> face_mirror;
  PartTree parts;
  std::vector<int> face_part;  // |F|, the one part each triangle belongs to
  Vertices joints;             // |B| x 3: rest position of the joint between part b and its
                               // parent (the root's pivot for b = 0)
  // Per-vertex skinning weights over the parts (non-negative, sum 1, mirror-symmetric).
  std::vector<std::vector<SkinInfluence>> skin_weights;  // |V| lists

  int num_vertices() const { return static_cast<int>(vertices.rows()); }
  int num_faces() const { return static_cast<int>(faces.rows()); }
  int num_parts() const { return parts.size(); }

  // Checks counts, index ranges, the mirror maps (involutions that map geometry, faces, parts and
  // weights onto each other within `tolerance_m`) and the weight sums. InvalidArgument naming the
  // first violation.
  absl::Status Validate(double tolerance_m = 1e-6) const;
};

// Mirrors a mesh with the template's topology: v'_i = A v_{σv(i)}.
Vertices MirrorMesh(const Vertices& vertices, const std::vector<int>& vertex_mirror);

// Mean over vertices of ‖A v_{σv(i)} − v_i‖ (paper Section 6), in the mesh's units.
double SymmetryError(const Vertices& vertices, const std::vector<int>& vertex_mirror);

}  // namespace symscape

#endif  // SYMSCAPE_BODY_TEMPLATE_H_
