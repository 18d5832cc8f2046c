// Training (model.md "Training", paper Section 4): Procrustes poses, the W/Q alternation of
// Eq. 4-6 with the symmetric tying, per-body shape solves (Eq. 7-10) and PCA, the joint regressor,
// the antisymmetric shape space, and the SMPL-style vertex baseline.
#include "symscape/train.h"

#include <algorithm>
#include <array>
#include <chrono>
#include <cmath>
#include <map>
#include <mutex>
#include <numeric>
#include <set>

#include <Eigen/Dense>
#include <Eigen/SparseCholesky>
#include <nlohmann/json.hpp>

#include "absl/strings/str_cat.h"
#include "absl/strings/str_format.h"
#include "absl/strings/str_join.h"
#include "internal/fit_pose_library.h"
#include "internal/kabsch.h"
#include "internal/parallel.h"
#include "internal/stitching.h"
#include "symscape/eval.h"
#include "symscape/status_macros.h"

namespace symscape {
namespace {

using internal::ParallelFor;
using Mat9 = Eigen::Matrix<double, Eigen::Dynamic, 9, Eigen::RowMajor>;
using Edges32 = Eigen::Matrix<double, 3, 2>;
using RowMatrixXf = Eigen::Matrix<float, Eigen::Dynamic, Eigen::Dynamic, Eigen::RowMajor>;

// (A M A)_{ij} = s_i s_j M_{ij}, s = (-1, 1, 1): the Hadamard reading of the paper's Ω.
Eigen::Matrix3d MirrorConj(const Eigen::Matrix3d& M) {
  const Eigen::Matrix3d A = MirrorMatrix();
  return A * M * A;
}

Eigen::Matrix3d Row9(const Mat9& m, int f) {
  Eigen::Matrix3d r;
  for (int i = 0; i < 9; ++i) r(i / 3, i % 3) = m(f, i);
  return r;
}
void SetRow9(Mat9* m, int f, const Eigen::Matrix3d& r) {
  for (int i = 0; i < 9; ++i) (*m)(f, i) = r(i / 3, i % 3);
}

// Edges ē_2 = v_b − v_a, ē_3 = v_c − v_a of face f.
template <typename Mesh>
Edges32 FaceEdges(const Mesh& v, const Faces& F, int f) {
  Edges32 e;
  const int a = F(f, 0), b = F(f, 1), c = F(f, 2);
  for (int d = 0; d < 3; ++d) {
    e(d, 0) = v(b, d) - v(a, d);
    e(d, 1) = v(c, d) - v(a, d);
  }
  return e;
}

// A mesh stored as float32 rows (a view into a MeshSet).
struct MeshView {
  const float* p = nullptr;
  double operator()(int i, int d) const { return p[3 * i + d]; }
};
MeshView View(const MeshSet& s, int i) {
  return MeshView{s.data.data() + static_cast<size_t>(i) * s.num_vertices * 3};
}

std::vector<std::vector<int>> DominantPartVertices(const BodyTemplate& body) {
  std::vector<std::vector<int>> out(body.num_parts());
  for (int v = 0; v < body.num_vertices(); ++v) {
    int best = -1;
    double bw = -1;
    for (const SkinInfluence& s : body.skin_weights[v])
      if (s.weight > bw) {
        bw = s.weight;
        best = s.part;
      }
    if (best >= 0) out[best].push_back(v);
  }
  return out;
}

// The vertices each part's Procrustes rotation is estimated from: those whose dominant part it is
// and whose weight on it is at least `min_weight` (the part's rigid core, away from the blended
// zones around the joints), or all its dominant vertices when fewer than 32 pass.
std::vector<std::vector<int>> PartCoreVertices(const BodyTemplate& body, double min_weight) {
  std::vector<std::vector<int>> out = DominantPartVertices(body);
  if (!(min_weight > 0)) return out;
  for (int p = 0; p < body.num_parts(); ++p) {
    std::vector<int> core;
    for (int v : out[p])
      for (const SkinInfluence& s : body.skin_weights[v])
        if (s.part == p && s.weight >= min_weight) core.push_back(v);
    if (core.size() >= 32) out[p] = std::move(core);
  }
  return out;
}

template <typename Mesh>
std::vector<Eigen::Matrix3d> WorldRotationsByProcrustes(const BodyTemplate& body,
                                                        const std::vector<std::vector<int>>& pv,
                                                        const Mesh& mesh) {
  std::vector<Eigen::Matrix3d> R(body.num_parts());
  for (int p = 0; p < body.num_parts(); ++p)
    R[p] = internal::Kabsch(body.vertices, mesh, pv[p]).rotation;
  return R;
}

Pose PoseFromWorld(const PartTree& tree, const std::vector<Eigen::Matrix3d>& R) {
  Pose pose = Pose::Rest(tree.size());
  for (int p = 0; p < tree.size(); ++p) {
    const Eigen::Matrix3d rel = tree.parent[p] < 0 ? R[p] : R[tree.parent[p]].transpose() * R[p];
    pose.rotations[p] = MatrixToAxisAngle(rel);
  }
  return pose;
}

// Features (R(θ_c) − I), row-major, for every part c (the root's are unused).
std::vector<std::array<double, 9>> JointFeatures(const PartTree& tree,
                                                 const std::vector<Eigen::Matrix3d>& world) {
  std::vector<std::array<double, 9>> f(tree.size());
  for (int c = 0; c < tree.size(); ++c) {
    const Eigen::Matrix3d rel =
        tree.parent[c] < 0 ? world[c] : world[tree.parent[c]].transpose() * world[c];
    for (int i = 0; i < 9; ++i) f[c][i] = rel(i / 3, i % 3) - (i / 3 == i % 3 ? 1.0 : 0.0);
  }
  return f;
}

double MeanSquaredEdge(const BodyTemplate& body) {
  double s = 0;
  for (int f = 0; f < body.num_faces(); ++f)
    s += FaceEdges(body.vertices, body.faces, f).squaredNorm();
  return s / (2.0 * body.num_faces());
}

bool IsCanonical(const BodyTemplate& body, int f) { return f <= body.face_mirror[f]; }

// ---------------------------------------------------------------------------------------------
// Per-registration shape (Eq. 7-10): for one rest-pose mesh, S_f for all faces minimising
//   Σ_f Σ_k ‖S_f ẽ_{f,k} − e_{f,k}‖² + λ1 Σ_{f~g} ‖S_f − S_g‖² + λ2 Σ_f ‖S_{σf} − A S_f A‖²
// with ẽ = Q⁰ ē. The problem splits by the rows of S: row r of every face is one linear system
// whose matrix does not depend on the mesh (only on r through the mirror signs), so it is
// factored once and every body costs back-substitutions.
class ShapeSolver {
 public:
  ShapeSolver(const BodyTemplate& body, const Mat9& q0, double lambda_smooth, double lambda_sym)
      : body_(body), nf_(body.num_faces()) {
    const double scale = MeanSquaredEdge(body);
    const double l1 = lambda_smooth * scale, l2 = lambda_sym * scale, l0 = 1e-6 * scale;
    et_.resize(nf_);
    for (int f = 0; f < nf_; ++f) et_[f] = Row9(q0, f) * FaceEdges(body.vertices, body.faces, f);
    std::map<std::pair<int, int>, int> edge_face;
    std::vector<std::pair<int, int>> adjacent;
    for (int f = 0; f < nf_; ++f)
      for (int k = 0; k < 3; ++k) {
        int a = body.faces(f, k), b = body.faces(f, (k + 1) % 3);
        auto key = std::minmax(a, b);
        auto it = edge_face.find(key);
        if (it == edge_face.end()) {
          edge_face[key] = f;
        } else {
          adjacent.emplace_back(it->second, f);
        }
      }
    l0_ = l0;
    for (int r = 0; r < 2; ++r) {
      // r = 0: x row (mirror signs (1,-1,-1)); r = 1: y and z rows (signs (-1,1,1)).
      const Eigen::Vector3d d = r == 0 ? Eigen::Vector3d(1, -1, -1) : Eigen::Vector3d(-1, 1, 1);
      std::vector<Eigen::Triplet<double>> t;
      for (int f = 0; f < nf_; ++f) {
        const Eigen::Matrix3d E = et_[f] * et_[f].transpose();
        for (int i = 0; i < 3; ++i)
          for (int j = 0; j < 3; ++j)
            t.emplace_back(3 * f + i, 3 * f + j, E(i, j) + (i == j ? l0 : 0));
      }
      for (auto [f, g] : adjacent)
        for (int i = 0; i < 3; ++i) {
          t.emplace_back(3 * f + i, 3 * f + i, l1);
          t.emplace_back(3 * g + i, 3 * g + i, l1);
          t.emplace_back(3 * f + i, 3 * g + i, -l1);
          t.emplace_back(3 * g + i, 3 * f + i, -l1);
        }
      if (l2 > 0)
        for (int f = 0; f < nf_; ++f) {
          const int g = body.face_mirror[f];
          for (int i = 0; i < 3; ++i) {
            t.emplace_back(3 * f + i, 3 * f + i, l2);
            t.emplace_back(3 * g + i, 3 * g + i, l2);
            t.emplace_back(3 * f + i, 3 * g + i, -l2 * d[i]);
            t.emplace_back(3 * g + i, 3 * f + i, -l2 * d[i]);
          }
        }
      Eigen::SparseMatrix<double> A(3 * nf_, 3 * nf_);
      A.setFromTriplets(t.begin(), t.end());
      chol_[r].compute(A);
    }
  }

  bool ok() const { return chol_[0].info() == Eigen::Success && chol_[1].info() == Eigen::Success; }

  // S (|F| x 9) of each mesh.
  template <typename Mesh>
  std::vector<Mat9> Solve(const std::vector<Mesh>& meshes) const {
    const int n = static_cast<int>(meshes.size());
    Eigen::MatrixXd bx(3 * nf_, n), byz(3 * nf_, 2 * n);
    for (int j = 0; j < n; ++j)
      for (int f = 0; f < nf_; ++f) {
        const Edges32 e = FaceEdges(meshes[j], body_.faces, f);
        // Row r of S: Σ_k ẽ_k e_{k,r} (+ the tiny ridge towards the identity's row).
        for (int r = 0; r < 3; ++r) {
          Eigen::Vector3d b = et_[f] * e.row(r).transpose();
          b[r] += l0_;
          if (r == 0) {
            bx.block<3, 1>(3 * f, j) = b;
          } else {
            byz.block<3, 1>(3 * f, 2 * j + (r - 1)) = b;
          }
        }
      }
    const Eigen::MatrixXd sx = chol_[0].solve(bx), syz = chol_[1].solve(byz);
    std::vector<Mat9> out(n, Mat9(nf_, 9));
    for (int j = 0; j < n; ++j)
      for (int f = 0; f < nf_; ++f)
        for (int c = 0; c < 3; ++c) {
          out[j](f, c) = sx(3 * f + c, j);
          out[j](f, 3 + c) = syz(3 * f + c, 2 * j);
          out[j](f, 6 + c) = syz(3 * f + c, 2 * j + 1);
        }
    return out;
  }

 private:
  const BodyTemplate& body_;
  int nf_;
  double l0_ = 0;
  std::vector<Edges32> et_;
  Eigen::SimplicialLDLT<Eigen::SparseMatrix<double>> chol_[2];
};

// mirror(S)_f = A S_{σf} A.
void SymmetriseFaceMatrices(const BodyTemplate& body, double sign, float* row) {
  // row: 9|F| floats; keeps the canonical face and writes its mirror as sign · A S A.
  for (int f = 0; f < body.num_faces(); ++f) {
    const int g = body.face_mirror[f];
    if (g < f) continue;
    Eigen::Matrix3d a, b;
    for (int i = 0; i < 9; ++i) {
      a(i / 3, i % 3) = row[9 * f + i];
      b(i / 3, i % 3) = row[9 * g + i];
    }
    // Average with the mirror image, then copy exactly so the pair is mirror-exact in float.
    const Eigen::Matrix3d avg = 0.5 * (a + sign * MirrorConj(b));
    for (int i = 0; i < 9; ++i) row[9 * f + i] = static_cast<float>(avg(i / 3, i % 3));
    for (int i = 0; i < 9; ++i) {
      const int r = i / 3, c = i % 3;
      const float s = static_cast<float>(sign * ((r == 0) != (c == 0) ? -1.0 : 1.0));
      row[9 * g + i] = s * row[9 * f + i];
    }
  }
}

// PCA of the rows of X (N x D): mean, up to k unit components and their variances.
struct Pca {
  Eigen::VectorXf mean;
  RowMatrixXf basis;
  Eigen::VectorXf variances;
};
Pca ComputePca(RowMatrixXf& X, int k, bool centre, int threads) {
  const int n = static_cast<int>(X.rows());
  const Eigen::Index d = X.cols();
  Pca p;
  p.mean = centre ? Eigen::VectorXf(X.colwise().mean().transpose()) : Eigen::VectorXf::Zero(d);
  if (centre) X.rowwise() -= p.mean.transpose();
  // Gram matrix in column blocks across threads.
  const int blocks = std::max(1, threads);
  std::vector<Eigen::MatrixXf> partial(blocks, Eigen::MatrixXf::Zero(n, n));
  ParallelFor(blocks, blocks, [&](int b) {
    const Eigen::Index lo = d * b / blocks, hi = d * (b + 1) / blocks;
    partial[b].noalias() = X.middleCols(lo, hi - lo) * X.middleCols(lo, hi - lo).transpose();
  });
  Eigen::MatrixXd G = Eigen::MatrixXd::Zero(n, n);
  for (const auto& g : partial) G += g.cast<double>();
  Eigen::SelfAdjointEigenSolver<Eigen::MatrixXd> es(G);
  const int dof = centre ? n - 1 : n;
  int keep = std::min(k, dof);
  while (keep > 0 && es.eigenvalues()[n - keep] <= 1e-12 * std::max(1.0, es.eigenvalues()[n - 1]))
    --keep;
  Eigen::MatrixXf V(n, keep);
  p.variances.resize(keep);
  for (int i = 0; i < keep; ++i) {
    const double ev = es.eigenvalues()[n - 1 - i];
    V.col(i) = (es.eigenvectors().col(n - 1 - i) / std::sqrt(ev)).cast<float>();
    p.variances[i] = static_cast<float>(ev / std::max(1, dof));
  }
  p.basis.resize(keep, d);
  ParallelFor(blocks, blocks, [&](int b) {
    const Eigen::Index lo = d * b / blocks, hi = d * (b + 1) / blocks;
    p.basis.middleCols(lo, hi - lo).noalias() = V.transpose() * X.middleCols(lo, hi - lo);
  });
  for (int i = 0; i < keep; ++i) p.basis.row(i).normalize();
  return p;
}

// A pose sample: one registration (original or mirrored), its Procrustes world rotations, its
// joint features and its subject (index into the subject shapes).
struct PoseSample {
  const float* mesh = nullptr;
  std::vector<Eigen::Matrix3d> world;
  std::vector<std::array<double, 9>> features;
  int subject = 0;
  std::string pose_name;
};

// Simplex-constrained least squares min w'Hw − 2c'w, Σw = 1, w ≥ 0, by enumerating the supports
// (at most kMaxBlendParts unknowns, so at most 15 small KKT systems).
Eigen::VectorXd SimplexQp(const Eigen::MatrixXd& H, const Eigen::VectorXd& c) {
  const int n = static_cast<int>(c.size());
  Eigen::VectorXd best = Eigen::VectorXd::Zero(n);
  double best_obj = std::numeric_limits<double>::infinity();
  for (int mask = 1; mask < (1 << n); ++mask) {
    std::vector<int> idx;
    for (int i = 0; i < n; ++i)
      if (mask & (1 << i)) idx.push_back(i);
    const int m = static_cast<int>(idx.size());
    Eigen::MatrixXd K = Eigen::MatrixXd::Zero(m + 1, m + 1);
    Eigen::VectorXd rhs(m + 1);
    for (int a = 0; a < m; ++a) {
      for (int b = 0; b < m; ++b) K(a, b) = 2 * H(idx[a], idx[b]);
      K(a, m) = K(m, a) = 1;
      rhs[a] = 2 * c[idx[a]];
    }
    rhs[m] = 1;
    const Eigen::VectorXd sol = K.fullPivLu().solve(rhs);
    Eigen::VectorXd w = Eigen::VectorXd::Zero(n);
    bool feasible = sol.allFinite();
    for (int a = 0; a < m && feasible; ++a) {
      if (sol[a] < -1e-12) feasible = false;
      w[idx[a]] = std::max(0.0, sol[a]);
    }
    if (!feasible) continue;
    w /= w.sum();
    const double obj = w.dot(H * w) - 2 * c.dot(w);
    if (obj < best_obj) {
      best_obj = obj;
      best = w;
    }
  }
  return best;
}

class PoseTrainer {
 public:
  PoseTrainer(const BodyTemplate& body, const TrainOptions& o,
              const std::vector<PoseSample>& samples, const std::vector<Mat9>& subject_shapes,
              ModelData* model)
      : body_(body), o_(o), samples_(samples), subject_(subject_shapes), m_(model) {}

  bool Symmetric() const { return o_.variant == Variant::kSymmetric; }

  // Faces trained directly: canonical faces for kSymmetric (the mirrors follow), else all.
  bool Trains(int f) const { return !Symmetric() || IsCanonical(body_, f); }

  Eigen::Matrix3d BlendRotation(int f, const PoseSample& s) const {
    Eigen::Matrix3d R = Eigen::Matrix3d::Zero();
    for (int k = 0; k < kMaxBlendParts; ++k) {
      const int p = m_->blend_parts(f, k);
      if (p >= 0) R += static_cast<double>(m_->blend_weights(f, k)) * s.world[p];
    }
    return R;
  }

  // Q_f at a sample: Q⁰ + Σ_j Σ_i θ̂_{c_j, i} Q^{j,i} over the face's used joint slots.
  Eigen::Matrix3d Q(int f, const PoseSample& s) const {
    const float* coeffs = m_->pose_coeffs.row(f).data();
    Eigen::Matrix3d q;
    for (int i = 0; i < 9; ++i) q(i / 3, i % 3) = coeffs[i];
    for (int j = 0; j < kJointsPerFace; ++j) {
      const int c = m_->face_joints(f, j);
      if (c < 0) continue;
      for (int k = 0; k < kFeaturesPerJoint; ++k) {
        const double phi = s.features[c][k];
        if (phi == 0) continue;
        const float* block = coeffs + 9 * (1 + j * kFeaturesPerJoint + k);
        for (int i = 0; i < 9; ++i) q(i / 3, i % 3) += phi * block[i];
      }
    }
    return q;
  }

  // Eq. 6 as a ridge regression per face: Q_f(θ_j) ē_k ≈ (R_f S_f)⁻¹ e_k over all samples, in the
  // features φ = (1, θ̂ of the face's used joint slots). With fix_rest_q, Q⁰ = I and only the pose
  // coefficients are regressed (on the residual u − ē): the subject shapes S_f were solved from
  // the rest registrations with Q = I, and the shape space is solved with ẽ = Q⁰ ē, so a free Q⁰
  // would make training's R S_subj Q(θ) and the runtime's R S(β) Q(θ) disagree by Q⁰ away from the
  // rest pose (S(β) ≈ S_subj Q⁰⁻¹).
  // The normal matrix is G ⊗ E (G = Σ φφᵀ over the samples, E = Σ_k ē_k ē_kᵀ) plus the ridge. G
  // depends on the face only through its joints, so it is summed once per distinct joint list
  // (less the rare samples a face skips), and the right-hand side Σ φ ⊗ U is one product per
  // joint of the samples' features (shared by all faces) with the face's U: the cost per face is
  // linear in the number of joints, not quadratic.
  void QStep(int threads) {
    const int nf = body_.num_faces(), ns = static_cast<int>(samples_.size());
    const bool fixed_rest = o_.fix_rest_q;
    // Each joint's features over the samples (ns x 9), for every part (the root's are unused).
    const int np = body_.num_parts();
    std::vector<Eigen::Matrix<double, Eigen::Dynamic, kFeaturesPerJoint>> features(np);
    for (int c = 0; c < np; ++c) {
      features[c].resize(ns, kFeaturesPerJoint);
      for (int j = 0; j < ns; ++j)
        for (int i = 0; i < kFeaturesPerJoint; ++i) features[c](j, i) = samples_[j].features[c][i];
    }
    // G over all samples for every distinct list of used joints.
    using JointList = std::vector<int>;
    auto joints_of = [&](int f) {
      JointList l;
      for (int j = 0; j < kJointsPerFace; ++j)
        if (m_->face_joints(f, j) >= 0) l.push_back(m_->face_joints(f, j));
      return l;
    };
    std::map<JointList, int> list_index;
    std::vector<JointList> lists;
    for (int f = 0; f < nf; ++f)
      if (Trains(f) && list_index.emplace(joints_of(f), static_cast<int>(lists.size())).second)
        lists.push_back(joints_of(f));
    std::vector<Eigen::MatrixXd> gram(lists.size());
    ParallelFor(static_cast<int>(lists.size()), threads, [&](int l) {
      const int m = static_cast<int>(lists[l].size());
      Eigen::MatrixXd phi(ns, 1 + kFeaturesPerJoint * m);
      phi.col(0).setOnes();
      for (int a = 0; a < m; ++a)
        phi.middleCols(1 + kFeaturesPerJoint * a, kFeaturesPerJoint) = features[lists[l][a]];
      Eigen::MatrixXd lower = Eigen::MatrixXd::Zero(phi.cols(), phi.cols());
      lower.selfadjointView<Eigen::Lower>().rankUpdate(phi.transpose());
      gram[l] = lower.selfadjointView<Eigen::Lower>();
    });
    ParallelFor(nf, threads, [&](int f) {
      if (!Trains(f)) return;
      const JointList joints = joints_of(f);
      const int m = static_cast<int>(joints.size());
      const int nphi = 1 + kFeaturesPerJoint * m, ny = 3 * nphi;
      const Edges32 eb = FaceEdges(body_.vertices, body_.faces, f);
      const Eigen::Matrix3d E = eb * eb.transpose();
      Eigen::MatrixXd G = gram[list_index.at(joints)];
      // U_s = u ēᵀ per sample, row-major, one row per sample (zero for skipped samples).
      Eigen::Matrix<double, Eigen::Dynamic, 9> U =
          Eigen::Matrix<double, Eigen::Dynamic, 9>::Zero(ns, 9);
      int used = 0;
      for (int j = 0; j < ns; ++j) {
        const PoseSample& s = samples_[j];
        const Eigen::Matrix3d M = BlendRotation(f, s) * Row9(subject_[s.subject], f);
        const double det = M.determinant();
        if (!(std::abs(det) > 1e-6)) {
          Eigen::VectorXd phi(nphi);
          phi[0] = 1;
          for (int a = 0; a < m; ++a)
            phi.segment(1 + kFeaturesPerJoint * a, kFeaturesPerJoint) =
                features[joints[a]].row(j).transpose();
          G.noalias() -= phi * phi.transpose();
          continue;
        }
        const Edges32 e = FaceEdges(MeshView{s.mesh}, body_.faces, f);
        const Edges32 u = M.inverse() * e - (fixed_rest ? eb : Edges32::Zero());
        const Eigen::Matrix3d Uj = u * eb.transpose();
        for (int i = 0; i < 9; ++i) U(j, i) = Uj(i / 3, i % 3);
        ++used;
      }
      // Bt(q, 3a + b) = Σ_s φ_q U_s(a, b).
      Eigen::MatrixXd Bt(nphi, 9);
      Bt.row(0) = U.colwise().sum();
      for (int a = 0; a < m; ++a)
        Bt.middleRows(1 + kFeaturesPerJoint * a, kFeaturesPerJoint).noalias() =
            features[joints[a]].transpose() * U;
      // Unknowns y = (3q + b): column b of Q^q's row a, for the three rows a at once.
      Eigen::MatrixXd Nm(ny, ny), rhs(ny, 3);
      for (int a = 0; a < nphi; ++a) {
        for (int b = 0; b < nphi; ++b) Nm.block<3, 3>(3 * a, 3 * b) = G(a, b) * E;
        for (int r = 0; r < 3; ++r)
          for (int c = 0; c < 3; ++c) rhs(3 * a + c, r) = Bt(a, 3 * r + c);
      }
      const double base = std::max(1, used) * E.trace();
      // More joint slots give each face more coefficients to fit the training poses with, so the
      // ridge on them grows with the slots the face uses (pose_ridge_per_joint per slot past the
      // first).
      const double pose_ridge = o_.pose_ridge + o_.pose_ridge_per_joint * std::max(0, m - 1);
      for (int i = 0; i < ny; ++i) {
        const double lambda = base * (i < 3 ? 1e-4 : pose_ridge);
        Nm(i, i) += lambda;
        if (!fixed_rest && i < 3) rhs(i, i) += lambda;  // Q⁰'s ridge pulls towards I
      }
      Eigen::MatrixXd Yt = Eigen::MatrixXd::Zero(ny, 3);
      if (fixed_rest) {
        Yt.topRows(3).setIdentity();
        if (ny > 3)
          Yt.bottomRows(ny - 3) =
              Nm.bottomRightCorner(ny - 3, ny - 3).ldlt().solve(rhs.bottomRows(ny - 3));
      } else {
        Yt = Nm.ldlt().solve(rhs);
      }
      if (o_.pose_rank > 0 && o_.pose_rank < 9 && nphi > 1)
        LimitPoseRank(G, E, pose_ridge * std::max(1, used), &Yt);
      float* out = m_->pose_coeffs.row(f).data();
      std::fill(out, out + kQCoeffsPerFace, 0.0f);
      for (int i = 0; i < 9; ++i) out[i] = static_cast<float>(Yt(i % 3, i / 3));
      for (int j = 0, a = 0; j < kJointsPerFace; ++j) {
        if (m_->face_joints(f, j) < 0) continue;
        for (int k = 0; k < kFeaturesPerJoint; ++k, ++a)
          for (int i = 0; i < 9; ++i)
            out[9 * (1 + j * kFeaturesPerJoint + k) + i] =
                static_cast<float>(Yt(3 * (1 + a) + i % 3, i / 3));
      }
    });
    if (Symmetric()) MirrorPoseCoeffs();
  }

  // The face's pose coefficients as a map C from its pose features to the 9 entries of Q − Q⁰
  // (C(3a + b, q − 1) = Q^q(a, b)), replaced by its best rank-`pose_rank` approximation in the
  // metric the training error puts on it: Σ_s ‖ΔQ(θ_s) ē‖² = ‖(I₃ ⊗ E^½) ΔC G^½‖² over the samples
  // (G the features' Gram matrix, E = Σ_k ē_k ē_kᵀ). Whitening both sides, truncating the SVD and
  // mapping back keeps the r feature combinations and deformation directions that matter most on
  // the training poses and drops the rest, which a new pose would otherwise read as noise. E has
  // no extent along the face normal and G may be singular, so both get the ridge's share on the
  // diagonal. `Yt` is the solved system: Yt(3q + b, a) = Q^q(a, b), q = 0 being Q⁰ (unchanged).
  void LimitPoseRank(const Eigen::MatrixXd& gram, const Eigen::Matrix3d& E, double ridge,
                     Eigen::MatrixXd* Yt) const {
    const int nq = static_cast<int>(Yt->rows()) / 3 - 1;
    Eigen::MatrixXd C(9, nq);
    for (int q = 0; q < nq; ++q)
      for (int a = 0; a < 3; ++a)
        for (int b = 0; b < 3; ++b) C(3 * a + b, q) = (*Yt)(3 * (q + 1) + b, a);
    // Symmetric square roots (and their inverses) by eigendecomposition.
    auto roots = [](const Eigen::MatrixXd& M, Eigen::MatrixXd* root, Eigen::MatrixXd* inv_root) {
      Eigen::SelfAdjointEigenSolver<Eigen::MatrixXd> es(M);
      const Eigen::VectorXd l = es.eigenvalues().cwiseMax(1e-300);
      *root = es.eigenvectors() * l.cwiseSqrt().asDiagonal() * es.eigenvectors().transpose();
      *inv_root = es.eigenvectors() * l.cwiseSqrt().cwiseInverse().asDiagonal() *
                  es.eigenvectors().transpose();
    };
    // The system's pose block is G ⊗ E + ridge·tr(E)·I = tr(E)·((G + ridge I) ⊗ E/tr(E)), up to
    // the ridge's cross term; the scalar tr(E) does not change the truncation.
    Eigen::MatrixXd Gp = gram.bottomRightCorner(nq, nq);
    Gp.diagonal().array() += ridge;
    Eigen::MatrixXd Er = E / std::max(E.trace(), 1e-300);
    Er.diagonal().array() += 1e-2;
    Eigen::MatrixXd g_root, g_inv, e_root, e_inv;
    roots(Gp, &g_root, &g_inv);
    roots(Er, &e_root, &e_inv);
    Eigen::MatrixXd left = Eigen::MatrixXd::Zero(9, 9), left_inv = Eigen::MatrixXd::Zero(9, 9);
    for (int a = 0; a < 3; ++a) {
      left.block(3 * a, 3 * a, 3, 3) = e_root;
      left_inv.block(3 * a, 3 * a, 3, 3) = e_inv;
    }
    Eigen::JacobiSVD<Eigen::MatrixXd> svd(left * C * g_root,
                                          Eigen::ComputeThinU | Eigen::ComputeThinV);
    const int r = std::min<int>(o_.pose_rank, static_cast<int>(svd.singularValues().size()));
    const Eigen::MatrixXd whitened = svd.matrixU().leftCols(r) *
                                     svd.singularValues().head(r).asDiagonal() *
                                     svd.matrixV().leftCols(r).transpose();
    C = left_inv * whitened * g_inv;
    for (int q = 0; q < nq; ++q)
      for (int a = 0; a < 3; ++a)
        for (int b = 0; b < 3; ++b) (*Yt)(3 * (q + 1) + b, a) = C(3 * a + b, q);
  }

  // Eq. 5: blend weights on the simplex over each face's candidate parts.
  void WStep(int threads) {
    ParallelFor(body_.num_faces(), threads, [&](int f) {
      if (!Trains(f)) return;
      std::vector<int> parts;
      for (int k = 0; k < kMaxBlendParts; ++k)
        if (m_->blend_parts(f, k) >= 0) parts.push_back(m_->blend_parts(f, k));
      const int n = static_cast<int>(parts.size());
      if (n <= 1) return;
      const Edges32 eb = FaceEdges(body_.vertices, body_.faces, f);
      Eigen::MatrixXd H = Eigen::MatrixXd::Zero(n, n);
      Eigen::VectorXd c = Eigen::VectorXd::Zero(n);
      std::vector<Edges32> a(n);
      for (const PoseSample& s : samples_) {
        const Edges32 g = Row9(subject_[s.subject], f) * Q(f, s) * eb;
        const Edges32 e = FaceEdges(MeshView{s.mesh}, body_.faces, f);
        for (int i = 0; i < n; ++i) a[i] = s.world[parts[i]] * g;
        for (int i = 0; i < n; ++i) {
          c[i] += (a[i].array() * e.array()).sum();
          for (int j = 0; j < n; ++j) H(i, j) += (a[i].array() * a[j].array()).sum();
        }
      }
      H.diagonal().array() += 1e-9 * H.trace();
      const Eigen::VectorXd w = SimplexQp(H, c);
      for (int i = 0; i < n; ++i) m_->blend_weights(f, i) = static_cast<float>(w[i]);
    });
    if (Symmetric()) MirrorBlendWeights();
  }

  // The model's own mesh for a training sample: the subject's per-face shape, the sample's
  // Procrustes pose and the current W (and Q, unless `with_q` is false), stitched and moved onto
  // the registration by the means; returns the per-vertex distances in mm. This is the training
  // residual: what the pose model cannot express even with the pose and the shape known, free of
  // any fitter or shape-transfer error.
  // `edge_error` (if given) receives per face ‖e_model − e‖² and ‖e‖² (summed over both edges):
  // the residual before stitching, which locates where the per-face model fails rather than where
  // the stitched mesh drifts to.
  std::vector<double> VertexResidual(
      const internal::Stitcher& stitcher, const PoseSample& s, bool with_q,
      std::vector<std::pair<double, double>>* edge_error = nullptr) const {
    const int nf = body_.num_faces(), nv = body_.num_vertices();
    std::vector<double> edges(6 * static_cast<size_t>(nf)), xyz(3 * static_cast<size_t>(nv)), rhs;
    if (edge_error) edge_error->resize(nf);
    for (int f = 0; f < nf; ++f) {
      const Eigen::Matrix3d M = BlendRotation(f, s) * Row9(subject_[s.subject], f) *
                                (with_q ? Q(f, s) : Eigen::Matrix3d::Identity());
      const Edges32 e = M * FaceEdges(body_.vertices, body_.faces, f);
      if (edge_error) {
        const Edges32 target = FaceEdges(MeshView{s.mesh}, body_.faces, f);
        (*edge_error)[f] = {(e - target).squaredNorm(), target.squaredNorm()};
      }
      for (int k = 0; k < 2; ++k)
        for (int d = 0; d < 3; ++d) edges[6 * f + 3 * k + d] = e(d, k);
    }
    stitcher.Solve(edges.data(), xyz.data(), &rhs);
    Eigen::Vector3d shift = Eigen::Vector3d::Zero();
    for (int i = 0; i < nv; ++i)
      for (int d = 0; d < 3; ++d) shift[d] += s.mesh[3 * i + d] - xyz[3 * i + d];
    shift /= nv;
    std::vector<double> err(nv);
    for (int i = 0; i < nv; ++i) {
      double d2 = 0;
      for (int d = 0; d < 3; ++d) {
        const double r = xyz[3 * i + d] + shift[d] - s.mesh[3 * i + d];
        d2 += r * r;
      }
      err[i] = 1000.0 * std::sqrt(d2);
    }
    return err;
  }

  // w_{σf, σb} = w_{f,b} (Eq. 2).
  void MirrorBlendWeights() {
    for (int f = 0; f < body_.num_faces(); ++f) {
      const int g = body_.face_mirror[f];
      if (g <= f) continue;
      for (int k = 0; k < kMaxBlendParts; ++k) {
        const int p = m_->blend_parts(f, k);
        m_->blend_parts(g, k) = p < 0 ? -1 : body_.parts.mirror[p];
        m_->blend_weights(g, k) = m_->blend_weights(f, k);
      }
    }
  }

  // Q_{σf}(θ) = A Q_f(θ_sym) A (Eq. 3): Q⁰_{σf} = A Q⁰_f A and, for feature (i, l) of joint slot
  // j, Q^{j,il}_{σf} = s_i s_l A Q^{j,il}_f A, with the slot's joint mirrored.
  void MirrorPoseCoeffs() {
    const Eigen::Vector3d s(-1, 1, 1);
    for (int f = 0; f < body_.num_faces(); ++f) {
      const int g = body_.face_mirror[f];
      if (g <= f) continue;
      for (int j = 0; j < kJointsPerFace; ++j) {
        const int c = m_->face_joints(f, j);
        m_->face_joints(g, j) = c < 0 ? -1 : body_.parts.mirror[c];
      }
      for (int q = 0; q < 1 + kJointsPerFace * kFeaturesPerJoint; ++q) {
        double feature_sign = 1;
        if (q > 0) {
          const int i = (q - 1) % kFeaturesPerJoint;
          feature_sign = s[i / 3] * s[i % 3];
        }
        for (int e = 0; e < 9; ++e) {
          const double conj = s[e / 3] * s[e % 3];
          m_->pose_coeffs(g, 9 * q + e) =
              static_cast<float>(feature_sign * conj) * m_->pose_coeffs(f, 9 * q + e);
        }
      }
    }
  }

 private:
  const BodyTemplate& body_;
  const TrainOptions& o_;
  const std::vector<PoseSample>& samples_;
  const std::vector<Mat9>& subject_;
  ModelData* m_;
};

// The training residual (PoseTrainer::VertexResidual) over at most `max_samples` registrations
// spread evenly over the first `n_candidates` samples (the unmirrored ones): M_abs overall, by part
// (each vertex in its dominant part), by subject, and with Q = I for comparison (what the pose
// correctives explain). A large residual means the pose model lacks capacity for the data; a small
// one with a large test error would mean it generalises badly.
nlohmann::json PoseTrainingResidual(const BodyTemplate& body, const PoseTrainer& trainer,
                                    const std::vector<PoseSample>& samples, int n_candidates,
                                    int max_samples, const internal::Stitcher& stitcher,
                                    int threads) {
  const int n = std::min(n_candidates, max_samples);
  std::vector<int> pick(n);
  for (int k = 0; k < n; ++k)
    pick[k] = static_cast<int>(static_cast<int64_t>(k) * n_candidates / n);
  std::vector<int> part_of(body.num_vertices(), 0);
  const auto pv = DominantPartVertices(body);
  for (int p = 0; p < body.num_parts(); ++p)
    for (int v : pv[p]) part_of[v] = p;
  std::vector<std::vector<double>> with_q(n), without_q(n);
  std::vector<std::vector<std::pair<double, double>>> edge_error(n);
  ParallelFor(n, threads, [&](int k) {
    with_q[k] = trainer.VertexResidual(stitcher, samples[pick[k]], true, &edge_error[k]);
    without_q[k] = trainer.VertexResidual(stitcher, samples[pick[k]], false);
  });
  const int np = body.num_parts();
  std::vector<double> part_sum(np, 0.0), part_sum_noq(np, 0.0);
  std::vector<int64_t> part_count(np, 0);
  std::map<int, std::pair<double, int64_t>> by_subject;
  double total = 0, total_noq = 0;
  int64_t count = 0;
  for (int k = 0; k < n; ++k) {
    double mesh_sum = 0;
    for (size_t i = 0; i < with_q[k].size(); ++i) {
      part_sum[part_of[i]] += with_q[k][i];
      part_sum_noq[part_of[i]] += without_q[k][i];
      ++part_count[part_of[i]];
      mesh_sum += with_q[k][i];
      total_noq += without_q[k][i];
    }
    total += mesh_sum;
    count += static_cast<int64_t>(with_q[k].size());
    auto& subj = by_subject[samples[pick[k]].subject];
    subj.first += mesh_sum;
    subj.second += static_cast<int64_t>(with_q[k].size());
  }
  // Relative edge residual by the face's part: sqrt(Σ‖e_model − e‖² / Σ‖e‖²).
  std::vector<double> edge_res(np, 0.0), edge_norm(np, 0.0);
  for (int k = 0; k < n; ++k)
    for (int f = 0; f < body.num_faces(); ++f) {
      edge_res[body.face_part[f]] += edge_error[k][f].first;
      edge_norm[body.face_part[f]] += edge_error[k][f].second;
    }
  nlohmann::json parts = nlohmann::json::object(), parts_noq = nlohmann::json::object();
  nlohmann::json parts_edge = nlohmann::json::object();
  double all_res = 0, all_norm = 0;
  for (int p = 0; p < np; ++p) {
    all_res += edge_res[p];
    all_norm += edge_norm[p];
    if (edge_norm[p] > 0) parts_edge[body.parts.names[p]] = std::sqrt(edge_res[p] / edge_norm[p]);
    if (part_count[p] == 0) continue;
    parts[body.parts.names[p]] = part_sum[p] / part_count[p];
    parts_noq[body.parts.names[p]] = part_sum_noq[p] / part_count[p];
  }
  nlohmann::json meshes = nlohmann::json::array();
  for (int k = 0; k < n; ++k) {
    const PoseSample& s = samples[pick[k]];
    // Per part: the mesh's residual and the angle of the part's rotation relative to its parent,
    // which tell a pose the model cannot express from a part whose rotation is ill-defined.
    std::vector<double> sum(np, 0.0);
    std::vector<int> cnt(np, 0);
    for (size_t i = 0; i < with_q[k].size(); ++i) {
      sum[part_of[i]] += with_q[k][i];
      ++cnt[part_of[i]];
    }
    nlohmann::json by_part = nlohmann::json::object(), angle = nlohmann::json::object();
    const Pose pose = PoseFromWorld(body.parts, s.world);
    for (int p = 0; p < np; ++p) {
      if (cnt[p] > 0) by_part[body.parts.names[p]] = sum[p] / cnt[p];
      angle[body.parts.names[p]] = pose.rotations[p].norm() * 180.0 / M_PI;
    }
    meshes.push_back({{"subject", s.subject},
                      {"pose", s.pose_name},
                      {"m_abs_mm", std::accumulate(with_q[k].begin(), with_q[k].end(), 0.0) /
                                       std::max<size_t>(1, with_q[k].size())},
                      {"by_part_mm", by_part},
                      {"rotation_deg", angle}});
  }
  nlohmann::json subjects = nlohmann::json::object();
  for (const auto& [s, v] : by_subject)
    subjects[std::to_string(s)] = v.first / std::max<int64_t>(1, v.second);
  return {{"meshes", n},
          {"m_abs_mm", count > 0 ? total / count : -1.0},
          {"m_abs_mm_without_q", count > 0 ? total_noq / count : -1.0},
          {"by_part_mm", parts},
          {"by_part_mm_without_q", parts_noq},
          {"relative_edge_residual", all_norm > 0 ? std::sqrt(all_res / all_norm) : -1.0},
          {"relative_edge_residual_by_part", parts_edge},
          {"by_subject_mm", subjects},
          {"by_mesh", meshes}};
}

// The joints whose features may drive face f's Q, in the order the slots take them: the joints of
// the face's part (its own, to its parent, and its children's), nearest the face first; then, with
// `neighbour_joints`, those of the adjacent parts (the parent's own joint and the siblings'),
// nearest first. The root has no joint of its own (its rotation is the global orientation).
std::vector<int> FaceJointCandidates(const BodyTemplate& body, int f, bool neighbour_joints) {
  const PartTree& tree = body.parts;
  const int own = body.face_part[f];
  Eigen::Vector3d centre = Eigen::Vector3d::Zero();
  for (int k = 0; k < 3; ++k) centre += body.vertices.row(body.faces(f, k)).transpose() / 3.0;
  auto by_distance = [&](std::vector<int> v) {
    std::stable_sort(v.begin(), v.end(), [&](int a, int b) {
      return (body.joints.row(a).transpose() - centre).squaredNorm() <
             (body.joints.row(b).transpose() - centre).squaredNorm();
    });
    return v;
  };
  std::vector<int> own_joints;
  if (tree.parent[own] >= 0) own_joints.push_back(own);
  for (int c : tree.Children(own)) own_joints.push_back(c);
  std::vector<int> out = by_distance(own_joints);
  if (neighbour_joints && tree.parent[own] >= 0) {
    const int parent = tree.parent[own];
    std::vector<int> near;
    if (tree.parent[parent] >= 0) near.push_back(parent);
    for (int c : tree.Children(parent))
      if (c != own) near.push_back(c);
    for (int c : by_distance(near)) out.push_back(c);
  }
  return out;
}

// Initial W from the vertices' skin weights (top kMaxBlendParts parts, the face's own part always
// included); face joints: the first `joints_per_face` of FaceJointCandidates.
void InitBlendAndJoints(const BodyTemplate& body, Variant variant, bool neighbour_support,
                        int max_blend_parts, int joints_per_face, bool neighbour_joints,
                        ModelData* m) {
  const int nf = body.num_faces(), np = body.num_parts();
  m->blend_parts.setConstant(nf, kMaxBlendParts, -1);
  m->blend_weights.setZero(nf, kMaxBlendParts);
  m->face_joints.setConstant(nf, kJointsPerFace, -1);
  for (int f = 0; f < nf; ++f) {
    if (!IsCanonical(body, f)) continue;
    const int own = body.face_part[f];
    std::vector<double> w(np, 0.0);
    for (int k = 0; k < 3; ++k)
      for (const SkinInfluence& s : body.skin_weights[body.faces(f, k)]) w[s.part] += s.weight / 3;
    std::vector<int> order(np);
    for (int p = 0; p < np; ++p) order[p] = p;
    std::stable_sort(order.begin(), order.end(), [&](int a, int b) { return w[a] > w[b]; });
    std::vector<int> chosen = {own};
    for (int p : order)
      if (p != own && w[p] > 1e-6 && static_cast<int>(chosen.size()) < max_blend_parts)
        chosen.push_back(p);
    if (neighbour_support) {
      // Free slots go to the parts adjacent to the face's own (its parent and children), nearest
      // joint first, with the minimum weight below: the W step can then blend a face with the
      // next part even where the skin weights are all on its own part, as LBS blends MakeHuman's
      // twist bones along a limb (upperarm01/02 twist up to 65° within our one upper-arm part).
      std::vector<std::pair<double, int>> adjacent;
      Eigen::Vector3d centre = Eigen::Vector3d::Zero();
      for (int k = 0; k < 3; ++k) centre += body.vertices.row(body.faces(f, k)).transpose() / 3.0;
      if (body.parts.parent[own] >= 0)
        adjacent.emplace_back((body.joints.row(own).transpose() - centre).squaredNorm(),
                              body.parts.parent[own]);
      for (int c : body.parts.Children(own))
        adjacent.emplace_back((body.joints.row(c).transpose() - centre).squaredNorm(), c);
      std::stable_sort(adjacent.begin(), adjacent.end());
      for (const auto& [d2, p] : adjacent)
        if (static_cast<int>(chosen.size()) < max_blend_parts &&
            std::find(chosen.begin(), chosen.end(), p) == chosen.end())
          chosen.push_back(p);
    }
    if (variant == Variant::kScape) chosen = {own};
    double total = 0;
    for (int p : chosen) total += variant == Variant::kScape ? 1.0 : std::max(w[p], 1e-3);
    for (size_t k = 0; k < chosen.size(); ++k) {
      m->blend_parts(f, k) = chosen[k];
      m->blend_weights(f, k) = static_cast<float>(
          (variant == Variant::kScape ? 1.0 : std::max(w[chosen[k]], 1e-3)) / total);
    }
    const std::vector<int> joints = FaceJointCandidates(body, f, neighbour_joints);
    for (int j = 0; j < joints_per_face && j < static_cast<int>(joints.size()); ++j)
      m->face_joints(f, j) = joints[j];
  }
  // Mirror faces: parts and joints mirrored, weights equal.
  for (int f = 0; f < nf; ++f) {
    const int g = body.face_mirror[f];
    if (g <= f) continue;
    for (int k = 0; k < kMaxBlendParts; ++k) {
      const int p = m->blend_parts(f, k);
      m->blend_parts(g, k) = p < 0 ? -1 : body.parts.mirror[p];
      m->blend_weights(g, k) = m->blend_weights(f, k);
    }
    for (int j = 0; j < kJointsPerFace; ++j) {
      const int c = m->face_joints(f, j);
      m->face_joints(g, j) = c < 0 ? -1 : body.parts.mirror[c];
    }
  }
  m->pose_coeffs.setZero(nf, kQCoeffsPerFace);
  for (int f = 0; f < nf; ++f)
    for (int i = 0; i < 3; ++i) m->pose_coeffs(f, 4 * i) = 1.0f;  // Q⁰ = I
}

// Joint regressor (the skinning path's joints from a shaped mesh): for every joint, weights on the
// 64 template vertices nearest it (closed under the mirror), Σ w = 1, least squares against the
// true joints of the training bodies; exactly mirror-symmetric.
std::vector<ModelData::RegressorEntry> TrainJointRegressor(const BodyTemplate& body,
                                                           const MeshSet& meshes,
                                                           const MeshSet& joints, int max_bodies) {
  std::vector<ModelData::RegressorEntry> out;
  const int np = body.num_parts();
  const int n = std::min(meshes.num_meshes, max_bodies);
  std::vector<std::vector<float>> weights_of(np);
  std::vector<std::vector<int>> cand_of(np);
  for (int p = 0; p < np; ++p) {
    const int mp = body.parts.mirror[p];
    if (mp < p) continue;  // the right side is the mirror of the left
    std::vector<std::pair<double, int>> d;
    for (int v = 0; v < body.num_vertices(); ++v)
      d.emplace_back((body.vertices.row(v) - body.joints.row(p)).squaredNorm(), v);
    std::partial_sort(d.begin(), d.begin() + 64, d.end());
    std::set<int> cs;
    for (int i = 0; i < 64; ++i) {
      cs.insert(d[i].second);
      if (mp == p) cs.insert(body.vertex_mirror[d[i].second]);
    }
    std::vector<int> cand(cs.begin(), cs.end());
    const int m = static_cast<int>(cand.size());
    Eigen::MatrixXd H = Eigen::MatrixXd::Zero(m, m);
    Eigen::VectorXd c = Eigen::VectorXd::Zero(m);
    for (int j = 0; j < n; ++j) {
      const MeshView v = View(meshes, j);
      const MeshView jt = View(joints, j);
      Eigen::MatrixXd P(3, m);
      for (int i = 0; i < m; ++i)
        for (int k = 0; k < 3; ++k) P(k, i) = v(cand[i], k);
      H.noalias() += P.transpose() * P;
      c.noalias() += P.transpose() * Eigen::Vector3d(jt(p, 0), jt(p, 1), jt(p, 2));
    }
    const double rho = 1e-4 * H.trace() / m;
    Eigen::MatrixXd K = Eigen::MatrixXd::Zero(m + 1, m + 1);
    Eigen::VectorXd rhs(m + 1);
    K.topLeftCorner(m, m) = H + rho * Eigen::MatrixXd::Identity(m, m);
    K.block(0, m, m, 1).setOnes();
    K.block(m, 0, 1, m).setOnes();
    rhs.head(m) = c + rho * Eigen::VectorXd::Constant(m, 1.0 / m);
    rhs[m] = 1;
    Eigen::VectorXd w = K.fullPivLu().solve(rhs).head(m);
    if (mp == p) {  // centre joint: w_i = w_{σ(i)}
      std::map<int, int> at;
      for (int i = 0; i < m; ++i) at[cand[i]] = i;
      Eigen::VectorXd s = w;
      for (int i = 0; i < m; ++i) s[i] = 0.5 * (w[i] + w[at[body.vertex_mirror[cand[i]]]]);
      w = s;
    }
    for (int i = 0; i < m; ++i) {
      out.push_back({p, cand[i], static_cast<float>(w[i])});
      if (mp != p) out.push_back({mp, body.vertex_mirror[cand[i]], static_cast<float>(w[i])});
    }
  }
  std::sort(out.begin(), out.end(), [](const auto& a, const auto& b) {
    return std::tie(a.part, a.vertex) < std::tie(b.part, b.vertex);
  });
  return out;
}

// SMPL-style pose correctives: each training registration is unposed by inverting its blended
// per-vertex transforms (subject rest mesh, regressed joints, Procrustes pose); the rest-space
// residuals are regressed on the joint features (R(θ_c) − I) by ridge regression.
absl::Status TrainVertexPoseCorrectives(const Dataset& data, const std::vector<PoseSample>& samples,
                                        const std::vector<int>& rest_of_subject, ModelData* m) {
  const BodyTemplate& body = data.body;
  const int nv = body.num_vertices(), np = body.num_parts();
  const int nfeat = (np - 1) * kFeaturesPerJoint;
  const int n = static_cast<int>(samples.size());
  Eigen::MatrixXd Phi(n, nfeat);
  RowMatrixXf Res(n, 3 * nv);
  for (int j = 0; j < n; ++j) {
    const PoseSample& s = samples[j];
    const int src = rest_of_subject[s.subject];
    if (src < 0)
      return absl::FailedPreconditionError("a training subject has no rest registration");
    const MeshView rest = View(data.poses.train, src);
    Vertices rest_v(nv, 3);
    for (int k = 0; k < nv; ++k)
      for (int c = 0; c < 3; ++c) rest_v(k, c) = rest(k, c);
    Vertices joints = Vertices::Zero(np, 3);
    for (const auto& e : m->joint_regressor) joints.row(e.part) += e.weight * rest_v.row(e.vertex);
    const Pose pose = PoseFromWorld(body.parts, s.world);
    const std::vector<Eigen::Isometry3d> T = PartTransforms(body.parts, joints, pose);
    // Global translation: align the posed rest with the registration by their means.
    Eigen::Vector3d mean_reg = Eigen::Vector3d::Zero(), mean_posed = Eigen::Vector3d::Zero();
    std::vector<Eigen::Matrix3d> Rv(nv);
    std::vector<Eigen::Vector3d> tv(nv);
    for (int k = 0; k < nv; ++k) {
      Eigen::Matrix3d R = Eigen::Matrix3d::Zero();
      Eigen::Vector3d t = Eigen::Vector3d::Zero();
      for (const SkinInfluence& w : body.skin_weights[k]) {
        R += w.weight * T[w.part].linear();
        t += w.weight * T[w.part].translation();
      }
      Rv[k] = R;
      tv[k] = t;
      mean_posed += R * rest_v.row(k).transpose() + t;
      mean_reg += Eigen::Vector3d(s.mesh[3 * k], s.mesh[3 * k + 1], s.mesh[3 * k + 2]);
    }
    const Eigen::Vector3d shift = (mean_reg - mean_posed) / nv;
    for (int k = 0; k < nv; ++k) {
      const Eigen::Vector3d v(s.mesh[3 * k], s.mesh[3 * k + 1], s.mesh[3 * k + 2]);
      const Eigen::Vector3d x = Rv[k].inverse() * (v - shift - tv[k]);
      for (int c = 0; c < 3; ++c) Res(j, 3 * k + c) = static_cast<float>(x[c] - rest_v(k, c));
    }
    for (int c = 1; c < np; ++c)
      for (int i = 0; i < kFeaturesPerJoint; ++i)
        Phi(j, (c - 1) * kFeaturesPerJoint + i) = s.features[c][i];
  }
  Eigen::MatrixXd H = Phi.transpose() * Phi;
  H.diagonal().array() += 1e-2 * std::max(1.0, H.trace() / nfeat);
  const Eigen::MatrixXf Hinv_PhiT = H.ldlt().solve(Phi.transpose()).cast<float>();
  m->vertex_pose_basis = Hinv_PhiT * Res;
  return absl::OkStatus();
}

// The MakeHuman poses a registration's pose name is made of: itself, or both ends of an
// interpolation "a+b@t".
std::vector<std::string> BasePoseNames(const std::string& name) {
  const size_t plus = name.find('+'), at = name.rfind('@');
  if (plus == std::string::npos || at == std::string::npos || at < plus) return {name};
  return {name.substr(0, plus), name.substr(plus + 1, at - plus - 1)};
}

// `n` of the training set's MakeHuman poses (never "rest", which the subject shapes are solved
// from, nor an interpolation), evenly spread over their sorted names so that the choice is fixed
// by the dataset and n alone.
absl::StatusOr<std::vector<std::string>> PickValidationPoses(const std::vector<PoseRecord>& records,
                                                             int n) {
  if (n == 0) return std::vector<std::string>();
  std::set<std::string> names;
  for (const PoseRecord& r : records)
    if (r.pose_name != "rest" && BasePoseNames(r.pose_name).size() == 1) names.insert(r.pose_name);
  const std::vector<std::string> sorted(names.begin(), names.end());
  const int total = static_cast<int>(sorted.size());
  if (n >= total)
    return absl::FailedPreconditionError(
        absl::StrFormat("validation_poses: %d requested but the training set has only %d poses "
                        "besides rest (at least "
                        "one must stay for training)",
                        n, total));
  std::vector<std::string> out;
  for (int k = 0; k < n; ++k)
    out.push_back(sorted[static_cast<size_t>((2 * k + 1) * total / (2 * n))]);
  return out;
}

// Validation meshes fitted and measured at most (spread evenly over the validation registrations).
constexpr int kMaxValidationMeshes = 48;

// The model's pose path alone (W, Q, joints; shape mean I): what the pose refits and the
// validation fit the training subjects' poses with, their own per-face shapes given.
absl::StatusOr<std::shared_ptr<const BodyModel>> PoseOnlyModel(const ModelData& m) {
  ModelData pose_only;
  pose_only.variant = m.variant;
  pose_only.body = m.body;
  pose_only.blend_parts = m.blend_parts;
  pose_only.blend_weights = m.blend_weights;
  pose_only.face_joints = m.face_joints;
  pose_only.pose_coeffs = m.pose_coeffs;
  const int nf = m.body.num_faces();
  pose_only.shape_mean.setZero(nf, 9);
  for (int f = 0; f < nf; ++f)
    for (int i = 0; i < 3; ++i) pose_only.shape_mean(f, 4 * i) = 1.0f;
  pose_only.joint_regressor = m.joint_regressor;
  return BodyModel::Create(std::move(pose_only));
}

}  // namespace

absl::Status TrainOptions::Validate() const {
  if (shape_components < 0 || shape_components > 2000)
    return absl::InvalidArgumentError("shape_components: must be in [0, 2000]");
  if (asym_components < 0 || asym_components > 2000)
    return absl::InvalidArgumentError("asym_components: must be in [0, 2000]");
  if (max_shape_bodies < 0) return absl::InvalidArgumentError("max_shape_bodies: must be >= 0");
  if (alternations < 1 || alternations > 20)
    return absl::InvalidArgumentError("alternations: must be in [1, 20]");
  if (!(lambda_smooth > 0)) return absl::InvalidArgumentError("lambda_smooth: must be > 0");
  if (!(lambda_sym >= 0)) return absl::InvalidArgumentError("lambda_sym: must be >= 0");
  if (!(pose_ridge > 0)) return absl::InvalidArgumentError("pose_ridge: must be > 0");
  if (!(pose_ridge_per_joint >= 0))
    return absl::InvalidArgumentError("pose_ridge_per_joint: must be >= 0");
  if (pose_rank < 0 || pose_rank > 9)
    return absl::InvalidArgumentError("pose_rank: must be in [0, 9]");
  if (validation_poses < 0) return absl::InvalidArgumentError("validation_poses: must be >= 0");
  if (threads < 0) return absl::InvalidArgumentError("threads: must be >= 0");
  if (joints_per_face < 1 || joints_per_face > kJointsPerFace)
    return absl::InvalidArgumentError(
        absl::StrCat("joints_per_face: must be in [1, ", kJointsPerFace, "]"));
  if (blend_parts < 1 || blend_parts > kMaxBlendParts)
    return absl::InvalidArgumentError(
        absl::StrCat("blend_parts: must be in [1, ", kMaxBlendParts, "]"));
  if (pose_refits < 0 || pose_refits > 5)
    return absl::InvalidArgumentError("pose_refits: must be in [0, 5]");
  if (pose_refit_iterations < 1 || pose_refit_iterations > 100)
    return absl::InvalidArgumentError("pose_refit_iterations: must be in [1, 100]");
  if (!(pose_core_weight >= 0 && pose_core_weight <= 1))
    return absl::InvalidArgumentError("pose_core_weight: must be in [0, 1]");
  return absl::OkStatus();
}

absl::StatusOr<std::vector<Mat9>> SolveRestFaceShapes(const BodyTemplate& body,
                                                      const std::vector<Vertices>& rest_meshes,
                                                      double lambda_smooth) {
  if (!(lambda_smooth > 0)) return absl::InvalidArgumentError("lambda_smooth: must be > 0");
  for (size_t i = 0; i < rest_meshes.size(); ++i)
    if (rest_meshes[i].rows() != body.num_vertices())
      return absl::InvalidArgumentError(
          absl::StrFormat("rest mesh %d has %d vertices, the template %d", i, rest_meshes[i].rows(),
                          body.num_vertices()));
  if (rest_meshes.empty()) return std::vector<Mat9>();
  Mat9 identity_q(body.num_faces(), 9);
  for (int f = 0; f < body.num_faces(); ++f) SetRow9(&identity_q, f, Eigen::Matrix3d::Identity());
  ShapeSolver solver(body, identity_q, lambda_smooth, 0.0);
  if (!solver.ok()) return absl::InternalError("shape system factorisation failed");
  return solver.Solve(rest_meshes);
}

Pose EstimatePose(const BodyTemplate& body, const Vertices& mesh) {
  return PoseFromWorld(body.parts,
                       WorldRotationsByProcrustes(body, DominantPartVertices(body), mesh));
}

absl::StatusOr<ModelData> Train(const Dataset& data, const TrainOptions& o) {
  SYMSCAPE_RETURN_IF_ERROR(o.Validate());
  const auto start = std::chrono::steady_clock::now();
  auto elapsed = [&] {
    return std::chrono::duration<double>(std::chrono::steady_clock::now() - start).count();
  };
  auto say = [&](const std::string& s) {
    if (o.progress) o.progress(absl::StrFormat("[%6.1fs] %s", elapsed(), s));
  };
  const int threads = internal::ResolveThreads(o.threads);
  const BodyTemplate& body = data.body;
  const int nf = body.num_faces(), nv = body.num_vertices();
  const bool symmetric = o.variant == Variant::kSymmetric;
  nlohmann::json info = {{"variant", VariantName(o.variant)},
                         {"manifest_digest", data.manifest_digest},
                         {"options",
                          {{"shape_components", o.shape_components},
                           {"asym_components", o.asym_components},
                           {"alternations", o.alternations},
                           {"lambda_smooth", o.lambda_smooth},
                           {"lambda_sym", symmetric ? o.lambda_sym : 0.0},
                           {"pose_ridge", o.pose_ridge},
                           {"fix_rest_q", o.fix_rest_q},
                           {"subject_relative_poses", o.subject_relative_poses},
                           {"pose_core_weight", o.pose_core_weight},
                           {"blend_neighbour_parts", o.blend_neighbour_parts},
                           {"blend_parts", o.blend_parts},
                           {"joints_per_face", o.joints_per_face},
                           {"neighbour_joints", o.neighbour_joints},
                           {"pose_refits", o.pose_refits},
                           {"pose_refit_iterations", o.pose_refit_iterations},
                           {"pose_ridge_per_joint", o.pose_ridge_per_joint},
                           {"pose_rank", o.pose_rank},
                           {"validation_poses", o.validation_poses}}}};

  const int n_shape = o.max_shape_bodies > 0
                          ? std::min(o.max_shape_bodies, data.shapes.train_sym.num_meshes)
                          : data.shapes.train_sym.num_meshes;
  if (n_shape < 2) return absl::FailedPreconditionError("training needs at least 2 shape bodies");
  if (data.poses.train.num_meshes < 1)
    return absl::FailedPreconditionError("training needs posed meshes");

  ModelData m;
  m.variant = o.variant;
  m.body = body;
  m.manifest_digest = data.manifest_digest;
  InitBlendAndJoints(body, o.variant, o.blend_neighbour_parts, o.blend_parts, o.joints_per_face,
                     o.neighbour_joints, &m);

  m.joint_regressor =
      TrainJointRegressor(body, data.shapes.train_sym, data.shapes.train_joints, 400);
  say(absl::StrFormat("joint regressor: %zu entries", m.joint_regressor.size()));

  // --- Pose samples: Procrustes per part on every training registration (and, for kSymmetric,
  // on its mirror image: tying f and σf equals training f on both, model.md "Symmetry").
  const auto part_vertices = PartCoreVertices(body, o.pose_core_weight);
  const MeshSet& pt = data.poses.train;
  std::vector<std::vector<float>> mirrored;  // owned mirrored meshes
  const int n_subjects = data.poses.subject_rest.num_meshes;
  std::vector<int> rest_of_subject(2 * n_subjects, -1);
  for (int i = 0; i < pt.num_meshes; ++i)
    if (data.poses.train_records[i].pose_name == "rest")
      rest_of_subject[data.poses.train_records[i].subject] = i;
  if (symmetric) {
    mirrored.resize(pt.num_meshes);
    ParallelFor(pt.num_meshes, threads, [&](int i) {
      const MeshView v = View(pt, i);
      mirrored[i].resize(static_cast<size_t>(nv) * 3);
      for (int k = 0; k < nv; ++k) {
        const int mk = body.vertex_mirror[k];
        mirrored[i][3 * k] = -static_cast<float>(v(mk, 0));
        mirrored[i][3 * k + 1] = static_cast<float>(v(mk, 1));
        mirrored[i][3 * k + 2] = static_cast<float>(v(mk, 2));
      }
    });
  }
  const int n_all = pt.num_meshes * (symmetric ? 2 : 1);
  std::vector<PoseSample> all_samples(n_all);
  ParallelFor(n_all, threads, [&](int i) {
    PoseSample& s = all_samples[i];
    const bool mir = i >= pt.num_meshes;
    const int src = mir ? i - pt.num_meshes : i;
    s.mesh = mir ? mirrored[src].data() : View(pt, src).p;
    s.world = WorldRotationsByProcrustes(body, part_vertices, MeshView{s.mesh});
    s.features = JointFeatures(body.parts, s.world);
    s.subject = data.poses.train_records[src].subject + (mir ? n_subjects : 0);
    s.pose_name = (mir ? "mirror:" : "") + data.poses.train_records[src].pose_name;
  });
  if (o.subject_relative_poses) {
    // A subject's own rest registration is not at the template's part rotations: Procrustes
    // against the template finds its arms and legs a few degrees off (its proportions differ),
    // while its shape S_subj below is solved with R = I, as the shape space is (T(β, 0) is the
    // body as it stands). Measuring every pose from the subject's rest rotations,
    // R_b = R_b(pose) R_b(rest)ᵀ, makes the two agree: the rest sample gets θ = 0 and the
    // registration's edges ≈ R_f S_subj Q ē with no rotation left over for Q to absorb.
    std::vector<std::vector<Eigen::Matrix3d>> rest_world(2 * n_subjects);
    for (const PoseSample& s : all_samples)
      if (s.pose_name == "rest" || s.pose_name == "mirror:rest") rest_world[s.subject] = s.world;
    ParallelFor(n_all, threads, [&](int i) {
      PoseSample& s = all_samples[i];
      const std::vector<Eigen::Matrix3d>& r = rest_world[s.subject];
      if (r.empty()) return;  // no rest registration: the subject shape is I as well
      for (int p = 0; p < body.num_parts(); ++p) s.world[p] = s.world[p] * r[p].transpose();
      s.features = JointFeatures(body.parts, s.world);
    });
  }
  // Validation poses: every registration of them (and every interpolation that involves one) is
  // left out of the pose training, and the model's error on them is reported, so that settings
  // can be compared on poses the model has not seen without touching the test set.
  SYMSCAPE_ASSIGN_OR_RETURN(const std::vector<std::string> validation_names,
                            PickValidationPoses(data.poses.train_records, o.validation_poses));
  const std::set<std::string> validation_set(validation_names.begin(), validation_names.end());
  std::vector<int> train_regs, validation_regs;
  for (int i = 0; i < pt.num_meshes; ++i) {
    const std::string& name = data.poses.train_records[i].pose_name;
    const std::vector<std::string> bases = BasePoseNames(name);
    const bool involved = std::any_of(bases.begin(), bases.end(), [&](const std::string& b) {
      return validation_set.count(b) > 0;
    });
    if (!involved) {
      train_regs.push_back(i);
    } else if (validation_set.count(name) > 0) {
      validation_regs.push_back(i);  // interpolations with a validation pose are simply dropped
    }
  }
  // Training samples: the training registrations, then (kSymmetric) their mirror images in the
  // same order, so that sample i + n_train is the mirror of sample i.
  const int n_train = static_cast<int>(train_regs.size());
  std::vector<PoseSample> samples;
  samples.reserve(n_train * (symmetric ? 2 : 1));
  for (int i : train_regs) samples.push_back(std::move(all_samples[i]));
  if (symmetric)
    for (int i : train_regs) samples.push_back(std::move(all_samples[i + pt.num_meshes]));
  std::vector<PoseSample> validation;
  for (int i : validation_regs) validation.push_back(std::move(all_samples[i]));
  all_samples.clear();
  const int n_samples = static_cast<int>(samples.size());
  say(absl::StrFormat("pose samples: %d (%d registrations%s)", n_samples, n_train,
                      symmetric ? " + mirror images" : ""));
  if (!validation_names.empty())
    say(absl::StrFormat(
        "validation poses: %s (%d registrations held out of the pose training, %d "
        "interpolations with them dropped)",
        absl::StrJoin(validation_names, ", "), static_cast<int>(validation_regs.size()),
        pt.num_meshes - n_train - static_cast<int>(validation_regs.size())));

  // Subject shapes from each subject's rest-pose registration (no symmetry term: real subjects are
  // asymmetric).
  Mat9 identity_q(nf, 9);
  for (int f = 0; f < nf; ++f) SetRow9(&identity_q, f, Eigen::Matrix3d::Identity());
  std::vector<Mat9> subject_shapes(2 * n_subjects, identity_q);
  {
    ShapeSolver solver(body, identity_q, o.lambda_smooth, 0.0);
    if (!solver.ok()) return absl::InternalError("shape system factorisation failed");
    std::vector<MeshView> rests;
    std::vector<int> ids;
    for (int s = 0; s < 2 * n_subjects; ++s) {
      if (s >= n_subjects && !symmetric) break;
      const int src = rest_of_subject[s % n_subjects];
      if (src < 0) continue;  // held-out subjects have no training registrations
      rests.push_back(s < n_subjects ? View(pt, src) : MeshView{mirrored[src].data()});
      ids.push_back(s);
    }
    const std::vector<Mat9> solved = solver.Solve(rests);
    for (size_t k = 0; k < ids.size(); ++k) subject_shapes[ids[k]] = solved[k];
    say(absl::StrFormat("subject shapes: %zu", ids.size()));
  }

  if (o.variant == Variant::kVertex) {
    SYMSCAPE_RETURN_IF_ERROR(TrainVertexPoseCorrectives(data, samples, rest_of_subject, &m));
    say(absl::StrFormat("pose correctives: %d features",
                        static_cast<int>(m.vertex_pose_basis.rows())));
  }
  PoseTrainer trainer(body, o, samples, subject_shapes, &m);
  for (int it = 0; it < o.alternations && o.variant != Variant::kVertex; ++it) {
    trainer.QStep(threads);
    say(absl::StrFormat("pose alternation %d/%d: Q", it + 1, o.alternations));
    if (o.variant != Variant::kScape && o.variant != Variant::kVertex) {
      trainer.WStep(threads);
      say(absl::StrFormat("pose alternation %d/%d: W", it + 1, o.alternations));
    }
  }
  if (o.variant != Variant::kVertex) trainer.QStep(threads);
  // Fits one sample's pose with `model` (its W and Q, the subject's own shape), from the pose it
  // has, and stores the fitted pose's rotations and features in it.
  auto refit_sample = [&](const BodyModel& model, PoseSample& s, int iterations) {
    Vertices target(nv, 3);
    for (int k = 0; k < nv; ++k)
      for (int c = 0; c < 3; ++c) target(k, c) = s.mesh[3 * k + c];
    const Pose pose = FitPoseWithFaceShapes(model, subject_shapes[s.subject], target,
                                            PoseFromWorld(body.parts, s.world), iterations);
    s.world = WorldRotations(body.parts, pose);
    s.features = JointFeatures(body.parts, s.world);
    return pose;
  };
  for (int refit = 0; refit < o.pose_refits && o.variant != Variant::kVertex; ++refit) {
    // Procrustes rotations are not the poses the trained model fits best: the fitter turns parts
    // to spread the per-face errors of the stitched mesh, so at test time Q and W are read at
    // other poses than they were trained at. Refit every training pose with the model itself
    // (its W and Q, the subject's own shape), then train W and Q again at those poses.
    auto current = PoseOnlyModel(m);
    if (!current.ok()) return current.status();
    const int n_fit = n_train;  // mirror images take the mirrored pose of their original
    std::atomic<int> fitted{0};
    ParallelFor(n_fit, threads, [&](int i) {
      const Pose pose = refit_sample(**current, samples[i], o.pose_refit_iterations);
      if (symmetric) {
        PoseSample& ms = samples[i + n_train];
        ms.world = WorldRotations(body.parts, MirrorPose(body.parts, pose));
        ms.features = JointFeatures(body.parts, ms.world);
      }
      const int d = ++fitted;
      if (d % 100 == 0) say(absl::StrFormat("pose refit %d: %d/%d poses", refit + 1, d, n_fit));
    });
    for (int it = 0; it < o.alternations; ++it) {
      trainer.QStep(threads);
      if (o.variant != Variant::kScape) trainer.WStep(threads);
    }
    trainer.QStep(threads);
    say(absl::StrFormat("pose refit %d/%d: %d poses refitted, W and Q retrained", refit + 1,
                        o.pose_refits, n_fit));
  }
  say("pose training done");
  if (o.variant != Variant::kVertex) {
    auto stitcher = internal::Stitcher::Create(body.faces, nv);
    if (!stitcher.ok()) return stitcher.status();
    const nlohmann::json residual =
        PoseTrainingResidual(body, trainer, samples, n_train, 24, *stitcher, threads);
    say(absl::StrFormat("pose training residual: M_abs %.2f mm (%.2f mm with Q = I) over %d meshes",
                        residual["m_abs_mm"].get<double>(),
                        residual["m_abs_mm_without_q"].get<double>(),
                        residual["meshes"].get<int>()));
    std::string line;
    for (const auto& [name, v] : residual["by_part_mm"].items())
      line += absl::StrFormat(" %s %.1f", name, v.get<double>());
    say("  by part (mm):" + line);
    line.clear();
    for (const auto& [name, v] : residual["by_subject_mm"].items())
      line += absl::StrFormat(" %s: %.1f", name, v.get<double>());
    say("  by subject (mm):" + line);
    line.clear();
    for (const auto& [name, v] : residual["relative_edge_residual_by_part"].items())
      line += absl::StrFormat(" %s %.3f", name, v.get<double>());
    say(absl::StrFormat("  relative edge residual %.3f, by part:",
                        residual["relative_edge_residual"].get<double>()) +
        line);
    line.clear();
    for (const auto& entry : residual["by_mesh"])
      line += absl::StrFormat(" %s/%d %.1f", entry["pose"].get<std::string>(),
                              entry["subject"].get<int>(), entry["m_abs_mm"].get<double>());
    say("  by mesh (mm):" + line);
    info["pose_training_residual"] = residual;
    if (!validation.empty()) {
      // The validation registrations' poses are fitted by the trained model itself (as the
      // refits fit the training poses and as a test fit would), with the subject's own shape, so
      // that the residual is the pose model's error on poses it has not seen.
      auto current = PoseOnlyModel(m);
      if (!current.ok()) return current.status();
      const int iterations = std::max(o.pose_refit_iterations, 8);
      // `count` samples spread evenly over the first `n` of `from`, their poses fitted.
      auto fitted = [&](const std::vector<PoseSample>& from, int n, int count) {
        count = std::min(n, count);
        std::vector<PoseSample> picked(count);
        for (int k = 0; k < count; ++k)
          picked[k] = from[static_cast<size_t>(static_cast<int64_t>(k) * n / count)];
        ParallelFor(count, threads, [&](int k) { refit_sample(**current, picked[k], iterations); });
        return picked;
      };
      const std::vector<PoseSample> picked =
          fitted(validation, static_cast<int>(validation.size()), kMaxValidationMeshes);
      const int n_val = static_cast<int>(picked.size());
      const nlohmann::json vres =
          PoseTrainingResidual(body, trainer, picked, n_val, n_val, *stitcher, threads);
      // The training residual above is measured at the poses the last refit found with the model
      // before its last W/Q step (or at the Procrustes poses); measured like the validation one
      // (poses fitted by the final model), the two differ only by the poses being seen or not.
      const std::vector<PoseSample> train_picked = fitted(samples, n_train, 24);
      const nlohmann::json tres =
          PoseTrainingResidual(body, trainer, train_picked, static_cast<int>(train_picked.size()),
                               static_cast<int>(train_picked.size()), *stitcher, threads);
      say(absl::StrFormat(
          "pose training residual, poses fitted by the final model: M_abs %.2f mm over %d meshes",
          tres["m_abs_mm"].get<double>(), tres["meshes"].get<int>()));
      info["pose_training_residual_fitted"] = tres;
      say(absl::StrFormat(
          "pose validation residual: M_abs %.2f mm (%.2f mm with Q = I) over %d meshes",
          vres["m_abs_mm"].get<double>(), vres["m_abs_mm_without_q"].get<double>(),
          vres["meshes"].get<int>()));
      line.clear();
      for (const auto& [name, v] : vres["by_part_mm"].items())
        line += absl::StrFormat(" %s %.1f", name, v.get<double>());
      say("  by part (mm):" + line);
      line.clear();
      for (const auto& entry : vres["by_mesh"])
        line += absl::StrFormat(" %s/%d %.1f", entry["pose"].get<std::string>(),
                                entry["subject"].get<int>(), entry["m_abs_mm"].get<double>());
      say("  by mesh (mm):" + line);
      info["pose_validation_residual"] = vres;
    }
  }
  info["validation_poses"] = validation_names;
  mirrored.clear();

  // --- Shape space.
  Mat9 q0(nf, 9);
  for (int f = 0; f < nf; ++f)
    for (int i = 0; i < 9; ++i) q0(f, i) = m.pose_coeffs(f, i);
  m.shape_mean.resize(nf, 9);
  if (o.variant != Variant::kVertex) {
    ShapeSolver solver(body, q0, o.lambda_smooth, symmetric ? o.lambda_sym : 0.0);
    if (!solver.ok()) return absl::InternalError("shape system factorisation failed");
    RowMatrixXf X(n_shape, 9 * nf);
    const int batch = 16;
    const int n_batches = (n_shape + batch - 1) / batch;
    std::atomic<int> done{0};
    ParallelFor(n_batches, threads, [&](int b) {
      std::vector<MeshView> meshes;
      for (int j = b * batch; j < std::min(n_shape, (b + 1) * batch); ++j)
        meshes.push_back(View(data.shapes.train_sym, j));
      const std::vector<Mat9> S = solver.Solve(meshes);
      for (size_t k = 0; k < S.size(); ++k) {
        float* row = X.row(b * batch + static_cast<int>(k)).data();
        for (int f = 0; f < nf; ++f)
          for (int i = 0; i < 9; ++i) row[9 * f + i] = static_cast<float>(S[k](f, i));
        if (symmetric) SymmetriseFaceMatrices(body, 1.0, row);
      }
      const int d = done += static_cast<int>(S.size());
      if ((b + 1) % 16 == 0 || d == n_shape) say(absl::StrFormat("shape solves %d/%d", d, n_shape));
    });
    Pca pca = ComputePca(X, o.shape_components, /*centre=*/true, threads);
    if (symmetric) {
      SymmetriseFaceMatrices(body, 1.0, pca.mean.data());
      for (int k = 0; k < pca.basis.rows(); ++k)
        SymmetriseFaceMatrices(body, 1.0, pca.basis.row(k).data());
    }
    for (int f = 0; f < nf; ++f)
      for (int i = 0; i < 9; ++i) m.shape_mean(f, i) = pca.mean[9 * f + i];
    m.shape_basis = std::move(pca.basis);
    m.shape_variances = pca.variances;
    say(absl::StrFormat("shape PCA: %d components", static_cast<int>(m.shape_basis.rows())));

    if (symmetric && o.asym_components > 0) {
      // Antisymmetric space from the raw bodies: ½(S − mirror(S)) of unsymmetrised solves.
      ShapeSolver raw_solver(body, q0, o.lambda_smooth, 0.0);
      const int n_raw = std::min(n_shape, data.shapes.train_raw.num_meshes);
      RowMatrixXf Y(n_raw, 9 * nf);
      const int nb = (n_raw + batch - 1) / batch;
      ParallelFor(nb, threads, [&](int b) {
        std::vector<MeshView> meshes;
        for (int j = b * batch; j < std::min(n_raw, (b + 1) * batch); ++j)
          meshes.push_back(View(data.shapes.train_raw, j));
        const std::vector<Mat9> S = raw_solver.Solve(meshes);
        for (size_t k = 0; k < S.size(); ++k) {
          float* row = Y.row(b * batch + static_cast<int>(k)).data();
          for (int f = 0; f < nf; ++f)
            for (int i = 0; i < 9; ++i) row[9 * f + i] = static_cast<float>(S[k](f, i));
          SymmetriseFaceMatrices(body, -1.0, row);
        }
      });
      Pca apca = ComputePca(Y, o.asym_components, /*centre=*/false, threads);
      for (int k = 0; k < apca.basis.rows(); ++k)
        SymmetriseFaceMatrices(body, -1.0, apca.basis.row(k).data());
      m.asym_basis = std::move(apca.basis);
      m.asym_variances = apca.variances;
      say(absl::StrFormat("antisymmetric PCA: %d components from %d raw bodies",
                          static_cast<int>(m.asym_basis.rows()), n_raw));
    }
  } else {
    for (int f = 0; f < nf; ++f) m.shape_mean.row(f) = identity_q.row(f).cast<float>();
    // SMPL-style: PCA of vertex offsets from the template.
    RowMatrixXf X(n_shape, 3 * nv);
    for (int j = 0; j < n_shape; ++j) {
      const MeshView v = View(data.shapes.train_sym, j);
      for (int k = 0; k < nv; ++k)
        for (int c = 0; c < 3; ++c)
          X(j, 3 * k + c) = static_cast<float>(v(k, c) - body.vertices(k, c));
    }
    Pca pca = ComputePca(X, o.shape_components, true, threads);
    m.vertex_mean_offset.resize(nv, 3);
    for (int k = 0; k < nv; ++k)
      for (int c = 0; c < 3; ++c) m.vertex_mean_offset(k, c) = pca.mean[3 * k + c];
    m.vertex_basis = std::move(pca.basis);
    m.shape_variances = pca.variances;
    say(absl::StrFormat("vertex PCA: %d components", static_cast<int>(m.vertex_basis.rows())));
  }
  m.shape_basis.resize(o.variant == Variant::kVertex ? 0 : m.shape_basis.rows(), 9 * nf);
  if (o.variant == Variant::kVertex) m.shape_basis.resize(0, 9 * nf);

  info["shape_bodies"] = n_shape;
  info["pose_registrations"] = n_train;
  info["pose_validation_registrations"] = static_cast<int>(validation_regs.size());
  info["pose_samples"] = n_samples;
  info["shape_components"] =
      o.variant == Variant::kVertex ? m.vertex_basis.rows() : m.shape_basis.rows();
  info["asym_components"] = m.asym_basis.rows();
  // Training poses the fit may start a posed scan from (internal/fit_pose_library.h), and the
  // same rows as the trained model fits them (the fit starts from those).
  const double library_start = elapsed();
  absl::StatusOr<int> refitted = internal::AddPoseLibrary(body, data.poses, threads, &m);
  if (!refitted.ok()) {
    return absl::Status(refitted.status().code(),
                        absl::StrCat("refitting the pose library: the trained model: ",
                                     refitted.status().message()));
  }
  if (m.pose_library_fitted.rows() > 0) {
    say(absl::StrFormat("pose library: %d poses, %d refitted with the model in %.1f s",
                        static_cast<int>(m.pose_library.rows()), *refitted,
                        elapsed() - library_start));
  }
  info["pose_library"] = m.pose_library.rows();
  info["seconds"] = elapsed();
  info["threads"] = threads;
  m.training_info = info.dump();
  say("training done");
  return m;
}

}  // namespace symscape
