// Dataset preparation from the MakeHuman assets: the symmetric template (makehuman-data.md §1-4),
// the multi-shape set (§6 recipe) and the multi-pose set (§5 poses, linear blend skinning).
#include "symscape/prepare.h"

#include <unistd.h>

#include <algorithm>
#include <atomic>
#include <chrono>
#include <cmath>
#include <cstdio>
#include <filesystem>
#include <map>
#include <random>
#include <set>
#include <thread>
#include <unordered_map>

#include <nlohmann/json.hpp>

#include "absl/strings/str_cat.h"
#include "absl/strings/str_format.h"
#include "internal/makehuman.h"
#include "internal/parallel.h"
#include "symscape/array_file.h"
#include "symscape/dataset.h"
#include "symscape/pose.h"
#include "symscape/status_macros.h"

namespace symscape {
namespace {

using internal::MacroParams;
using internal::MakeHuman;
using internal::ParallelFor;
namespace fs = std::filesystem;

constexpr double kDecimetre = 0.1;  // MakeHuman mesh unit -> metres

// The 17 parts and the MakeHuman bone that anchors each (a bone belongs to the part of its nearest
// anchor ancestor, itself included); the anchor's head is the part's joint. `primary` is the bone
// whose world rotation is the part's ground-truth rotation (makehuman-data.md §4).
struct PartBones {
  const char* part;
  const char* anchor;
  const char* primary;
};
constexpr PartBones kPartBones[] = {
    {"pelvis", "root", "spine05"},
    {"abdomen", "spine04", "spine03"},
    {"chest", "spine02", "spine01"},
    {"neck", "neck01", "neck02"},
    {"head", "head", "head"},
    {"upperarm.L", "upperarm01.L", "upperarm02.L"},
    {"forearm.L", "lowerarm01.L", "lowerarm02.L"},
    {"hand.L", "wrist.L", "wrist.L"},
    {"upperarm.R", "upperarm01.R", "upperarm02.R"},
    {"forearm.R", "lowerarm01.R", "lowerarm02.R"},
    {"hand.R", "wrist.R", "wrist.R"},
    {"thigh.L", "upperleg01.L", "upperleg02.L"},
    {"shin.L", "lowerleg01.L", "lowerleg02.L"},
    {"foot.L", "foot.L", "foot.L"},
    {"thigh.R", "upperleg01.R", "upperleg02.R"},
    {"shin.R", "lowerleg01.R", "lowerleg02.R"},
    {"foot.R", "foot.R", "foot.R"},
};

std::string MirrorBoneName(const std::string& n) {
  if (n.size() > 2 && n.compare(n.size() - 2, 2, ".L") == 0)
    return n.substr(0, n.size() - 2) + ".R";
  if (n.size() > 2 && n.compare(n.size() - 2, 2, ".R") == 0)
    return n.substr(0, n.size() - 2) + ".L";
  return n;
}

// Everything derived once from the package and shared by all generated bodies.
struct Rig {
  const MakeHuman* mh = nullptr;
  BodyTemplate body;
  double y_offset_m = 0;                       // template y shift (feet of the base mesh on y = 0)
  std::vector<int> bone_part;                  // MakeHuman bone -> part
  std::vector<int> bone_mirror;                // MakeHuman bone -> mirror bone
  std::vector<int> part_anchor, part_primary;  // part -> bone
  std::vector<int> active;                     // vertices morphed: body + every joint-group vertex
  std::vector<int> active_index;               // mesh vertex -> index into active (-1)
  // Symmetrised bone weights per body vertex (for posing), CSR.
  std::vector<int> sw_offsets, sw_bones;
  std::vector<double> sw_weights;
  int eye_bag_row = -1;        // known defect row (helper values wrapped around int16)
  std::vector<int> asym_rows;  // rows of the asym folder
};

absl::Status Fail(const std::string& what) {
  return absl::InvalidArgumentError(absl::StrCat("makehuman data: ", what));
}

// Symmetric triangulation (makehuman-data.md §2): every x > 0 quad (a, b, c, d) is split into
// (a, b, c), (a, c, d); its mirror quad into (σa, σc, σb), (σa, σd, σc). Faces 2i and 2i+1 of each
// block of four are mirror pairs.
absl::Status Triangulate(const MakeHuman& mh, const std::vector<int>& mirror, BodyTemplate* body) {
  std::set<std::array<int, 4>> quad_set;
  for (const auto& q : mh.body_quads) {
    std::array<int, 4> s = q;
    std::sort(s.begin(), s.end());
    quad_set.insert(s);
  }
  std::vector<std::array<int, 3>> tris;
  int positive = 0, negative = 0;
  for (const auto& q : mh.body_quads) {
    double cx = 0;
    for (int v : q) cx += mh.base(v, 0);
    if (cx < 0) {
      ++negative;
      continue;
    }
    if (cx == 0) return Fail("a body quad is centred on the mirror plane (cannot pair it)");
    ++positive;
    std::array<int, 4> m = {mirror[q[0]], mirror[q[1]], mirror[q[2]], mirror[q[3]]};
    std::array<int, 4> ms = m;
    std::sort(ms.begin(), ms.end());
    if (!quad_set.count(ms)) return Fail("a body quad has no mirror quad (mesh not symmetric)");
    tris.push_back({q[0], q[1], q[2]});
    tris.push_back({m[0], m[2], m[1]});
    tris.push_back({q[0], q[2], q[3]});
    tris.push_back({m[0], m[3], m[2]});
  }
  if (positive != negative) return Fail("left and right body quad counts differ");
  body->faces.resize(static_cast<int>(tris.size()), 3);
  body->face_mirror.resize(tris.size());
  for (size_t f = 0; f < tris.size(); ++f) {
    body->faces.row(static_cast<int>(f)) << tris[f][0], tris[f][1], tris[f][2];
    body->face_mirror[f] = static_cast<int>(f ^ 1);
  }
  return absl::OkStatus();
}

// Closed, 2-manifold, consistently oriented, one piece.
absl::Status CheckClosedManifold(const BodyTemplate& body) {
  std::map<std::pair<int, int>, int> directed;
  for (int f = 0; f < body.num_faces(); ++f)
    for (int k = 0; k < 3; ++k) {
      const int a = body.faces(f, k), b = body.faces(f, (k + 1) % 3);
      if (++directed[{a, b}] > 1) return Fail("triangulation uses a directed edge twice");
    }
  for (const auto& [e, n] : directed)
    if (!directed.count({e.second, e.first})) return Fail("triangulated body has a boundary edge");
  std::vector<int> comp(body.num_vertices(), -1);
  std::vector<std::vector<int>> adj(body.num_vertices());
  for (const auto& [e, n] : directed) adj[e.first].push_back(e.second);
  std::vector<int> stack = {0};
  comp[0] = 0;
  int seen = 1;
  while (!stack.empty()) {
    const int v = stack.back();
    stack.pop_back();
    for (int w : adj[v])
      if (comp[w] < 0) {
        comp[w] = 0;
        ++seen;
        stack.push_back(w);
      }
  }
  if (seen != body.num_vertices()) return Fail("body mesh is not one connected piece");
  return absl::OkStatus();
}

absl::StatusOr<Rig> BuildRig(const MakeHuman& mh) {
  Rig rig;
  rig.mh = &mh;
  BodyTemplate& body = rig.body;
  const int nv = mh.num_body_vertices;
  const int nb = static_cast<int>(mh.bone_names.size());

  // Vertex mirror map from exact coordinates (the base mesh is exactly symmetric).
  struct Key {
    double x, y, z;
    bool operator<(const Key& o) const { return std::tie(x, y, z) < std::tie(o.x, o.y, o.z); }
  };
  std::map<Key, int> by_position;
  for (int i = 0; i < nv; ++i) {
    const double x = mh.base(i, 0) == 0 ? 0.0 : mh.base(i, 0);
    if (!by_position.emplace(Key{x, mh.base(i, 1), mh.base(i, 2)}, i).second)
      return Fail(absl::StrCat("two body vertices share the position of vertex ", i));
  }
  body.vertex_mirror.resize(nv);
  for (int i = 0; i < nv; ++i) {
    const double mx = mh.base(i, 0) == 0 ? 0.0 : -mh.base(i, 0);
    auto it = by_position.find(Key{mx, mh.base(i, 1), mh.base(i, 2)});
    if (it == by_position.end())
      return Fail(absl::StrCat("body vertex ", i, " has no mirror vertex (mesh not symmetric)"));
    body.vertex_mirror[i] = it->second;
  }

  // Metres, y up, feet on y = 0.
  double min_y = mh.base.topRows(nv).col(1).minCoeff();
  rig.y_offset_m = -min_y * kDecimetre;
  body.vertices = mh.base.topRows(nv) * kDecimetre;
  body.vertices.col(1).array() += rig.y_offset_m;

  SYMSCAPE_RETURN_IF_ERROR(Triangulate(mh, body.vertex_mirror, &body));
  SYMSCAPE_RETURN_IF_ERROR(CheckClosedManifold(body));

  body.parts = DefaultPartTree();
  const int np = body.parts.size();
  std::map<std::string, int> bone_index, part_index;
  for (int b = 0; b < nb; ++b) bone_index[mh.bone_names[b]] = b;
  for (int p = 0; p < np; ++p) part_index[body.parts.names[p]] = p;
  rig.part_anchor.assign(np, -1);
  rig.part_primary.assign(np, -1);
  std::vector<int> anchor_part(nb, -1);
  for (const PartBones& pb : kPartBones) {
    auto p = part_index.find(pb.part);
    auto a = bone_index.find(pb.anchor);
    auto r = bone_index.find(pb.primary);
    if (p == part_index.end() || a == bone_index.end() || r == bone_index.end())
      return Fail(absl::StrCat("skeleton lacks bone ", pb.anchor, " or ", pb.primary));
    rig.part_anchor[p->second] = a->second;
    rig.part_primary[p->second] = r->second;
    anchor_part[a->second] = p->second;
  }
  rig.bone_part.assign(nb, -1);
  rig.bone_mirror.assign(nb, -1);
  for (int b = 0; b < nb; ++b) {
    int a = b;
    while (a >= 0 && anchor_part[a] < 0) a = mh.bone_parent[a];
    if (a < 0) return Fail(absl::StrCat("bone ", mh.bone_names[b], " is above every part anchor"));
    rig.bone_part[b] = anchor_part[a];
    auto m = bone_index.find(MirrorBoneName(mh.bone_names[b]));
    if (m == bone_index.end())
      return Fail(absl::StrCat("bone ", mh.bone_names[b], " has no mirror"));
    rig.bone_mirror[b] = m->second;
  }

  // Symmetrised bone weights w_s(v, b) = ½(w(v, b) + w(σv, σb)) on body vertices.
  rig.sw_offsets.assign(nv + 1, 0);
  std::vector<std::map<int, double>> sw(nv);
  for (int v = 0; v < nv; ++v) {
    const int mv = body.vertex_mirror[v];
    for (int k = 0; k < 4; ++k) {
      if (mh.skin_weights[v][k] > 0) sw[v][mh.skin_bones[v][k]] += 0.5 * mh.skin_weights[v][k];
      if (mh.skin_weights[mv][k] > 0)
        sw[v][rig.bone_mirror[mh.skin_bones[mv][k]]] += 0.5 * mh.skin_weights[mv][k];
    }
    double total = 0;
    for (auto& [b, w] : sw[v]) total += w;
    if (!(total > 0)) return Fail(absl::StrCat("body vertex ", v, " has no skin weight"));
    for (auto& [b, w] : sw[v]) {
      rig.sw_bones.push_back(b);
      rig.sw_weights.push_back(w / total);
    }
    rig.sw_offsets[v + 1] = static_cast<int>(rig.sw_bones.size());
  }

  // Part weights per vertex; computed for the canonical vertex of each mirror pair and mirrored,
  // so that the template's weights are exactly symmetric.
  body.skin_weights.assign(nv, {});
  for (int v = 0; v < nv; ++v) {
    const int mv = body.vertex_mirror[v];
    if (mv < v) continue;
    std::vector<double> pw(np, 0.0);
    for (int i = rig.sw_offsets[v]; i < rig.sw_offsets[v + 1]; ++i)
      pw[rig.bone_part[rig.sw_bones[i]]] += rig.sw_weights[i];
    if (mv == v)  // on the midline: make the weights themselves mirror-invariant
      for (int p = 0; p < np; ++p)
        if (body.parts.mirror[p] > p) {
          const double a = 0.5 * (pw[p] + pw[body.parts.mirror[p]]);
          pw[p] = pw[body.parts.mirror[p]] = a;
        }
    double total = 0;
    for (double w : pw) total += w;
    for (int p = 0; p < np; ++p)
      if (pw[p] > 1e-9) body.skin_weights[v].push_back({p, pw[p] / total});
    if (mv != v)
      for (const SkinInfluence& s : body.skin_weights[v])
        body.skin_weights[mv].push_back({body.parts.mirror[s.part], s.weight});
    std::sort(body.skin_weights[mv].begin(), body.skin_weights[mv].end(),
              [](const SkinInfluence& a, const SkinInfluence& b) { return a.part < b.part; });
  }

  // Triangle labels: argmax of the summed part weights (canonical face, then mirrored).
  body.face_part.assign(body.num_faces(), -1);
  for (int f = 0; f < body.num_faces(); f += 2) {
    std::vector<double> sum(np, 0.0);
    for (int k = 0; k < 3; ++k)
      for (const SkinInfluence& s : body.skin_weights[body.faces(f, k)]) sum[s.part] += s.weight;
    const int best = static_cast<int>(std::max_element(sum.begin(), sum.end()) - sum.begin());
    body.face_part[f] = best;
    body.face_part[f + 1] = body.parts.mirror[best];
  }

  // Joint rest positions: mean of each anchor bone's head vertex group, mirrored exactly.
  body.joints.resize(np, 3);
  for (int p = 0; p < np; ++p) {
    Eigen::Vector3d j = Eigen::Vector3d::Zero();
    for (int v : mh.bone_head_group[rig.part_anchor[p]]) j += mh.base.row(v).transpose();
    j /= static_cast<double>(mh.bone_head_group[rig.part_anchor[p]].size());
    j *= kDecimetre;
    j.y() += rig.y_offset_m;
    body.joints.row(p) = j.transpose();
  }
  for (int p = 0; p < np; ++p) {
    const int m = body.parts.mirror[p];
    if (m == p) {
      body.joints(p, 0) = 0;
    } else if (m > p) {
      body.joints.row(m) = body.joints.row(p);
      body.joints(m, 0) = -body.joints(p, 0);
    }
  }

  // Vertices to morph: the body and every joint group (joints live on helper geometry).
  rig.active_index.assign(mh.base.rows(), -1);
  for (int v = 0; v < nv; ++v) rig.active.push_back(v);
  for (const auto& g : mh.bone_head_group)
    for (int v : g)
      if (v >= nv && rig.active_index[v] < 0) {
        rig.active_index[v] = 0;
        rig.active.push_back(v);
      }
  for (size_t i = 0; i < rig.active.size(); ++i)
    rig.active_index[rig.active[i]] = static_cast<int>(i);

  rig.eye_bag_row = mh.TargetRow("data/targets/eyes/r-eye-bag-max.target");
  for (size_t t = 0; t < mh.target_names.size(); ++t)
    if (mh.target_names[t].rfind("data/targets/asym/", 0) == 0)
      rig.asym_rows.push_back(static_cast<int>(t));
  return rig;
}

// X = X_base + 1e-3 Σ w_t D_t on the active vertices, in metres (template frame).
Vertices Morph(const Rig& rig, const std::map<int, double>& weights) {
  const MakeHuman& mh = *rig.mh;
  const int na = static_cast<int>(rig.active.size());
  const int nbody = mh.num_body_vertices;
  Eigen::Matrix<double, Eigen::Dynamic, 3, Eigen::RowMajor> x(na, 3);
  for (int i = 0; i < na; ++i) x.row(i) = mh.base.row(rig.active[i]);
  const size_t stride = mh.base.rows() * 3;
  for (const auto& [row, w] : weights) {
    if (w == 0) continue;
    const int16_t* d = mh.target_data.data() + row * stride;
    const double s = 1e-3 * w;
    double* out = x.data();
    for (int i = 0; i < nbody * 3; ++i) out[i] += s * d[i];
    if (row == rig.eye_bag_row) continue;  // its helper values are wrapped garbage (§3 defects)
    for (int i = nbody; i < na; ++i) {
      const int16_t* dv = d + 3 * rig.active[i];
      for (int c = 0; c < 3; ++c) x(i, c) += s * dv[c];
    }
  }
  Vertices m = x * kDecimetre;
  m.col(1).array() += rig.y_offset_m;
  return m;
}

// Part joints of a morphed body (active-vertex positions).
Vertices PartJoints(const Rig& rig, const Vertices& active_pos) {
  const int np = rig.body.num_parts();
  Vertices j(np, 3);
  for (int p = 0; p < np; ++p) {
    Eigen::RowVector3d s = Eigen::RowVector3d::Zero();
    const auto& g = rig.mh->bone_head_group[rig.part_anchor[p]];
    for (int v : g) s += active_pos.row(rig.active_index[v]);
    j.row(p) = s / static_cast<double>(g.size());
  }
  return j;
}

// Bone heads of a morphed body (for posing with the full skeleton).
Vertices BoneHeads(const Rig& rig, const Vertices& active_pos) {
  const int nb = static_cast<int>(rig.mh->bone_names.size());
  Vertices h(nb, 3);
  for (int b = 0; b < nb; ++b) {
    Eigen::RowVector3d s = Eigen::RowVector3d::Zero();
    const auto& g = rig.mh->bone_head_group[b];
    for (int v : g) s += active_pos.row(rig.active_index[v]);
    h.row(b) = s / static_cast<double>(g.size());
  }
  return h;
}

uint64_t SplitMix(uint64_t x) {
  x += 0x9E3779B97F4A7C15ull;
  x = (x ^ (x >> 30)) * 0xBF58476D1CE4E5B9ull;
  x = (x ^ (x >> 27)) * 0x94D049BB133111EBull;
  return x ^ (x >> 31);
}

// One generated body: the raw (asymmetric) active-vertex positions and its macro parameters.
struct GeneratedBody {
  Vertices raw_active;
  MacroParams macro;
};

// "Random plausible adult" (makehuman-data.md §6) plus random regional modifiers; the raw form
// gets left/right differences, asym targets and small noise.
GeneratedBody GenerateBody(const Rig& rig, std::mt19937_64& rng) {
  const MakeHuman& mh = *rig.mh;
  std::uniform_real_distribution<double> u01(0, 1);
  std::normal_distribution<double> n01(0, 1);
  auto clamp = [](double v, double lo, double hi) { return std::min(hi, std::max(lo, v)); };
  MacroParams p;
  p.gender = u01(rng) < 0.5 ? 0.9 + 0.1 * u01(rng) : 0.1 * u01(rng);
  const double years = 20 + 50 * u01(rng);
  p.age = years < 25 ? (years - 1) / 48 : 0.5 + (years - 25) / 130;
  p.muscle = clamp(0.5 + 0.15 * n01(rng), 0.15, 0.85);
  p.weight = clamp(0.5 + 0.15 * n01(rng), 0.15, 0.85);
  p.height = clamp(0.5 + 0.1 * n01(rng), 0.3, 0.7);
  p.proportions = 0.3 + 0.5 * u01(rng);
  std::gamma_distribution<double> g1(1, 1);
  p.african = g1(rng);
  p.asian = g1(rng);
  p.caucasian = g1(rng);
  p.breast_size = 0.3 + 0.4 * u01(rng);
  p.breast_firmness = 0.3 + 0.4 * u01(rng);
  std::map<int, double> w = internal::MacroTargetWeights(mh, p);

  // Regional modifiers: a handful, moderate values; a sided modifier's twin gets a slightly
  // different value (real bodies are not exactly symmetric).
  std::uniform_int_distribution<int> pick(0, static_cast<int>(mh.modifiers.size()) - 1);
  const int count = 6 + static_cast<int>(u01(rng) * 10);
  std::map<std::string, int> by_name;
  for (size_t i = 0; i < mh.modifiers.size(); ++i)
    by_name[mh.modifiers[i].name] = static_cast<int>(i);
  auto apply = [&](const internal::MhModifier& m, double v) {
    if (m.min_target >= 0) {
      v = clamp(v, -1, 1);
      if (v < 0) w[m.min_target] = -v;
      if (v > 0) w[m.max_target] = v;
    } else {
      w[m.max_target] = clamp(std::abs(v), 0, 1);
    }
  };
  for (int i = 0; i < count; ++i) {
    const internal::MhModifier& m = mh.modifiers[pick(rng)];
    if (m.group == "genitals") continue;
    const double v = 0.35 * n01(rng);
    apply(m, v);
    // Twin of a sided modifier: "l-" <-> "r-" in the last path component.
    const size_t slash = m.name.find('/');
    std::string stem = m.name.substr(slash + 1), twin;
    if (stem.rfind("l-", 0) == 0) twin = m.name.substr(0, slash + 1) + "r-" + stem.substr(2);
    if (stem.rfind("r-", 0) == 0) twin = m.name.substr(0, slash + 1) + "l-" + stem.substr(2);
    if (!twin.empty() && by_name.count(twin))
      apply(mh.modifiers[by_name[twin]], v + 0.1 * n01(rng));
  }
  // A few asym targets.
  const int nasym = 2 + static_cast<int>(u01(rng) * 4);
  for (int i = 0; i < nasym && !rig.asym_rows.empty(); ++i)
    w[rig.asym_rows[static_cast<size_t>(u01(rng) * rig.asym_rows.size()) % rig.asym_rows.size()]] =
        0.6 * u01(rng);

  GeneratedBody out;
  out.macro = p;
  out.raw_active = Morph(rig, w);
  // Small registration-like noise on the body surface (0.3 mm per axis).
  for (int i = 0; i < mh.num_body_vertices; ++i)
    for (int c = 0; c < 3; ++c) out.raw_active(i, c) += 0.0003 * n01(rng);
  return out;
}

// Mirror average of a body: ½(X + A X_σ) (the paper's symmetrised data).
Vertices Symmetrise(const Vertices& v, const std::vector<int>& mirror) {
  return 0.5 * (v + MirrorMesh(v, mirror));
}

Vertices SymmetriseJoints(const Vertices& j, const PartTree& tree) {
  Vertices out = j;
  for (int p = 0; p < tree.size(); ++p) {
    const int m = tree.mirror[p];
    out.row(p) = 0.5 * (j.row(p) + Eigen::RowVector3d(-j(m, 0), j(m, 1), j(m, 2)));
  }
  return out;
}

// Pose of the full MakeHuman skeleton: per-bone quaternions (world-aligned, relative to parent).
using BonePose = std::vector<Eigen::Quaterniond>;

BonePose MirrorBonePose(const Rig& rig, const BonePose& q) {
  BonePose out(q.size());
  for (size_t b = 0; b < q.size(); ++b) {
    const Eigen::Quaterniond& s = q[b];
    out[rig.bone_mirror[b]] = Eigen::Quaterniond(s.w(), s.x(), -s.y(), -s.z());
  }
  return out;
}

BonePose Interpolate(const BonePose& a, const BonePose& b, double t) {
  BonePose out(a.size());
  for (size_t i = 0; i < a.size(); ++i) out[i] = a[i].slerp(t, b[i]);
  return out;
}

// Linear blend skinning with the full skeleton (makehuman-data.md §5):
// M_b = M_parent · T(h_b) R(q_b) T(−h_b), v' = Σ_k w_k M_k v. Also returns the ground-truth
// part rotations (relative world-aligned rotations of the parts' primary bones).
Vertices PoseBody(const Rig& rig, const Vertices& rest_body, const Vertices& heads,
                  const BonePose& q, Pose* truth) {
  const MakeHuman& mh = *rig.mh;
  const int nb = static_cast<int>(mh.bone_names.size());
  std::vector<Eigen::Matrix3d> R(nb);
  std::vector<Eigen::Vector3d> t(nb);
  for (int b = 0; b < nb; ++b) {
    const Eigen::Matrix3d qb = q[b].toRotationMatrix();
    const Eigen::Vector3d h = heads.row(b).transpose();
    const int p = mh.bone_parent[b];
    const Eigen::Matrix3d Rp = p < 0 ? Eigen::Matrix3d::Identity() : R[p];
    const Eigen::Vector3d tp = p < 0 ? Eigen::Vector3d::Zero() : t[p];
    R[b] = Rp * qb;
    t[b] = Rp * (h - qb * h) + tp;
  }
  const int nv = static_cast<int>(rest_body.rows());
  Vertices out(nv, 3);
  for (int v = 0; v < nv; ++v) {
    Eigen::Vector3d x = rest_body.row(v).transpose(), acc = Eigen::Vector3d::Zero();
    for (int i = rig.sw_offsets[v]; i < rig.sw_offsets[v + 1]; ++i) {
      const int b = rig.sw_bones[i];
      acc += rig.sw_weights[i] * (R[b] * x + t[b]);
    }
    out.row(v) = acc.transpose();
  }
  const PartTree& tree = rig.body.parts;
  *truth = Pose::Rest(tree.size());
  for (int p = 0; p < tree.size(); ++p) {
    const Eigen::Matrix3d Rw = R[rig.part_primary[p]];
    const Eigen::Matrix3d Rparent =
        tree.parent[p] < 0 ? Eigen::Matrix3d::Identity() : R[rig.part_primary[tree.parent[p]]];
    truth->rotations[p] = MatrixToAxisAngle(Rparent.transpose() * Rw);
  }
  return out;
}

NamedArray MeshSetArray(const MeshSet& s) {
  return NamedArray::FromFloats(s.data.data(), {static_cast<uint64_t>(s.num_meshes),
                                                static_cast<uint64_t>(s.num_vertices), 3});
}

std::string Hex64(uint64_t v) { return absl::StrFormat("%016x", v); }

}  // namespace

absl::Status PrepareOptions::Validate() const {
  if (makehuman_dir.empty()) return absl::InvalidArgumentError("makehuman_dir: must be set");
  if (out_dir.empty()) return absl::InvalidArgumentError("out_dir: must be set");
  if (shapes < 2 || shapes > 100000)
    return absl::InvalidArgumentError("shapes: must be in [2, 100000]");
  if (subjects < 2 || subjects > 10000)
    return absl::InvalidArgumentError("subjects: must be in [2, 10000]");
  if (poses < 0 || poses > 10000) return absl::InvalidArgumentError("poses: must be in [0, 10000]");
  if (threads < 0) return absl::InvalidArgumentError("threads: must be >= 0");
  return absl::OkStatus();
}

absl::StatusOr<BodyTemplate> BuildTemplateFromMakeHuman(const std::string& makehuman_dir) {
  SYMSCAPE_ASSIGN_OR_RETURN(MakeHuman mh, internal::LoadMakeHuman(makehuman_dir));
  SYMSCAPE_ASSIGN_OR_RETURN(Rig rig, BuildRig(mh));
  return rig.body;
}

absl::StatusOr<PrepareSummary> Prepare(const PrepareOptions& options) {
  SYMSCAPE_RETURN_IF_ERROR(options.Validate());
  const auto start = std::chrono::steady_clock::now();
  auto elapsed = [&] {
    return std::chrono::duration<double>(std::chrono::steady_clock::now() - start).count();
  };
  auto say = [&](const std::string& s) {
    if (options.progress) options.progress(absl::StrFormat("[%6.1fs] %s", elapsed(), s));
  };
  const int threads = internal::ResolveThreads(options.threads);

  say("reading " + options.makehuman_dir);
  SYMSCAPE_ASSIGN_OR_RETURN(MakeHuman mh, internal::LoadMakeHuman(options.makehuman_dir));
  SYMSCAPE_ASSIGN_OR_RETURN(Rig rig, BuildRig(mh));
  const BodyTemplate& body = rig.body;
  SYMSCAPE_RETURN_IF_ERROR(body.Validate());
  say(absl::StrFormat("template: %d vertices, %d triangles, %d parts", body.num_vertices(),
                      body.num_faces(), body.num_parts()));
  const int nv = body.num_vertices();

  // --- Multi-shape set.
  const int n_test_shapes = std::max(1, options.shapes / 6);
  const int n_train_shapes = options.shapes - n_test_shapes;
  std::vector<Vertices> raw(options.shapes), sym(options.shapes), joints(options.shapes);
  std::vector<MacroParams> macro(options.shapes);
  std::atomic<int> done{0};
  ParallelFor(options.shapes, threads, [&](int i) {
    std::mt19937_64 rng(SplitMix(options.seed * 1000003ull + static_cast<uint64_t>(i)));
    GeneratedBody g = GenerateBody(rig, rng);
    raw[i] = g.raw_active.topRows(nv);
    sym[i] = Symmetrise(raw[i], body.vertex_mirror);
    joints[i] = SymmetriseJoints(PartJoints(rig, g.raw_active), body.parts);
    macro[i] = g.macro;
    const int d = ++done;
    if (d % 200 == 0 || d == options.shapes)
      say(absl::StrFormat("shapes %d/%d", d, options.shapes));
  });
  DatasetShapes shapes;
  for (MeshSet* s : {&shapes.train_raw, &shapes.train_sym, &shapes.test_raw, &shapes.test_sym})
    s->num_vertices = nv;
  shapes.train_joints.num_vertices = shapes.test_joints.num_vertices = body.num_parts();
  for (int i = 0; i < options.shapes; ++i) {
    const bool test = i >= n_train_shapes;
    (test ? shapes.test_raw : shapes.train_raw).Append(raw[i]);
    (test ? shapes.test_sym : shapes.train_sym).Append(sym[i]);
    (test ? shapes.test_joints : shapes.train_joints).Append(joints[i]);
  }
  double min_height = 1e9, max_height = 0;
  for (const Vertices& v : sym) {
    const double h = v.col(1).maxCoeff() - v.col(1).minCoeff();
    min_height = std::min(min_height, h);
    max_height = std::max(max_height, h);
  }
  raw.clear();
  sym.clear();

  // --- Multi-pose set: subjects from the same generator (raw form), MakeHuman poses and
  // interpolations; held-out subjects, held-out poses and mirrored training poses for testing.
  std::mt19937_64 prng(SplitMix(options.seed ^ 0x5eed0001ull));
  std::vector<std::string> pose_names;
  for (const auto& [name, q] : mh.poses) pose_names.push_back(name);
  std::shuffle(pose_names.begin(), pose_names.end(), prng);
  const int n_heldout_poses = std::max(1, static_cast<int>(pose_names.size()) / 7);
  std::vector<std::string> heldout_poses(pose_names.begin(), pose_names.begin() + n_heldout_poses);
  std::vector<std::string> train_poses(pose_names.begin() + n_heldout_poses, pose_names.end());
  std::sort(train_poses.begin(), train_poses.end());
  std::sort(heldout_poses.begin(), heldout_poses.end());
  const int n_test_subjects = std::max(1, options.subjects / 6);
  const int n_train_subjects = options.subjects - n_test_subjects;

  struct PoseJob {
    int subject;
    std::string name, kind;
    BonePose q;
    bool test;
  };
  std::vector<PoseJob> jobs;
  const BonePose rest(mh.bone_names.size(), Eigen::Quaterniond::Identity());
  std::uniform_real_distribution<double> u01(0, 1);
  auto random_train_pose = [&]() -> const std::string& {
    return train_poses[static_cast<size_t>(u01(prng) * train_poses.size()) % train_poses.size()];
  };
  for (int s = 0; s < options.subjects; ++s) {
    const bool heldout_subject = s >= n_train_subjects;
    if (!heldout_subject) {
      jobs.push_back({s, "rest", "train", rest, false});
      for (const std::string& n : train_poses) jobs.push_back({s, n, "train", mh.poses[n], false});
      for (int k = 0; k < options.poses; ++k) {
        const std::string& a = random_train_pose();
        const std::string& b = random_train_pose();
        const double t = 0.2 + 0.6 * u01(prng);
        jobs.push_back({s, absl::StrFormat("%s+%s@%.2f", a, b, t), "train",
                        Interpolate(mh.poses[a], mh.poses[b], t), false});
      }
      for (const std::string& n : heldout_poses)
        jobs.push_back({s, n, "heldout_pose", mh.poses[n], true});
      for (int k = 0; k < 3; ++k) {
        const std::string& n = random_train_pose();
        jobs.push_back({s, "mirror:" + n, "mirrored", MirrorBonePose(rig, mh.poses[n]), true});
      }
    } else {
      jobs.push_back({s, "rest", "heldout_subject", rest, true});
      for (int k = 0; k < 8; ++k) {
        const std::string& n = random_train_pose();
        jobs.push_back({s, n, "heldout_subject", mh.poses[n], true});
      }
    }
  }
  std::vector<Vertices> subject_rest(options.subjects), subject_heads(options.subjects);
  ParallelFor(options.subjects, threads, [&](int s) {
    std::mt19937_64 rng(SplitMix(options.seed * 7919ull + 0xab5ull + static_cast<uint64_t>(s)));
    GeneratedBody g = GenerateBody(rig, rng);
    subject_rest[s] = g.raw_active.topRows(nv);
    subject_heads[s] = BoneHeads(rig, g.raw_active);
  });
  say(absl::StrFormat("poses: %d subjects, %zu meshes", options.subjects, jobs.size()));
  std::vector<Vertices> posed(jobs.size());
  std::vector<Pose> truth(jobs.size());
  ParallelFor(static_cast<int>(jobs.size()), threads, [&](int i) {
    const PoseJob& j = jobs[i];
    posed[i] = PoseBody(rig, subject_rest[j.subject], subject_heads[j.subject], j.q, &truth[i]);
    std::mt19937_64 rng(SplitMix(options.seed * 104729ull + static_cast<uint64_t>(i)));
    std::normal_distribution<double> noise(0, 0.0006);  // ~1 mm registration noise (3D RMS)
    for (int v = 0; v < nv; ++v)
      for (int c = 0; c < 3; ++c) posed[i](v, c) += noise(rng);
  });
  DatasetPoses poses;
  poses.train.num_vertices = poses.test.num_vertices = poses.subject_rest.num_vertices = nv;
  nlohmann::json records = nlohmann::json::array();
  for (size_t i = 0; i < jobs.size(); ++i) {
    PoseRecord r{jobs[i].subject, jobs[i].name, jobs[i].kind, truth[i]};
    (jobs[i].test ? poses.test : poses.train).Append(posed[i]);
    (jobs[i].test ? poses.test_records : poses.train_records).push_back(r);
  }
  for (const Vertices& v : subject_rest) poses.subject_rest.Append(v);
  say(absl::StrFormat("poses: %zu train, %zu test", poses.train_records.size(),
                      poses.test_records.size()));

  // --- Write into a temporary folder, then rename.
  const fs::path out(options.out_dir);
  const fs::path tmp = out.string() + absl::StrFormat(".tmp-%d", static_cast<int>(::getpid()));
  std::error_code ec;
  fs::remove_all(tmp, ec);
  fs::create_directories(tmp, ec);
  if (ec) return absl::InternalError(absl::StrCat(tmp.string(), ": cannot create: ", ec.message()));
  auto cleanup_on_error = [&](absl::Status s) {
    std::error_code ignored;
    fs::remove_all(tmp, ignored);
    return s;
  };

  absl::Status s = SaveTemplate(body, (tmp / "template.ssa").string());
  if (!s.ok()) return cleanup_on_error(s);
  ArrayBundle sb;
  sb["train_raw"] = MeshSetArray(shapes.train_raw);
  sb["train_sym"] = MeshSetArray(shapes.train_sym);
  sb["test_raw"] = MeshSetArray(shapes.test_raw);
  sb["test_sym"] = MeshSetArray(shapes.test_sym);
  sb["train_joints"] = MeshSetArray(shapes.train_joints);
  sb["test_joints"] = MeshSetArray(shapes.test_joints);
  std::vector<float> macro_rows;
  for (const MacroParams& m : macro)
    for (double v : {m.gender, m.age, m.muscle, m.weight, m.height, m.proportions, m.breast_size,
                     m.breast_firmness, m.african, m.asian, m.caucasian})
      macro_rows.push_back(static_cast<float>(v));
  sb["macro_params"] =
      NamedArray::FromFloats(macro_rows.data(), {static_cast<uint64_t>(macro.size()), 11});
  s = WriteArrayBundle(sb, (tmp / "shapes.ssa").string());
  if (!s.ok()) return cleanup_on_error(s);
  sb.clear();

  ArrayBundle pb;
  pb["train"] = MeshSetArray(poses.train);
  pb["test"] = MeshSetArray(poses.test);
  pb["subject_rest"] = MeshSetArray(poses.subject_rest);
  auto pose_matrix = [&](const std::vector<PoseRecord>& rs) {
    std::vector<float> v;
    for (const PoseRecord& r : rs) {
      const Eigen::VectorXd x = r.truth.ToVector();
      for (int k = 0; k < x.size(); ++k) v.push_back(static_cast<float>(x[k]));
    }
    return NamedArray::FromFloats(v.data(), {static_cast<uint64_t>(rs.size()),
                                             static_cast<uint64_t>(3 * body.num_parts() + 3)});
  };
  pb["train_truth"] = pose_matrix(poses.train_records);
  pb["test_truth"] = pose_matrix(poses.test_records);
  s = WriteArrayBundle(pb, (tmp / "poses.ssa").string());
  if (!s.ok()) return cleanup_on_error(s);
  auto record_json = [](const std::vector<PoseRecord>& rs) {
    nlohmann::json a = nlohmann::json::array();
    for (const PoseRecord& r : rs)
      a.push_back({{"subject", r.subject}, {"pose", r.pose_name}, {"kind", r.kind}});
    return a;
  };
  nlohmann::json pj = {{"train", record_json(poses.train_records)},
                       {"test", record_json(poses.test_records)},
                       {"train_poses", train_poses},
                       {"heldout_poses", heldout_poses},
                       {"train_subjects", n_train_subjects},
                       {"test_subjects", n_test_subjects}};
  s = WriteFileAtomically((tmp / "poses.json").string(), pj.dump(1));
  if (!s.ok()) return cleanup_on_error(s);

  // Manifest: counts, provenance, a digest of the inputs.
  uint64_t digest = SplitMix(options.seed);
  nlohmann::json inputs = nlohmann::json::array();
  for (const MakeHuman::InputFile& f : mh.inputs) {
    const std::string rel = fs::path(f.path).lexically_relative(options.makehuman_dir).string();
    inputs.push_back(
        {{"path", rel}, {"bytes", f.bytes}, {"crc32", absl::StrFormat("%08x", f.crc32)}});
    digest = SplitMix(digest ^ f.crc32 ^ (f.bytes << 32));
  }
  for (int v : {options.shapes, options.subjects, options.poses}) digest = SplitMix(digest ^ v);
  double mirror_err = 0;
  const Vertices mirrored = MirrorMesh(body.vertices, body.vertex_mirror);
  mirror_err = (mirrored - body.vertices).rowwise().norm().maxCoeff();
  const double height = body.vertices.col(1).maxCoeff() - body.vertices.col(1).minCoeff();
  int count_by_kind[3] = {0, 0, 0};
  for (const PoseRecord& r : poses.test_records)
    count_by_kind[r.kind == "heldout_subject" ? 0 : r.kind == "heldout_pose" ? 1 : 2]++;
  nlohmann::json manifest = {
      {"format", "symscape-dataset"},
      {"format_version", 1},
      {"package",
       {{"name", "makehuman-data"},
        {"version", mh.version},
        {"license_upstream", "CC0-1.0 (MakeHuman assets)"}}},
      {"inputs", inputs},
      {"inputs_digest", Hex64(digest)},
      {"seed", options.seed},
      {"options",
       {{"shapes", options.shapes}, {"subjects", options.subjects}, {"poses", options.poses}}},
      {"template",
       {{"vertices", body.num_vertices()},
        {"faces", body.num_faces()},
        {"parts", body.num_parts()},
        {"part_names", body.parts.names},
        {"mirror_max_error_m", mirror_err},
        {"height_m", height}}},
      {"shapes",
       {{"train", n_train_shapes},
        {"test", n_test_shapes},
        {"height_min_m", min_height},
        {"height_max_m", max_height}}},
      {"poses",
       {{"train", poses.train_records.size()},
        {"test", poses.test_records.size()},
        {"test_heldout_subject", count_by_kind[0]},
        {"test_heldout_pose", count_by_kind[1]},
        {"test_mirrored", count_by_kind[2]},
        {"subjects", options.subjects}}},
      {"files", {"template.ssa", "shapes.ssa", "poses.ssa", "poses.json"}},
      {"units", "metres; y up; facing +z; the body's left at +x"},
  };
  const std::string manifest_text = manifest.dump(2);
  s = WriteFileAtomically((tmp / "manifest.json").string(), manifest_text);
  if (!s.ok()) return cleanup_on_error(s);

  // Replace any previous dataset only now that the new one is complete.
  const fs::path old = out.string() + absl::StrFormat(".old-%d", static_cast<int>(::getpid()));
  if (fs::exists(out)) {
    fs::rename(out, old, ec);
    if (ec)
      return cleanup_on_error(absl::InternalError(absl::StrCat(out.string(), ": ", ec.message())));
  }
  fs::rename(tmp, out, ec);
  if (ec)
    return cleanup_on_error(absl::InternalError(absl::StrCat(out.string(), ": ", ec.message())));
  fs::remove_all(old, ec);
  say("wrote " + out.string());
  PrepareSummary summary;
  summary.manifest_json = manifest_text;
  summary.seconds = elapsed();
  return summary;
}

}  // namespace symscape
