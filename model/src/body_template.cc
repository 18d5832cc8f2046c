// The symmetric template: part tree, validation of the mirror maps, mesh mirroring.
#include "symscape/body_template.h"

#include <algorithm>
#include <cmath>
#include <limits>
#include <set>
#include <string>
#include <utility>
#include <vector>

#include "absl/strings/str_cat.h"

namespace symscape {
namespace {

// Skin-weight sums may carry float32 rounding from a file.
constexpr double kWeightSumTolerance = 1e-5;
// Mirrored skin weights must agree to this (model.md: w_{σi, σb} = w_{i,b}, tied exactly).
constexpr double kWeightMirrorTolerance = 1e-12;

absl::Status Invalid(const std::string& message) { return absl::InvalidArgumentError(message); }

// Influences with non-zero weight, keyed by part (after mapping parts through `part_map`, if
// given), sorted by part.
std::vector<std::pair<int, double>> SortedInfluences(const std::vector<SkinInfluence>& list,
                                                     const std::vector<int>* part_map) {
  std::vector<std::pair<int, double>> out;
  out.reserve(list.size());
  for (const SkinInfluence& s : list) {
    if (s.weight == 0.0) continue;
    out.emplace_back(part_map != nullptr ? (*part_map)[s.part] : s.part, s.weight);
  }
  std::sort(out.begin(), out.end());
  return out;
}

}  // namespace

std::vector<int> PartTree::Children(int b) const {
  std::vector<int> children;
  for (int c = 0; c < static_cast<int>(parent.size()); ++c) {
    if (c != b && parent[c] == b) children.push_back(c);
  }
  return children;
}

int PartTree::Find(const std::string& name) const {
  const auto it = std::find(names.begin(), names.end(), name);
  return it == names.end() ? -1 : static_cast<int>(it - names.begin());
}

absl::Status PartTree::Validate() const {
  const int n = size();
  if (n < 1) return Invalid("names: the tree needs at least one part");
  if (static_cast<int>(parent.size()) != n) {
    return Invalid(
        absl::StrCat("parent: expected ", n, " entries (one per name), got ", parent.size()));
  }
  if (static_cast<int>(mirror.size()) != n) {
    return Invalid(
        absl::StrCat("mirror: expected ", n, " entries (one per name), got ", mirror.size()));
  }
  std::set<std::string> seen;
  for (int b = 0; b < n; ++b) {
    if (names[b].empty()) return Invalid(absl::StrCat("names[", b, "] is empty"));
    if (!seen.insert(names[b]).second) {
      return Invalid(absl::StrCat("names[", b, "] = \"", names[b], "\" appears twice"));
    }
  }
  if (parent[0] != -1) {
    return Invalid(absl::StrCat("parent[0] = ", parent[0], ": the root must have parent -1"));
  }
  for (int b = 1; b < n; ++b) {
    if (parent[b] < 0 || parent[b] >= b) {
      return Invalid(absl::StrCat("parent[", b, "] = ", parent[b],
                                  ": a parent must be a part that comes before its child"));
    }
  }
  for (int b = 0; b < n; ++b) {
    if (mirror[b] < 0 || mirror[b] >= n) {
      return Invalid(
          absl::StrCat("mirror[", b, "] = ", mirror[b], " is out of range [0, ", n, ")"));
    }
  }
  for (int b = 0; b < n; ++b) {
    if (mirror[mirror[b]] != b) {
      return Invalid(absl::StrCat("mirror[", b, "] = ", mirror[b], " but mirror[", mirror[b],
                                  "] = ", mirror[mirror[b]], ": the mirror must be an involution"));
    }
  }
  // The mirror must map the tree onto itself, so that mirrored poses are poses of the same tree.
  for (int b = 0; b < n; ++b) {
    const int expected = parent[b] < 0 ? -1 : mirror[parent[b]];
    if (parent[mirror[b]] != expected) {
      return Invalid(absl::StrCat("mirror[", b, "] = ", mirror[b], ": the parent of part ",
                                  mirror[b], " is ", parent[mirror[b]], ", expected ", expected,
                                  " (the mirror of part ", b, "'s parent)"));
    }
  }
  return absl::OkStatus();
}

PartTree DefaultPartTree() {
  PartTree tree;
  tree.names = {"pelvis",    "abdomen", "chest",      "neck",      "head",   "upperarm.L",
                "forearm.L", "hand.L",  "upperarm.R", "forearm.R", "hand.R", "thigh.L",
                "shin.L",    "foot.L",  "thigh.R",    "shin.R",    "foot.R"};
  tree.parent = {-1, 0, 1, 2, 3, 2, 5, 6, 2, 8, 9, 0, 11, 12, 0, 14, 15};
  tree.mirror = {0, 1, 2, 3, 4, 8, 9, 10, 5, 6, 7, 14, 15, 16, 11, 12, 13};
  return tree;
}

absl::Status BodyTemplate::Validate(double tolerance_m) const {
  if (!(tolerance_m >= 0.0)) {
    return Invalid(absl::StrCat("tolerance_m = ", tolerance_m, ": must be >= 0"));
  }
  const int nv = num_vertices();
  const int nf = num_faces();
  if (nv < 3) return Invalid(absl::StrCat("vertices: need at least 3 vertices, got ", nv));
  if (nf < 1) return Invalid("faces: need at least one face");
  for (int i = 0; i < nv; ++i) {
    if (!vertices.row(i).allFinite()) {
      return Invalid(absl::StrCat("vertices(", i, ") is not finite"));
    }
  }
  if (absl::Status s = parts.Validate(); !s.ok()) {
    return Invalid(absl::StrCat("parts.", s.message()));
  }
  const int nb = num_parts();

  // Faces.
  for (int f = 0; f < nf; ++f) {
    for (int k = 0; k < 3; ++k) {
      if (faces(f, k) < 0 || faces(f, k) >= nv) {
        return Invalid(absl::StrCat("faces(", f, ", ", k, ") = ", faces(f, k),
                                    " is out of range [0, ", nv, ")"));
      }
    }
    if (faces(f, 0) == faces(f, 1) || faces(f, 1) == faces(f, 2) || faces(f, 0) == faces(f, 2)) {
      return Invalid(absl::StrCat("faces(", f, ") = (", faces(f, 0), ", ", faces(f, 1), ", ",
                                  faces(f, 2), ") repeats a vertex"));
    }
  }

  // σv: an involution that maps the geometry onto its mirror image.
  if (static_cast<int>(vertex_mirror.size()) != nv) {
    return Invalid(absl::StrCat("vertex_mirror: expected ", nv, " entries (one per vertex), got ",
                                vertex_mirror.size()));
  }
  for (int i = 0; i < nv; ++i) {
    const int m = vertex_mirror[i];
    if (m < 0 || m >= nv) {
      return Invalid(
          absl::StrCat("vertex_mirror[", i, "] = ", m, " is out of range [0, ", nv, ")"));
    }
  }
  const Eigen::Matrix3d A = MirrorMatrix();
  for (int i = 0; i < nv; ++i) {
    const int m = vertex_mirror[i];
    if (vertex_mirror[m] != i) {
      return Invalid(absl::StrCat("vertex_mirror[", i, "] = ", m, " but vertex_mirror[", m,
                                  "] = ", vertex_mirror[m], ": the mirror must be an involution"));
    }
    const double d = (A * vertices.row(m).transpose() - vertices.row(i).transpose()).norm();
    if (!(d <= tolerance_m)) {
      return Invalid(absl::StrCat("vertex_mirror[", i, "] = ", m, ": A * vertices(", m, ") is ", d,
                                  " m from vertices(", i, "), tolerance ", tolerance_m, " m"));
    }
  }

  // σf: g = σf(f) has (σv(a), σv(c), σv(b)) for f = (a, b, c).
  if (static_cast<int>(face_mirror.size()) != nf) {
    return Invalid(absl::StrCat("face_mirror: expected ", nf, " entries (one per face), got ",
                                face_mirror.size()));
  }
  for (int f = 0; f < nf; ++f) {
    const int g = face_mirror[f];
    if (g < 0 || g >= nf) {
      return Invalid(absl::StrCat("face_mirror[", f, "] = ", g, " is out of range [0, ", nf, ")"));
    }
    if (face_mirror[g] != f) {
      return Invalid(absl::StrCat("face_mirror[", f, "] = ", g, " but face_mirror[", g,
                                  "] = ", face_mirror[g], ": the mirror must be an involution"));
    }
    const int a = vertex_mirror[faces(f, 0)];
    const int b = vertex_mirror[faces(f, 2)];
    const int c = vertex_mirror[faces(f, 1)];
    if (faces(g, 0) != a || faces(g, 1) != b || faces(g, 2) != c) {
      return Invalid(absl::StrCat("face_mirror[", f, "] = ", g, ": faces(", g, ") = (", faces(g, 0),
                                  ", ", faces(g, 1), ", ", faces(g, 2),
                                  ") but the mirror of faces(", f, ") is (", a, ", ", b, ", ", c,
                                  ") (same first vertex, winding flipped)"));
    }
  }

  // Part labels.
  if (static_cast<int>(face_part.size()) != nf) {
    return Invalid(absl::StrCat("face_part: expected ", nf, " entries (one per face), got ",
                                face_part.size()));
  }
  for (int f = 0; f < nf; ++f) {
    if (face_part[f] < 0 || face_part[f] >= nb) {
      return Invalid(
          absl::StrCat("face_part[", f, "] = ", face_part[f], " is out of range [0, ", nb, ")"));
    }
  }
  for (int f = 0; f < nf; ++f) {
    const int g = face_mirror[f];
    if (face_part[g] != parts.mirror[face_part[f]]) {
      return Invalid(absl::StrCat("face_part[", g, "] = ", face_part[g], " but face ", g,
                                  " mirrors face ", f, " of part ", face_part[f],
                                  ", so it must be part ", parts.mirror[face_part[f]]));
    }
  }

  // Joints.
  if (joints.rows() != nb) {
    return Invalid(
        absl::StrCat("joints: expected ", nb, " rows (one per part), got ", joints.rows()));
  }
  for (int b = 0; b < nb; ++b) {
    if (!joints.row(b).allFinite()) return Invalid(absl::StrCat("joints(", b, ") is not finite"));
  }
  for (int b = 0; b < nb; ++b) {
    const int m = parts.mirror[b];
    const double d = (A * joints.row(m).transpose() - joints.row(b).transpose()).norm();
    if (!(d <= tolerance_m)) {
      return Invalid(absl::StrCat("joints(", b, "): A * joints(", m, ") is ", d,
                                  " m away, tolerance ", tolerance_m, " m"));
    }
  }

  // Skinning weights.
  if (static_cast<int>(skin_weights.size()) != nv) {
    return Invalid(absl::StrCat("skin_weights: expected ", nv, " lists (one per vertex), got ",
                                skin_weights.size()));
  }
  for (int i = 0; i < nv; ++i) {
    const std::vector<SkinInfluence>& list = skin_weights[i];
    if (list.empty()) return Invalid(absl::StrCat("skin_weights[", i, "] is empty"));
    double sum = 0.0;
    for (size_t k = 0; k < list.size(); ++k) {
      const SkinInfluence& s = list[k];
      if (s.part < 0 || s.part >= nb) {
        return Invalid(absl::StrCat("skin_weights[", i, "][", k, "].part = ", s.part,
                                    " is out of range [0, ", nb, ")"));
      }
      if (!std::isfinite(s.weight) || s.weight < 0.0) {
        return Invalid(absl::StrCat("skin_weights[", i, "][", k, "].weight = ", s.weight,
                                    ": weights must be finite and >= 0"));
      }
      for (size_t l = 0; l < k; ++l) {
        if (list[l].part == s.part) {
          return Invalid(absl::StrCat("skin_weights[", i, "]: part ", s.part, " appears twice"));
        }
      }
      sum += s.weight;
    }
    if (!(std::abs(sum - 1.0) <= kWeightSumTolerance)) {
      return Invalid(absl::StrCat("skin_weights[", i, "]: weights sum to ", sum,
                                  ", expected 1 (tolerance ", kWeightSumTolerance, ")"));
    }
  }
  for (int i = 0; i < nv; ++i) {
    const int m = vertex_mirror[i];
    if (m < i) continue;
    const auto mine = SortedInfluences(skin_weights[i], &parts.mirror);
    const auto theirs = SortedInfluences(skin_weights[m], nullptr);
    bool same = mine.size() == theirs.size();
    for (size_t k = 0; same && k < mine.size(); ++k) {
      same = mine[k].first == theirs[k].first &&
             std::abs(mine[k].second - theirs[k].second) <= kWeightMirrorTolerance;
    }
    if (!same) {
      return Invalid(absl::StrCat("skin_weights[", m, "] do not mirror skin_weights[", i,
                                  "] (vertex ", m, " is the mirror of vertex ", i,
                                  "; parts map through parts.mirror)"));
    }
  }
  return absl::OkStatus();
}

// A map that does not fit the mesh gives an empty result (and SymmetryError NaN) instead of
// reading out of bounds.
Vertices MirrorMesh(const Vertices& vertices, const std::vector<int>& vertex_mirror) {
  const int n = static_cast<int>(vertices.rows());
  if (static_cast<int>(vertex_mirror.size()) != n) return Vertices();
  Vertices out(n, 3);
  for (int i = 0; i < n; ++i) {
    const int m = vertex_mirror[i];
    if (m < 0 || m >= n) return Vertices();
    out(i, 0) = -vertices(m, 0);
    out(i, 1) = vertices(m, 1);
    out(i, 2) = vertices(m, 2);
  }
  return out;
}

double SymmetryError(const Vertices& vertices, const std::vector<int>& vertex_mirror) {
  const int n = static_cast<int>(vertices.rows());
  if (n == 0 || static_cast<int>(vertex_mirror.size()) != n) {
    return std::numeric_limits<double>::quiet_NaN();
  }
  double sum = 0.0;
  for (int i = 0; i < n; ++i) {
    const int m = vertex_mirror[i];
    if (m < 0 || m >= n) return std::numeric_limits<double>::quiet_NaN();
    const Eigen::Vector3d mirrored(-vertices(m, 0), vertices(m, 1), vertices(m, 2));
    sum += (mirrored - vertices.row(i).transpose()).norm();
  }
  return sum / n;
}

}  // namespace symscape
