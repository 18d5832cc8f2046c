// The toy body: a union of boxes on a voxel grid symmetric about x = 0.
#include "testutil/toy_body.h"

#include <algorithm>
#include <array>
#include <cmath>
#include <cstdint>
#include <map>
#include <random>
#include <string>
#include <utility>
#include <vector>

#include "absl/strings/str_cat.h"

namespace symscape::testutil {
namespace {

// Part indices of DefaultPartTree().
enum Part : int {
  kPelvis = 0,
  kAbdomen = 1,
  kChest = 2,
  kNeck = 3,
  kHead = 4,
  kUpperArmL = 5,
  kForearmL = 6,
  kHandL = 7,
  kUpperArmR = 8,
  kThighL = 11,
  kShinL = 12,
  kFootL = 13,
};

// A box of voxels in layout units, half-open [x0, x1) × [y0, y1) × [z0, z1), x0 >= 0. Centre parts
// are given for x >= 0 and mirrored onto themselves, left parts (.L) mirrored onto .R.
struct Box {
  int part;
  int x0, x1, y0, y1, z0, z1;
};

constexpr Box kBoxes[] = {
    {kPelvis, 0, 7, 32, 38, -4, 4},     {kAbdomen, 0, 6, 38, 45, -4, 4},
    {kChest, 0, 7, 45, 56, -4, 5},      {kNeck, 0, 2, 56, 59, -1, 2},
    {kHead, 0, 4, 59, 68, -3, 4},       {kUpperArmL, 7, 19, 51, 55, -2, 2},
    {kForearmL, 19, 29, 51, 54, -2, 2}, {kHandL, 29, 35, 51, 54, -1, 1},
    {kThighL, 1, 7, 17, 32, -3, 3},     {kShinL, 2, 7, 3, 17, -2, 3},
    {kFootL, 2, 7, 0, 3, -2, 8},
};

// Grid extent in layout units (cells), with a margin of one cell around the body.
constexpr int kMinX = -36, kMaxX = 36, kMinY = -1, kMaxY = 69, kMinZ = -5, kMaxZ = 9;

// A joint of a centre or left part: the rectangle where the part meets its parent, in layout
// units (the coordinate along `axis` is fixed: lo[axis] == hi[axis]), the direction from the
// parent into the part (axis, sign), and the blend radius along that direction. For the root
// the rectangle is a ring around the pelvis at mid-height.
struct JointSpec {
  int part;
  std::array<double, 3> lo, hi;
  int axis;
  double sign;
  double blend_radius_m;
};

const JointSpec kJoints[] = {
    {kPelvis, {-7, 35, -4}, {7, 35, 4}, 1, +1, 0.05},
    {kAbdomen, {-6, 38, -4}, {6, 38, 4}, 1, +1, 0.05},
    {kChest, {-6, 45, -4}, {6, 45, 4}, 1, +1, 0.05},
    {kNeck, {-2, 56, -1}, {2, 56, 2}, 1, +1, 0.03},
    {kHead, {-2, 59, -1}, {2, 59, 2}, 1, +1, 0.03},
    {kUpperArmL, {7, 51, -2}, {7, 55, 2}, 0, +1, 0.05},
    {kForearmL, {19, 51, -2}, {19, 54, 2}, 0, +1, 0.05},
    {kHandL, {29, 51, -1}, {29, 54, 1}, 0, +1, 0.04},
    {kThighL, {1, 32, -3}, {7, 32, 3}, 1, -1, 0.05},
    {kShinL, {2, 17, -2}, {7, 17, 3}, 1, -1, 0.05},
    {kFootL, {2, 3, -2}, {7, 3, 3}, 1, -1, 0.04},
};

// Beyond the contact rectangle the blend fades out over this distance from the joint's axis.
constexpr double kRadialFadeM = 0.05;

// Sign of entry (r, c) of a 3x3 matrix under M ↦ A M A (A = diag(-1, 1, 1)).
double MirrorSign(int r, int c) { return ((r == 0) != (c == 0)) ? -1.0 : 1.0; }
double MirrorSign9(int e) { return MirrorSign(e / 3, e % 3); }

double SmoothStep(double u) {
  u = std::clamp(u, 0.0, 1.0);
  return u * u * (3.0 - 2.0 * u);
}

// Everything the template builder knows, kept for the model builder.
struct ToyJoint {
  Eigen::Vector3d position;   // metres
  Eigen::Vector3d direction;  // unit, from the parent into the part
  double blend_radius_m = 0;
  double inner_radius_m = 0;  // full blending up to this distance from the axis
  std::vector<int> ring;      // regressor vertices
};

struct ToyBuild {
  BodyTemplate body;
  std::vector<ToyJoint> joints;  // |B|
  std::vector<int> side;         // per vertex: +1 for x > 0, 0 on x = 0, -1 for x < 0
};

class Grid {
 public:
  explicit Grid(int res)
      : res_(res),
        nx_((kMaxX - kMinX) * res),
        ny_((kMaxY - kMinY) * res),
        nz_((kMaxZ - kMinZ) * res),
        cells_(static_cast<size_t>(nx_) * ny_ * nz_, -1) {}

  // Cell (i, j, k) spans [i, i+1) h × ... with h = unit / res.
  int Get(int i, int j, int k) const {
    const int a = i - kMinX * res_, b = j - kMinY * res_, c = k - kMinZ * res_;
    if (a < 0 || b < 0 || c < 0 || a >= nx_ || b >= ny_ || c >= nz_) return -1;
    return cells_[(static_cast<size_t>(a) * ny_ + b) * nz_ + c];
  }
  void Set(int i, int j, int k, int part) {
    const int a = i - kMinX * res_, b = j - kMinY * res_, c = k - kMinZ * res_;
    cells_[(static_cast<size_t>(a) * ny_ + b) * nz_ + c] = static_cast<int8_t>(part);
  }
  int res() const { return res_; }
  // Cell ranges in voxel units.
  int i_begin() const { return kMinX * res_; }
  int i_end() const { return kMaxX * res_; }
  int j_begin() const { return kMinY * res_; }
  int j_end() const { return kMaxY * res_; }
  int k_begin() const { return kMinZ * res_; }
  int k_end() const { return kMaxZ * res_; }

 private:
  int res_, nx_, ny_, nz_;
  std::vector<int8_t> cells_;
};

// Grid points (corners) to vertex indices.
class PointIndex {
 public:
  explicit PointIndex(int res)
      : res_(res),
        nx_((kMaxX - kMinX) * res + 1),
        ny_((kMaxY - kMinY) * res + 1),
        nz_((kMaxZ - kMinZ) * res + 1),
        index_(static_cast<size_t>(nx_) * ny_ * nz_, -1) {}

  int& At(const std::array<int, 3>& p) {
    return index_[(static_cast<size_t>(p[0] - kMinX * res_) * ny_ + (p[1] - kMinY * res_)) * nz_ +
                  (p[2] - kMinZ * res_)];
  }
  int Find(const std::array<int, 3>& p) const {
    const int a = p[0] - kMinX * res_, b = p[1] - kMinY * res_, c = p[2] - kMinZ * res_;
    if (a < 0 || b < 0 || c < 0 || a >= nx_ || b >= ny_ || c >= nz_) return -1;
    return index_[(static_cast<size_t>(a) * ny_ + b) * nz_ + c];
  }

 private:
  int res_, nx_, ny_, nz_;
  std::vector<int> index_;
};

ToyBuild BuildToy(int res) {
  res = std::max(1, res);
  const double h = kToyUnitM / res;
  const PartTree tree = DefaultPartTree();
  const int nb = tree.size();

  // 1. Voxels: each box on the x >= 0 side, mirrored (cell i ↔ cell −1−i).
  Grid grid(res);
  for (const Box& box : kBoxes) {
    for (int i = box.x0 * res; i < box.x1 * res; ++i) {
      for (int j = box.y0 * res; j < box.y1 * res; ++j) {
        for (int k = box.z0 * res; k < box.z1 * res; ++k) {
          grid.Set(i, j, k, box.part);
          grid.Set(-1 - i, j, k, tree.mirror[box.part]);
        }
      }
    }
  }

  // 2. Boundary quads of the cells with i >= 0 (the x >= 0 half; no boundary quad lies in the
  // plane x = 0 because the voxel set is symmetric), each triangle followed by its mirror.
  ToyBuild out;
  BodyTemplate& body = out.body;
  body.parts = tree;
  std::vector<Eigen::Vector3d> positions;
  std::vector<int> vertex_mirror;
  std::vector<std::array<int, 3>> faces;
  std::vector<int> face_part;
  PointIndex points(res);
  auto vertex = [&](const std::array<int, 3>& p) {
    int& id = points.At(p);
    if (id >= 0) return id;
    id = static_cast<int>(positions.size());
    positions.emplace_back(p[0] * h, p[1] * h, p[2] * h);
    vertex_mirror.push_back(id);
    if (p[0] != 0) {
      const std::array<int, 3> q = {-p[0], p[1], p[2]};
      int& mid = points.At(q);
      mid = static_cast<int>(positions.size());
      positions.emplace_back(-(p[0] * h), p[1] * h, p[2] * h);
      vertex_mirror.back() = mid;
      vertex_mirror.push_back(id);
    }
    return id;
  };
  auto add_triangle = [&](int a, int b, int c, int part) {
    faces.push_back({a, b, c});
    face_part.push_back(part);
    // σf: (σa, σc, σb), same first vertex, winding flipped.
    faces.push_back({vertex_mirror[a], vertex_mirror[c], vertex_mirror[b]});
    face_part.push_back(tree.mirror[part]);
  };
  for (int i = 0; i < grid.i_end(); ++i) {
    for (int j = grid.j_begin(); j < grid.j_end(); ++j) {
      for (int k = grid.k_begin(); k < grid.k_end(); ++k) {
        const int part = grid.Get(i, j, k);
        if (part < 0) continue;
        const std::array<int, 3> cell = {i, j, k};
        for (int axis = 0; axis < 3; ++axis) {
          for (int sign : {-1, +1}) {
            std::array<int, 3> nb_cell = cell;
            nb_cell[axis] += sign;
            if (grid.Get(nb_cell[0], nb_cell[1], nb_cell[2]) >= 0) continue;
            // Corners counter-clockwise seen from outside: (b, c) = the next two axes, b × c =
            // axis.
            const int ab = (axis + 1) % 3, ac = (axis + 2) % 3;
            std::array<int, 3> base = cell;
            if (sign > 0) base[axis] += 1;
            std::array<std::array<int, 3>, 4> q = {base, base, base, base};
            const int u = sign > 0 ? ab : ac, v = sign > 0 ? ac : ab;
            q[1][u] += 1;
            q[2][u] += 1;
            q[2][v] += 1;
            q[3][v] += 1;
            int id[4];
            for (int m = 0; m < 4; ++m) id[m] = vertex(q[m]);
            // Alternate the diagonal in a checkerboard for less directional bias.
            if (((base[0] + base[1] + base[2]) & 1) == 0) {
              add_triangle(id[0], id[1], id[2], part);
              add_triangle(id[0], id[2], id[3], part);
            } else {
              add_triangle(id[1], id[2], id[3], part);
              add_triangle(id[1], id[3], id[0], part);
            }
          }
        }
      }
    }
  }

  const int nv = static_cast<int>(positions.size());
  const int nf = static_cast<int>(faces.size());
  body.vertices.resize(nv, 3);
  for (int i = 0; i < nv; ++i) body.vertices.row(i) = positions[i].transpose();
  body.faces.resize(nf, 3);
  body.face_mirror.resize(nf);
  for (int f = 0; f < nf; ++f) {
    for (int k = 0; k < 3; ++k) body.faces(f, k) = faces[f][k];
    body.face_mirror[f] = f ^ 1;
  }
  body.vertex_mirror = vertex_mirror;
  body.face_part = face_part;
  out.side.resize(nv);
  for (int i = 0; i < nv; ++i) {
    out.side[i] = positions[i].x() > 0 ? 1 : (positions[i].x() < 0 ? -1 : 0);
  }

  // 3. Joints: contact-rectangle centres; the regressor ring is the rectangle's border.
  out.joints.resize(nb);
  const Eigen::Matrix3d A = MirrorMatrix();
  for (const JointSpec& spec : kJoints) {
    ToyJoint joint;
    for (int a = 0; a < 3; ++a) joint.position[a] = 0.5 * (spec.lo[a] + spec.hi[a]) * kToyUnitM;
    joint.direction = Eigen::Vector3d::Zero();
    joint.direction[spec.axis] = spec.sign;
    joint.blend_radius_m = spec.blend_radius_m;
    double half_diag2 = 0;
    for (int a = 0; a < 3; ++a) {
      const double half = 0.5 * (spec.hi[a] - spec.lo[a]) * kToyUnitM;
      half_diag2 += half * half;
    }
    joint.inner_radius_m = 1.1 * std::sqrt(half_diag2);
    // Border grid points of the rectangle (layout units × res are whole voxel corners).
    std::array<int, 3> lo, hi;
    for (int a = 0; a < 3; ++a) {
      lo[a] = static_cast<int>(std::lround(spec.lo[a] * res));
      hi[a] = static_cast<int>(std::lround(spec.hi[a] * res));
    }
    const int ab = (spec.axis + 1) % 3, ac = (spec.axis + 2) % 3;
    for (int p = lo[ab]; p <= hi[ab]; ++p) {
      for (int r = lo[ac]; r <= hi[ac]; ++r) {
        if (p != lo[ab] && p != hi[ab] && r != lo[ac] && r != hi[ac]) continue;
        std::array<int, 3> g = lo;
        g[ab] = p;
        g[ac] = r;
        const int id = points.Find(g);
        if (id >= 0) joint.ring.push_back(id);
      }
    }
    const int m = tree.mirror[spec.part];
    if (m != spec.part) {
      ToyJoint mirrored = joint;
      mirrored.position = A * joint.position;
      mirrored.direction = A * joint.direction;
      for (int& id : mirrored.ring) id = vertex_mirror[id];
      out.joints[m] = mirrored;
    } else {
      joint.position.x() = 0.0;
    }
    out.joints[spec.part] = joint;
  }
  body.joints.resize(nb, 3);
  for (int b = 0; b < nb; ++b) body.joints.row(b) = out.joints[b].position.transpose();

  // 4. Skin weights. The base part of a vertex is the lowest-numbered part among its faces
  // (parents come before children). Near one of the base part's joints (its own or a child's),
  // within the blend radius along the joint's direction and near its axis, the weight moves
  // smoothly to the other part of that joint. Computed for x >= 0 and mirrored; vertices on
  // x = 0 are symmetrised.
  std::vector<int> base_part(nv, nb);
  for (int f = 0; f < nf; ++f) {
    for (int k = 0; k < 3; ++k) {
      int& bp = base_part[faces[f][k]];
      bp = std::min(bp, face_part[f]);
    }
  }
  body.skin_weights.assign(nv, {});
  for (int i = 0; i < nv; ++i) {
    if (out.side[i] < 0) continue;
    const int b = base_part[i];
    const Eigen::Vector3d v = positions[i];
    int best = -1;
    double best_t = 0, best_abs_t = 0, best_rho = 0;
    for (int c = 1; c < nb; ++c) {
      if (c != b && tree.parent[c] != b) continue;
      const ToyJoint& J = out.joints[c];
      const Eigen::Vector3d d = v - J.position;
      const double t = d.dot(J.direction);
      const double rho = (d - t * J.direction).norm();
      if (std::abs(t) >= J.blend_radius_m || rho >= J.inner_radius_m + kRadialFadeM) continue;
      if (best < 0 || std::abs(t) < best_abs_t || (std::abs(t) == best_abs_t && rho < best_rho)) {
        best = c;
        best_t = t;
        best_abs_t = std::abs(t);
        best_rho = rho;
      }
    }
    std::map<int, double> w;
    if (best < 0) {
      w[b] = 1.0;
    } else {
      const ToyJoint& J = out.joints[best];
      const double s = SmoothStep(0.5 + best_t / (2.0 * J.blend_radius_m));  // child fraction
      const double g = 1.0 - SmoothStep((best_rho - J.inner_radius_m) / kRadialFadeM);
      const int parent = tree.parent[best];
      if (b == best) {
        w[parent] = (1.0 - s) * g;
        w[best] = 1.0 - w[parent];
      } else {
        w[best] = s * g;
        w[parent] = 1.0 - w[best];
      }
    }
    if (out.side[i] == 0) {
      std::map<int, double> sym;
      for (const auto& [p, x] : w) {
        sym[p] += 0.5 * x;
        sym[tree.mirror[p]] += 0.5 * x;
      }
      w = sym;
    }
    for (const auto& [p, x] : w) {
      if (x > 0.0) body.skin_weights[i].push_back({p, x});
    }
    if (out.side[i] > 0) {
      std::vector<SkinInfluence>& m = body.skin_weights[vertex_mirror[i]];
      for (const SkinInfluence& s : body.skin_weights[i])
        m.push_back({tree.mirror[s.part], s.weight});
      std::sort(m.begin(), m.end(),
                [](const SkinInfluence& x, const SkinInfluence& y) { return x.part < y.part; });
    }
  }
  return out;
}

// Random 3x3 matrix with N(0, 1) entries, row-major.
std::array<double, 9> RandomMatrix(std::mt19937& rng) {
  std::normal_distribution<double> normal;
  std::array<double, 9> m;
  for (double& x : m) x = normal(rng);
  return m;
}

// Orthonormalises `rows` (each of length n) in place by modified Gram-Schmidt; returns false when
// row `r` is (numerically) dependent on the ones before it.
bool OrthonormaliseRow(std::vector<std::vector<double>>& rows, size_t r) {
  std::vector<double>& x = rows[r];
  double norm0 = 0;
  for (double v : x) norm0 += v * v;
  norm0 = std::sqrt(norm0);
  if (norm0 == 0) return false;
  for (size_t q = 0; q < r; ++q) {
    const std::vector<double>& y = rows[q];
    double dot = 0;
    for (size_t i = 0; i < x.size(); ++i) dot += x[i] * y[i];
    for (size_t i = 0; i < x.size(); ++i) x[i] -= dot * y[i];
  }
  double norm = 0;
  for (double v : x) norm += v * v;
  norm = std::sqrt(norm);
  if (norm < 1e-6 * norm0) return false;
  for (double& v : x) v /= norm;
  return true;
}

struct FaceGeometry {
  std::vector<int> primary;               // faces f with f < σf
  std::vector<Eigen::Vector3d> centroid;  // |F|
  Eigen::Vector3d lo, hi;                 // bounding box
};

FaceGeometry ComputeFaceGeometry(const BodyTemplate& body) {
  FaceGeometry g;
  const int nf = body.num_faces();
  g.centroid.resize(nf);
  for (int f = 0; f < nf; ++f) {
    g.centroid[f] = (body.vertices.row(body.faces(f, 0)) + body.vertices.row(body.faces(f, 1)) +
                     body.vertices.row(body.faces(f, 2)))
                        .transpose() /
                    3.0;
    if (f < body.face_mirror[f]) g.primary.push_back(f);
  }
  g.lo = body.vertices.colwise().minCoeff().transpose();
  g.hi = body.vertices.colwise().maxCoeff().transpose();
  return g;
}

// A smooth field of 3x3 matrices on the primary faces: Gaussian bumps (radius 0.15 m) of random
// matrices at random centres plus their mirror images (parity +1: symmetric, −1: antisymmetric).
// The returned vector is full length (9|F|), with the mirror faces set to ±A X A exactly.
std::vector<double> RandomBumpField(const BodyTemplate& body, const FaceGeometry& g, int parity,
                                    std::mt19937& rng) {
  constexpr int kBumps = 4;
  constexpr double kRadius = 0.15;
  std::uniform_real_distribution<double> uniform(0.0, 1.0);
  std::array<Eigen::Vector3d, kBumps> centre;
  std::array<std::array<double, 9>, kBumps> value;
  for (int m = 0; m < kBumps; ++m) {
    for (int a = 0; a < 3; ++a) centre[m][a] = g.lo[a] + uniform(rng) * (g.hi[a] - g.lo[a]);
    value[m] = RandomMatrix(rng);
  }
  const int nf = body.num_faces();
  std::vector<double> field(9 * static_cast<size_t>(nf), 0.0);
  for (int f : g.primary) {
    double* x = &field[9 * static_cast<size_t>(f)];
    for (int m = 0; m < kBumps; ++m) {
      const Eigen::Vector3d mc(-centre[m].x(), centre[m].y(), centre[m].z());
      const double w1 =
          std::exp(-(g.centroid[f] - centre[m]).squaredNorm() / (2 * kRadius * kRadius));
      const double w2 = std::exp(-(g.centroid[f] - mc).squaredNorm() / (2 * kRadius * kRadius));
      for (int e = 0; e < 9; ++e)
        x[e] += w1 * value[m][e] + parity * w2 * MirrorSign9(e) * value[m][e];
    }
  }
  return field;
}

// Sets the mirror face of every primary face to parity · A X_f A (exact sign flips).
void MirrorFaceField(const BodyTemplate& body, const FaceGeometry& g, int parity,
                     std::vector<double>* field) {
  for (int f : g.primary) {
    const size_t src = 9 * static_cast<size_t>(f);
    const size_t dst = 9 * static_cast<size_t>(body.face_mirror[f]);
    for (int e = 0; e < 9; ++e) (*field)[dst + e] = parity * MirrorSign9(e) * (*field)[src + e];
  }
}

// Builds `count` orthonormal face fields: the `fixed` ones first (in order, skipping dependent
// ones), then random bump fields.
std::vector<std::vector<double>> FaceBasis(const BodyTemplate& body, const FaceGeometry& g,
                                           std::vector<std::vector<double>> fixed, int count,
                                           int parity, std::mt19937& rng) {
  std::vector<std::vector<double>> rows;
  size_t next_fixed = 0;
  int attempts = 0;
  while (static_cast<int>(rows.size()) < count && attempts < 4 * count + 16) {
    ++attempts;
    if (next_fixed < fixed.size()) {
      rows.push_back(std::move(fixed[next_fixed++]));
    } else {
      rows.push_back(RandomBumpField(body, g, parity, rng));
    }
    MirrorFaceField(body, g, parity, &rows.back());
    if (!OrthonormaliseRow(rows, rows.size() - 1)) {
      rows.pop_back();
      continue;
    }
    MirrorFaceField(body, g, parity, &rows.back());  // re-tie exactly after the rounding
  }
  return rows;
}

void FillShapeSpace(const BodyTemplate& body, const FaceGeometry& g, const ModelData& data,
                    const ToyModelOptions& options, std::mt19937& rng, ModelData* out) {
  const int nf = body.num_faces();
  const PartTree& tree = body.parts;
  // Per-part diagonal patterns, blended over the face's parts by W for smoothness.
  auto part_field = [&](auto diag_of_part) {
    std::vector<double> field(9 * static_cast<size_t>(nf), 0.0);
    for (int f : g.primary) {
      for (int s = 0; s < kMaxBlendParts; ++s) {
        const int b = data.blend_parts(f, s);
        if (b < 0) continue;
        const Eigen::Vector3d d = diag_of_part(b);
        for (int a = 0; a < 3; ++a) field[9 * f + 4 * a] += data.blend_weights(f, s) * d[a];
      }
    }
    return field;
  };
  auto name_starts = [&](int b, const char* prefix) { return tree.names[b].rfind(prefix, 0) == 0; };
  std::vector<std::vector<double>> fixed;
  {
    std::vector<double> uniform(9 * static_cast<size_t>(nf), 0.0);
    for (int f = 0; f < nf; ++f) uniform[9 * f] = uniform[9 * f + 4] = uniform[9 * f + 8] = 1.0;
    fixed.push_back(std::move(uniform));
  }
  fixed.push_back(part_field([&](int b) {  // girth: scale the cross-section
    if (name_starts(b, "upperarm") || name_starts(b, "forearm") || name_starts(b, "hand")) {
      return Eigen::Vector3d(0.0, 1.0, 1.0);
    }
    if (name_starts(b, "foot")) return Eigen::Vector3d(1.0, 1.0, 0.0);
    return Eigen::Vector3d(1.0, 0.0, 1.0);
  }));
  fixed.push_back(part_field([&](int b) {  // limb length
    if (name_starts(b, "upperarm") || name_starts(b, "forearm"))
      return Eigen::Vector3d(1.0, 0.0, 0.0);
    if (name_starts(b, "thigh") || name_starts(b, "shin")) return Eigen::Vector3d(0.0, 1.0, 0.0);
    return Eigen::Vector3d(0.0, 0.0, 0.0);
  }));
  fixed.push_back(part_field([&](int b) {  // torso length
    return (b == kPelvis || b == kAbdomen || b == kChest) ? Eigen::Vector3d(0.0, 1.0, 0.0)
                                                          : Eigen::Vector3d(0.0, 0.0, 0.0);
  }));

  const double unit = std::sqrt(3.0 * nf);
  const auto sym = FaceBasis(body, g, std::move(fixed), options.num_shape_components, +1, rng);
  out->shape_basis.resize(static_cast<int>(sym.size()), 9 * nf);
  out->shape_variances.resize(static_cast<int>(sym.size()));
  for (size_t s = 0; s < sym.size(); ++s) {
    for (int e = 0; e < 9 * nf; ++e) out->shape_basis(s, e) = static_cast<float>(sym[s][e]);
    const double sd = 0.04 * unit / (1.0 + s);
    out->shape_variances[s] = static_cast<float>(sd * sd);
  }
  const int num_asym =
      options.variant == Variant::kSymmetric ? std::max(0, options.num_asym_components) : 0;
  const auto asym = FaceBasis(body, g, {}, num_asym, -1, rng);
  out->asym_basis.resize(static_cast<int>(asym.size()), 9 * nf);
  out->asym_variances.resize(static_cast<int>(asym.size()));
  for (size_t s = 0; s < asym.size(); ++s) {
    for (int e = 0; e < 9 * nf; ++e) out->asym_basis(s, e) = static_cast<float>(asym[s][e]);
    const double sd = 0.01 * unit / (1.0 + s);
    out->asym_variances[s] = static_cast<float>(sd * sd);
  }
}

void FillVertexSpace(const ToyBuild& toy, const ToyModelOptions& options, std::mt19937& rng,
                     ModelData* out) {
  const BodyTemplate& body = toy.body;
  const int nv = body.num_vertices();
  const int nb = body.num_parts();
  const Eigen::Matrix3d A = MirrorMatrix();
  std::uniform_real_distribution<double> uniform(0.0, 1.0);
  std::normal_distribution<double> normal;
  const Eigen::Vector3d lo = body.vertices.colwise().minCoeff().transpose();
  const Eigen::Vector3d hi = body.vertices.colwise().maxCoeff().transpose();

  // Mirrors the x >= 0 half onto the x < 0 half exactly; on x = 0 keeps only the components
  // allowed by the parity (d = parity · A d).
  auto tie = [&](std::vector<double>* d, double parity) {
    for (int i = 0; i < nv; ++i) {
      if (toy.side[i] > 0) {
        const int m = body.vertex_mirror[i];
        (*d)[3 * m] = -parity * (*d)[3 * i];
        (*d)[3 * m + 1] = parity * (*d)[3 * i + 1];
        (*d)[3 * m + 2] = parity * (*d)[3 * i + 2];
      } else if (toy.side[i] == 0) {
        if (parity > 0) {
          (*d)[3 * i] = 0.0;
        } else {
          (*d)[3 * i + 1] = (*d)[3 * i + 2] = 0.0;
        }
      }
    }
  };

  // Shape: uniform scale about the root joint, then random smooth symmetric displacements.
  const int K = std::max(0, options.num_shape_components);
  std::vector<std::vector<double>> rows;
  int attempts = 0;
  while (static_cast<int>(rows.size()) < K && attempts < 4 * K + 16) {
    ++attempts;
    std::vector<double> d(3 * static_cast<size_t>(nv), 0.0);
    if (rows.empty()) {
      const Eigen::Vector3d c = body.joints.row(0).transpose();
      for (int i = 0; i < nv; ++i) {
        for (int a = 0; a < 3; ++a) d[3 * i + a] = body.vertices(i, a) - c[a];
      }
    } else {
      constexpr double kRadius = 0.2;
      for (int m = 0; m < 4; ++m) {
        Eigen::Vector3d centre, value;
        for (int a = 0; a < 3; ++a) centre[a] = lo[a] + uniform(rng) * (hi[a] - lo[a]);
        for (int a = 0; a < 3; ++a) value[a] = normal(rng);
        const Eigen::Vector3d mc = A * centre, mv = A * value;
        for (int i = 0; i < nv; ++i) {
          if (toy.side[i] < 0) continue;
          const Eigen::Vector3d v = body.vertices.row(i).transpose();
          const double w1 = std::exp(-(v - centre).squaredNorm() / (2 * kRadius * kRadius));
          const double w2 = std::exp(-(v - mc).squaredNorm() / (2 * kRadius * kRadius));
          for (int a = 0; a < 3; ++a) d[3 * i + a] += w1 * value[a] + w2 * mv[a];
        }
      }
    }
    tie(&d, +1.0);
    rows.push_back(std::move(d));
    if (!OrthonormaliseRow(rows, rows.size() - 1)) {
      rows.pop_back();
      continue;
    }
    tie(&rows.back(), +1.0);
  }
  const double unit = std::sqrt(3.0 * nv) * 0.3;  // ~0.3 m: the typical distance from the root
  out->vertex_mean_offset = VerticesF::Zero(nv, 3);
  out->vertex_basis.resize(static_cast<int>(rows.size()), 3 * nv);
  out->shape_variances.resize(static_cast<int>(rows.size()));
  for (size_t s = 0; s < rows.size(); ++s) {
    for (int e = 0; e < 3 * nv; ++e) out->vertex_basis(s, e) = static_cast<float>(rows[s][e]);
    const double sd = 0.04 * unit / (1.0 + s);
    out->shape_variances[s] = static_cast<float>(sd * sd);
  }

  // Pose correctives: row 9 (c − 1) + i, P_{c,i}(v) = G_{c,i} exp(−|v − j_c|² / 2 (0.12 m)²),
  // tied by P_{σc,i}(σv) = s_i A P_{c,i}(v).
  out->vertex_pose_basis.resize(9 * (nb - 1), 3 * nv);
  out->vertex_pose_basis.setZero();
  if (options.pose_coeff_scale > 0) {
    constexpr double kRadius = 0.12;
    for (int c = 1; c < nb; ++c) {
      const int mc = body.parts.mirror[c];
      if (mc < c) continue;
      const Eigen::Vector3d j = body.joints.row(c).transpose();
      for (int i9 = 0; i9 < 9; ++i9) {
        const double si = MirrorSign9(i9);
        Eigen::Vector3d G;
        for (int a = 0; a < 3; ++a) G[a] = options.pose_coeff_scale * normal(rng);
        if (mc == c) G = 0.5 * (G + si * (A * G));
        std::vector<double> d(3 * static_cast<size_t>(nv), 0.0);
        for (int i = 0; i < nv; ++i) {
          if (mc == c && toy.side[i] < 0) continue;
          const Eigen::Vector3d v = body.vertices.row(i).transpose();
          const double w = std::exp(-(v - j).squaredNorm() / (2 * kRadius * kRadius));
          for (int a = 0; a < 3; ++a) d[3 * i + a] = w * G[a];
        }
        if (mc == c) tie(&d, si);
        for (int e = 0; e < 3 * nv; ++e) {
          out->vertex_pose_basis(9 * (c - 1) + i9, e) = static_cast<float>(d[e]);
        }
        if (mc != c) {
          for (int i = 0; i < nv; ++i) {
            const int m = body.vertex_mirror[i];
            for (int a = 0; a < 3; ++a) {
              const float x = out->vertex_pose_basis(9 * (c - 1) + i9, 3 * i + a);
              out->vertex_pose_basis(9 * (mc - 1) + i9, 3 * m + a) =
                  static_cast<float>(si * (a == 0 ? -1.0 : 1.0)) * x;
            }
          }
        }
      }
    }
  }
}

}  // namespace

BodyTemplate MakeToyTemplate(int resolution) { return BuildToy(resolution).body; }

ModelData MakeToyModelData(int num_shape_components, uint32_t seed) {
  ToyModelOptions options;
  options.num_shape_components = num_shape_components;
  options.seed = seed;
  return MakeToyModelData(options);
}

ModelData MakeToyModelData(const ToyModelOptions& options) {
  ToyBuild toy = BuildToy(options.resolution);
  std::mt19937 rng(options.seed);
  ModelData data;
  data.variant = options.variant;
  const BodyTemplate& body = toy.body;
  const PartTree& tree = body.parts;
  const int nf = body.num_faces();
  const int nb = tree.size();
  const FaceGeometry g = ComputeFaceGeometry(body);

  // Joint regressor: equal weights on each joint's ring.
  for (int b = 0; b < nb; ++b) {
    const auto& ring = toy.joints[b].ring;
    for (int id : ring) {
      data.joint_regressor.push_back({b, id, 1.0f / static_cast<float>(ring.size())});
    }
  }

  // W (Eq. 1 blend): average of the vertex weights, at most kMaxBlendParts, tied by
  // w_{σf,σb} = w_{f,b} (Eq. 2).
  data.blend_parts.setConstant(nf, kMaxBlendParts, -1);
  data.blend_weights.setZero(nf, kMaxBlendParts);
  for (int f : g.primary) {
    std::vector<std::pair<int, double>> w;  // (part, weight)
    if (options.variant == Variant::kScape) {
      w.emplace_back(body.face_part[f], 1.0);
    } else {
      std::map<int, double> sum;
      for (int k = 0; k < 3; ++k) {
        for (const SkinInfluence& s : body.skin_weights[body.faces(f, k)]) {
          sum[s.part] += s.weight / 3.0;
        }
      }
      w.assign(sum.begin(), sum.end());
      std::sort(w.begin(), w.end(), [](const auto& x, const auto& y) {
        return x.second != y.second ? x.second > y.second : x.first < y.first;
      });
      if (w.size() > kMaxBlendParts) w.resize(kMaxBlendParts);
      double total = 0;
      for (const auto& [p, x] : w) total += x;
      for (auto& [p, x] : w) x /= total;
    }
    const int m = body.face_mirror[f];
    for (size_t s = 0; s < w.size(); ++s) {
      data.blend_parts(f, s) = w[s].first;
      data.blend_weights(f, s) = static_cast<float>(w[s].second);
      data.blend_parts(m, s) = tree.mirror[w[s].first];
      data.blend_weights(m, s) = data.blend_weights(f, s);
    }
  }

  // face_joints: the nearest joints among the face part's own and its children's.
  data.face_joints.setConstant(nf, kJointsPerFace, -1);
  for (int f : g.primary) {
    const int p = body.face_part[f];
    std::vector<std::pair<double, int>> candidates;
    for (int c = 1; c < nb; ++c) {
      if (c == p || tree.parent[c] == p) {
        candidates.emplace_back((g.centroid[f] - body.joints.row(c).transpose()).norm(), c);
      }
    }
    std::sort(candidates.begin(), candidates.end());
    for (int j = 0; j < kJointsPerFace && j < static_cast<int>(candidates.size()); ++j) {
      data.face_joints(f, j) = candidates[j].second;
      data.face_joints(body.face_mirror[f], j) = tree.mirror[candidates[j].second];
    }
  }

  // Pose-dependent deformation (Eq. 1, Q) with the symmetry tie of Eq. 3 / model.md:
  // Q^{j,i}_{σf} = s_i A Q^{j,i}_f A.
  // (kVertex models keep Q = I and S⁰ = I on their faces, as the trainer writes them.)
  data.pose_coeffs.setZero(nf, kQCoeffsPerFace);
  data.shape_mean.setZero(nf, 9);
  for (int f = 0; f < nf; ++f) {
    data.pose_coeffs(f, 0) = data.pose_coeffs(f, 4) = data.pose_coeffs(f, 8) = 1.0f;
    data.shape_mean(f, 0) = data.shape_mean(f, 4) = data.shape_mean(f, 8) = 1.0f;
  }
  if (options.variant != Variant::kVertex) {
    if (options.pose_coeff_scale > 0) {
      std::vector<std::array<std::array<double, 9>, 9>> G(nb);  // G[c][i] row-major 3x3
      for (int c = 1; c < nb; ++c) {
        const int mc = tree.mirror[c];
        if (mc < c) continue;
        for (int i = 0; i < 9; ++i) {
          G[c][i] = RandomMatrix(rng);
          for (int e = 0; e < 9; ++e) {
            G[c][i][e] *= options.pose_coeff_scale;
            if (mc == c) G[c][i][e] *= 0.5 * (1.0 + MirrorSign9(i) * MirrorSign9(e));
          }
          if (mc != c) {
            for (int e = 0; e < 9; ++e) G[mc][i][e] = MirrorSign9(i) * MirrorSign9(e) * G[c][i][e];
          }
        }
      }
      constexpr double kRadius = 0.12;
      for (int f : g.primary) {
        const int m = body.face_mirror[f];
        for (int j = 0; j < kJointsPerFace; ++j) {
          const int c = data.face_joints(f, j);
          if (c < 0) continue;
          const double d2 = (g.centroid[f] - body.joints.row(c).transpose()).squaredNorm();
          const double falloff = std::exp(-d2 / (2 * kRadius * kRadius));
          for (int i = 0; i < 9; ++i) {
            for (int e = 0; e < 9; ++e) {
              const int col = 9 + 81 * j + 9 * i + e;
              const float q = static_cast<float>(G[c][i][e] * falloff);
              data.pose_coeffs(f, col) = q;
              data.pose_coeffs(m, col) = static_cast<float>(MirrorSign9(i) * MirrorSign9(e)) * q;
            }
          }
        }
      }
    }
    FillShapeSpace(body, g, data, options, rng, &data);
  } else {
    FillVertexSpace(toy, options, rng, &data);
  }
  data.body = std::move(toy.body);
  data.manifest_digest = "toy";
  data.training_info = absl::StrCat("{\"toy\": {\"seed\": ", options.seed,
                                    ", \"resolution\": ", options.resolution, "}}");
  return data;
}

Pose RandomPose(int num_parts, double max_angle_rad, double max_translation_m, uint32_t seed) {
  std::mt19937 rng(seed);
  std::normal_distribution<double> normal;
  std::uniform_real_distribution<double> uniform(0.0, 1.0);
  Pose pose = Pose::Rest(num_parts);
  for (Eigen::Vector3d& w : pose.rotations) {
    Eigen::Vector3d axis(normal(rng), normal(rng), normal(rng));
    if (axis.norm() < 1e-12) axis = Eigen::Vector3d::UnitX();
    w = axis.normalized() * (max_angle_rad * uniform(rng));
  }
  for (int a = 0; a < 3; ++a) pose.translation[a] = max_translation_m * (2.0 * uniform(rng) - 1.0);
  return pose;
}

ShapeParams RandomShape(const ModelData& data, int num_components, int num_asym_components,
                        uint32_t seed) {
  std::mt19937 rng(seed);
  std::normal_distribution<double> normal;
  ShapeParams shape;
  const int k = std::clamp(num_components, 0, static_cast<int>(data.shape_variances.size()));
  shape.coefficients.resize(k);
  for (int s = 0; s < k; ++s)
    shape.coefficients[s] = normal(rng) * std::sqrt(data.shape_variances[s]);
  const int ka = std::clamp(num_asym_components, 0, static_cast<int>(data.asym_variances.size()));
  shape.asym_coefficients.resize(ka);
  for (int s = 0; s < ka; ++s) {
    shape.asym_coefficients[s] = normal(rng) * std::sqrt(data.asym_variances[s]);
  }
  return shape;
}

Vertices SampleSurface(const Vertices& mesh, const Faces& faces, int num_points,
                       double noise_sigma_m, uint32_t seed) {
  std::mt19937 rng(seed);
  std::uniform_real_distribution<double> uniform(0.0, 1.0);
  std::normal_distribution<double> normal;
  const int nf = static_cast<int>(faces.rows());
  std::vector<double> cumulative(nf);
  double total = 0;
  for (int f = 0; f < nf; ++f) {
    const Eigen::Vector3d a = mesh.row(faces(f, 0)).transpose();
    const Eigen::Vector3d b = mesh.row(faces(f, 1)).transpose();
    const Eigen::Vector3d c = mesh.row(faces(f, 2)).transpose();
    total += 0.5 * (b - a).cross(c - a).norm();
    cumulative[f] = total;
  }
  Vertices points(std::max(0, num_points), 3);
  if (nf == 0 || total <= 0) return Vertices(0, 3);
  for (int n = 0; n < points.rows(); ++n) {
    const double r = uniform(rng) * total;
    const int f = static_cast<int>(std::min<ptrdiff_t>(
        std::lower_bound(cumulative.begin(), cumulative.end(), r) - cumulative.begin(), nf - 1));
    double u = uniform(rng), v = uniform(rng);
    if (u + v > 1) {
      u = 1 - u;
      v = 1 - v;
    }
    const Eigen::Vector3d a = mesh.row(faces(f, 0)).transpose();
    const Eigen::Vector3d b = mesh.row(faces(f, 1)).transpose();
    const Eigen::Vector3d c = mesh.row(faces(f, 2)).transpose();
    Eigen::Vector3d p = a + u * (b - a) + v * (c - a);
    if (noise_sigma_m > 0) {
      for (int k = 0; k < 3; ++k) p[k] += noise_sigma_m * normal(rng);
    }
    points.row(n) = p.transpose();
  }
  return points;
}

absl::Status CheckClosedManifold(const Faces& faces, int num_vertices) {
  const int nf = static_cast<int>(faces.rows());
  // Directed edges: each must occur once, with its reverse once.
  std::map<std::pair<int, int>, int> directed;
  for (int f = 0; f < nf; ++f) {
    for (int k = 0; k < 3; ++k) {
      const int a = faces(f, k), b = faces(f, (k + 1) % 3);
      if (a < 0 || a >= num_vertices || b < 0 || b >= num_vertices) {
        return absl::FailedPreconditionError(absl::StrCat("face ", f, " has a bad index"));
      }
      if (++directed[{a, b}] > 1) {
        return absl::FailedPreconditionError(
            absl::StrCat("directed edge (", a, ", ", b, ") occurs twice (face ", f, ")"));
      }
    }
  }
  for (const auto& [e, n] : directed) {
    if (directed.find({e.second, e.first}) == directed.end()) {
      return absl::FailedPreconditionError(
          absl::StrCat("edge (", e.first, ", ", e.second, ") is a border or flips orientation"));
    }
  }
  // Each vertex's faces form one fan: walking around the vertex through the next-edge map from
  // any incident face must visit all of them.
  std::vector<std::vector<int>> vertex_faces(num_vertices);
  for (int f = 0; f < nf; ++f) {
    for (int k = 0; k < 3; ++k) vertex_faces[faces(f, k)].push_back(f);
  }
  for (int v = 0; v < num_vertices; ++v) {
    if (vertex_faces[v].empty()) {
      return absl::FailedPreconditionError(absl::StrCat("vertex ", v, " is in no face"));
    }
    // For each incident face, the vertex after v; the fan goes from a face with (v, x, y) to the
    // face with (v, y, ·).
    std::map<int, int> next;  // x -> y for face (v, x, y)
    for (int f : vertex_faces[v]) {
      int k = 0;
      while (faces(f, k) != v) ++k;
      next[faces(f, (k + 1) % 3)] = faces(f, (k + 2) % 3);
    }
    const int start = next.begin()->first;
    int x = start;
    size_t steps = 0;
    do {
      auto it = next.find(x);
      if (it == next.end()) break;
      x = it->second;
      ++steps;
    } while (x != start && steps <= next.size());
    if (steps != vertex_faces[v].size() || x != start) {
      return absl::FailedPreconditionError(
          absl::StrCat("vertex ", v, " is non-manifold (its faces form more than one fan)"));
    }
  }
  // One piece.
  std::vector<int> label(num_vertices, -1);
  std::vector<std::vector<int>> adjacency(num_vertices);
  for (const auto& [e, n] : directed) adjacency[e.first].push_back(e.second);
  std::vector<int> stack = {0};
  label[0] = 0;
  int reached = 1;
  while (!stack.empty()) {
    const int v = stack.back();
    stack.pop_back();
    for (int w : adjacency[v]) {
      if (label[w] < 0) {
        label[w] = 0;
        ++reached;
        stack.push_back(w);
      }
    }
  }
  if (reached != num_vertices) {
    return absl::FailedPreconditionError(absl::StrCat("the mesh is not one piece: ", reached,
                                                      " of ", num_vertices,
                                                      " vertices reachable from vertex 0"));
  }
  return absl::OkStatus();
}

}  // namespace symscape::testutil
