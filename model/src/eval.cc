// The paper's experiments (Section 6, Fig. 3, 4, 6) on the held-out data.
#include "symscape/eval.h"

#include <algorithm>
#include <array>
#include <chrono>
#include <cmath>
#include <limits>
#include <map>
#include <mutex>
#include <numeric>
#include <random>
#include <set>

#include <Eigen/Dense>
#include <nlohmann/json.hpp>

#include "absl/strings/str_cat.h"
#include "absl/strings/str_format.h"
#include "internal/kabsch.h"
#include "internal/parallel.h"
#include "symscape/status_macros.h"
#include "symscape/train.h"

namespace symscape {
namespace {

using internal::ParallelFor;
using Clock = std::chrono::steady_clock;

double Ms(Clock::time_point a, Clock::time_point b) {
  return std::chrono::duration<double, std::milli>(b - a).count();
}

// Column-major flattening of an |V| x 3 mesh (x block, then y, then z).
Eigen::VectorXd Flat(const Vertices& v) {
  return Eigen::Map<const Eigen::VectorXd>(v.data(), v.size());
}
Vertices Unflat(const Eigen::VectorXd& x) {
  return Eigen::Map<const Vertices>(x.data(), x.size() / 3, 3);
}

struct ErrorStats {
  double mean_mm = 0, max_mm = 0, min_mm = 0;
};
ErrorStats VertexErrors(const Vertices& a, const Vertices& b,
                        std::vector<double>* per_vertex = nullptr) {
  const Eigen::VectorXd d = (a - b).rowwise().norm() * 1000.0;
  if (per_vertex) per_vertex->assign(d.data(), d.data() + d.size());
  return {d.mean(), d.maxCoeff(), d.minCoeff()};
}

// Linear least squares over a set of displacement fields plus a free translation:
// min ‖base + Σ c_s F_s + t − target‖².
class FieldFit {
 public:
  FieldFit(Eigen::VectorXd base, Eigen::MatrixXd fields) : base_(std::move(base)) {
    const Eigen::Index n = base_.size(), k = fields.cols();
    C_.resize(n, k + 3);
    C_.leftCols(k) = fields;
    C_.rightCols(3).setZero();
    const Eigen::Index nv = n / 3;
    for (int c = 0; c < 3; ++c) C_.col(k + c).segment(c * nv, nv).setOnes();
    G_ = C_.transpose() * C_;
  }

  int num_fields() const { return static_cast<int>(C_.cols()) - 3; }

  // Best fit with the first `k` fields; returns the reconstruction.
  Eigen::VectorXd Fit(const Eigen::VectorXd& target, int k, Eigen::VectorXd* coeffs = nullptr,
                      bool with_translation = true) const {
    std::vector<int> idx(k);
    std::iota(idx.begin(), idx.end(), 0);
    if (with_translation)
      for (int c = 0; c < 3; ++c) idx.push_back(num_fields() + c);
    const int m = static_cast<int>(idx.size());
    const Eigen::VectorXd b = C_.transpose() * (target - base_);
    Eigen::MatrixXd Gs(m, m);
    Eigen::VectorXd bs(m);
    for (int i = 0; i < m; ++i) {
      bs[i] = b[idx[i]];
      for (int j = 0; j < m; ++j) Gs(i, j) = G_(idx[i], idx[j]);
    }
    Gs.diagonal().array() += 1e-12 * std::max(1.0, Gs.trace() / std::max(1, m));
    const Eigen::VectorXd c = m > 0 ? Eigen::VectorXd(Gs.ldlt().solve(bs)) : Eigen::VectorXd();
    Eigen::VectorXd out = base_;
    for (int i = 0; i < m; ++i) out += c[i] * C_.col(idx[i]);
    if (coeffs) *coeffs = c.head(k);
    return out;
  }

 private:
  Eigen::VectorXd base_;
  Eigen::MatrixXd C_, G_;
};

// Displacement fields of the first k (symmetric or antisymmetric) components at `pose`.
absl::StatusOr<Eigen::MatrixXd> ComponentFields(const BodyModel& model,
                                                const ShapeParams& base_shape, const Pose& pose,
                                                int k, bool asym, Eigen::VectorXd* base,
                                                int threads) {
  SYMSCAPE_ASSIGN_OR_RETURN(Vertices v0, model.Synthesize(base_shape, pose));
  *base = Flat(v0);
  Eigen::MatrixXd F(base->size(), k);
  absl::Status status;
  std::mutex mu;
  ParallelFor(k, threads, [&](int s) {
    ShapeParams p = base_shape;
    Eigen::VectorXd& c = asym ? p.asym_coefficients : p.coefficients;
    if (c.size() < s + 1) c.conservativeResizeLike(Eigen::VectorXd::Zero(s + 1));
    c[s] += 1.0;
    auto v = model.Synthesize(p, pose);
    if (!v.ok()) {
      std::lock_guard<std::mutex> l(mu);
      status = v.status();
      return;
    }
    F.col(s) = Flat(*v) - *base;
  });
  if (!status.ok()) return status;
  return F;
}

// Levenberg-Marquardt on the vertex residual T(β, θ) − X over the part rotations and the
// translation, with β fixed. S_f(β) is computed once. The Jacobian's rotation columns are forward
// differences, but each one re-evaluates only what the perturbed joint changes: perturbing part
// k's rotation left-multiplies the world rotation of every part below k by the same Δ, so a face
// whose blend parts all lie below k (and whose Q does not read joint k) just has its edges turned
// by Δ; the faces near the joint get R_f and Q_f updated by their linear increments; every other
// face keeps its edges. Then one stitch (a back-substitution) per column. Accepted steps always
// use the model's own full evaluation, so the cost is exact whatever the Jacobian.
class PoseFitter {
 public:
  using FaceMat = Eigen::Matrix<double, Eigen::Dynamic, 9, Eigen::RowMajor>;
  using EdgeMat = Eigen::Matrix<double, Eigen::Dynamic, 6, Eigen::RowMajor>;
  using RowMat3 = Eigen::Matrix<double, 3, 3, Eigen::RowMajor>;

  PoseFitter(const BodyModel& model, const ShapeParams& shape, const Vertices& target)
      : model_(model),
        tree_(model.body().parts),
        target_(Flat(target)),
        np_(model.num_parts()),
        nf_(model.num_faces()) {
    if (model.variant() != Variant::kVertex) {
      auto S = model.FaceShapes(shape);
      if (S.ok()) S_ = std::move(*S);
    }
    if (S_.rows() != nf_) {
      shape_ = shape;  // kVertex (or a shape the model rejects): full synthesis per evaluation
      return;
    }
    Init();
  }
  // With the per-face shape matrices given directly (|F| x 9), e.g. a training subject's own.
  PoseFitter(const BodyModel& model, FaceMat face_shapes, const Vertices& target)
      : model_(model),
        tree_(model.body().parts),
        target_(Flat(target)),
        np_(model.num_parts()),
        nf_(model.num_faces()),
        S_(std::move(face_shapes)) {
    Init();
  }

  void Init() {
    const BodyModel& model = model_;
    const BodyTemplate& body = model.body();
    tmpl_.resize(nf_, 6);
    for (int f = 0; f < nf_; ++f)
      for (int e = 0; e < 2; ++e)
        tmpl_.block<1, 3>(f, 3 * e) =
            body.vertices.row(body.faces(f, 1 + e)) - body.vertices.row(body.faces(f, 0));
    // below[k][b]: part b is k or one of its descendants.
    std::vector<std::vector<char>> below(np_, std::vector<char>(np_, 0));
    for (int b = 0; b < np_; ++b)
      for (int a = b; a >= 0; a = tree_.parent[a]) below[a][b] = 1;
    const ModelData& d = model.data();
    has_blend_ = d.blend_parts.rows() == nf_;
    has_q_ = d.pose_coeffs.rows() == nf_ && d.face_joints.rows() == nf_;
    rigid_.resize(np_);
    mixed_.resize(np_);
    for (int f = 0; f < nf_; ++f)
      for (int k = 0; k < np_; ++k) {
        int n_below = 0, n_parts = 0;
        for (int slot = 0; slot < kMaxBlendParts; ++slot) {
          const int p = has_blend_ ? d.blend_parts(f, slot) : (slot == 0 ? body.face_part[f] : -1);
          if (p < 0) continue;
          ++n_parts;
          n_below += below[k][p];
        }
        bool reads_joint = false;
        for (int j = 0; has_q_ && j < kJointsPerFace; ++j) reads_joint |= d.face_joints(f, j) == k;
        if (n_below == n_parts && n_parts > 0 && !reads_joint) {
          rigid_[k].push_back(f);
        } else if (n_below > 0 || reads_joint) {
          mixed_[k].push_back(f);
        }
      }
    below_ = std::move(below);
  }

  static constexpr double kRelativeTolerance = 1e-5;

  // The fitter's model mesh at `p` (its shape, however it was given); empty if it fails.
  Vertices MeshAt(const Pose& p) const {
    State st;
    if (!Evaluate(p, &st)) return Vertices();
    return Unflat(st.r + target_);
  }

  // Fits from `pose`; `*cost_out` (if given) receives the final squared residual. The first
  // `differenced` iterations (all when negative) difference their Jacobians, 3 stitches per part;
  // the later ones take the last Jacobian with Broyden's rank-one update along the accepted step
  // (exact along it, for the cost of a product).
  Pose Fit(Pose pose, int iterations, double* cost_out, int differenced = -1) {
    State st;
    if (!Evaluate(pose, &st)) return pose;
    // Start with the best translation.
    pose.translation -= Unflat(st.r).colwise().mean().transpose();
    if (!Evaluate(pose, &st)) return pose;
    const int nr = 3 * np_, nv = static_cast<int>(target_.size() / 3);
    double cost = st.r.squaredNorm(), mu = 1e-3;
    Eigen::MatrixXd J(st.r.size(), nr + 3);
    Eigen::VectorXd last_step, last_r;  // the accepted step and the residual it started from
    for (int it = 0; it < iterations; ++it) {
      if (differenced < 0 || it < differenced || last_step.size() == 0) {
        Jacobian(pose, st, &J);
        J.rightCols(3).setZero();
        for (int c = 0; c < 3; ++c) J.col(nr + c).segment(c * nv, nv).setOnes();
      } else {
        // J += (Δr − J s) sᵀ / sᵀs: the secant condition J s = Δr for the step just taken.
        const Eigen::VectorXd miss = (st.r - last_r) - J * last_step;
        J.noalias() += miss * (last_step.transpose() / last_step.squaredNorm());
      }
      // JᵀJ from its lower triangle (half the product; LDLT reads only the lower part).
      Eigen::MatrixXd H = Eigen::MatrixXd::Zero(nr + 3, nr + 3);
      H.selfadjointView<Eigen::Lower>().rankUpdate(J.transpose());
      const Eigen::VectorXd g = J.transpose() * st.r;
      bool improved = false;
      double previous = cost;
      for (int attempt = 0; attempt < 8 && !improved; ++attempt) {
        Eigen::MatrixXd A = H;
        A.diagonal().array() += mu * (H.diagonal().array() + 1e-9);
        const Eigen::VectorXd step = -A.ldlt().solve(g);
        Pose q = pose;
        for (int k = 0; k < nr; ++k) q.rotations[k / 3][k % 3] += step[k];
        for (int c = 0; c < 3; ++c) q.translation[c] += step[nr + c];
        State sq;
        if (Evaluate(q, &sq) && sq.r.squaredNorm() < cost) {
          pose = q;
          last_step = step;
          last_r = std::move(st.r);
          st = std::move(sq);
          cost = st.r.squaredNorm();
          mu = std::max(1e-7, mu * 0.3);
          improved = true;
        } else {
          mu *= 10;
        }
      }
      // Converged: no decrease, or one too small to matter. The cost is the squared vertex
      // error, so a relative decrease of 1e-5 moves the RMS error by 5e-6 of itself (0.00004 mm
      // at 8 mm); from a Procrustes start most fits get there within 5 or 6 iterations, and the
      // tighter 1e-9 of before only spent more Jacobians (51 stitches each) on nothing visible.
      if (!improved || previous - cost < kRelativeTolerance * previous) break;
    }
    if (cost_out) *cost_out = cost;
    return pose;
  }

 private:
  struct State {
    FaceMat Q, R;
    EdgeMat edges;
    std::vector<Eigen::Matrix3d> world;
    Eigen::VectorXd r;
  };

  bool Evaluate(const Pose& p, State* st) const {
    if (S_.rows() != nf_) {
      auto v = model_.Synthesize(shape_, p);
      if (!v.ok()) return false;
      st->r = Flat(*v) - target_;
      return true;
    }
    model_.FacePoseDeformations(p, &st->Q, &st->R);
    if (st->Q.rows() != nf_ || st->R.rows() != nf_) return false;
    st->edges.resize(nf_, 6);
    for (int f = 0; f < nf_; ++f) {
      const RowMat3 D = Eigen::Map<const RowMat3>(st->R.row(f).data()) *
                        Eigen::Map<const RowMat3>(S_.row(f).data()) *
                        Eigen::Map<const RowMat3>(st->Q.row(f).data());
      for (int e = 0; e < 2; ++e)
        st->edges.block<1, 3>(f, 3 * e) = (D * tmpl_.block<1, 3>(f, 3 * e).transpose()).transpose();
    }
    st->world = WorldRotations(tree_, p);
    st->r = Flat(model_.Stitch(st->edges, model_.RootCentroid(p))) - target_;
    return st->r.allFinite();
  }

  void Jacobian(const Pose& pose, const State& st, Eigen::MatrixXd* J) const {
    const double h = 1e-6;
    const int nr = 3 * np_;
    if (S_.rows() != nf_) {
      for (int k = 0; k < nr; ++k) {
        Pose q = pose;
        q.rotations[k / 3][k % 3] += h;
        State sq;
        J->col(k) = Evaluate(q, &sq) ? Eigen::VectorXd((sq.r - st.r) / h)
                                     : Eigen::VectorXd::Zero(st.r.size());
      }
      return;
    }
    const ModelData& d = model_.data();
    // The current edges, changed in place for each column and restored after its stitch.
    EdgeMat edges = st.edges;
    const int nv = static_cast<int>(target_.size() / 3);
    for (int col = 0; col < nr; ++col) {
      const int k = col / 3;
      Pose q = pose;
      q.rotations[k][col % 3] += h;
      const Eigen::Matrix3d rel_old = AxisAngleToMatrix(pose.rotations[k]);
      const Eigen::Matrix3d rel_new = AxisAngleToMatrix(q.rotations[k]);
      const Eigen::Matrix3d parent =
          tree_.parent[k] < 0 ? Eigen::Matrix3d::Identity() : st.world[tree_.parent[k]];
      const Eigen::Matrix3d delta = parent * rel_new * rel_old.transpose() * parent.transpose();
      if (static_cast<int>(rigid_[k].size()) == nf_) {
        // Every face turns by Δ (the root's columns): the stitched mesh X turns by Δ as a whole
        // and is placed at the new root centroid, Δ (X − C(θ)) + C(θ + h), with no solve.
        const Eigen::Vector3d c_old = model_.RootCentroid(pose), c_new = model_.RootCentroid(q);
        for (int i = 0; i < nv; ++i) {
          const Eigen::Vector3d x(st.r[i] + target_[i], st.r[nv + i] + target_[nv + i],
                                  st.r[2 * nv + i] + target_[2 * nv + i]);
          const Eigen::Vector3d moved = delta * (x - c_old) + c_new;
          for (int c = 0; c < 3; ++c) (*J)(c * nv + i, col) = (moved[c] - x[c]) / h;
        }
        continue;
      }
      for (int f : rigid_[k])
        for (int e = 0; e < 2; ++e)
          edges.block<1, 3>(f, 3 * e) =
              (delta * st.edges.block<1, 3>(f, 3 * e).transpose()).transpose();
      const Eigen::Matrix3d dfeat = rel_new - rel_old;  // change of the features (R_rel − I)
      for (int f : mixed_[k]) {
        Eigen::Matrix3d R = Eigen::Map<const RowMat3>(st.R.row(f).data());
        for (int slot = 0; slot < kMaxBlendParts; ++slot) {
          const int p =
              has_blend_ ? d.blend_parts(f, slot) : (slot == 0 ? model_.body().face_part[f] : -1);
          if (p < 0 || !below_[k][p]) continue;
          const double w = has_blend_ ? static_cast<double>(d.blend_weights(f, slot)) : 1.0;
          R += w * (delta - Eigen::Matrix3d::Identity()) * st.world[p];
        }
        Eigen::Matrix3d Q = Eigen::Map<const RowMat3>(st.Q.row(f).data());
        for (int j = 0; has_q_ && j < kJointsPerFace; ++j) {
          if (d.face_joints(f, j) != k) continue;
          for (int i = 0; i < kFeaturesPerJoint; ++i) {
            const double df = dfeat(i / 3, i % 3);
            if (df == 0) continue;
            const float* c = d.pose_coeffs.row(f).data() + 9 * (1 + j * kFeaturesPerJoint + i);
            for (int e = 0; e < 9; ++e) Q(e / 3, e % 3) += df * static_cast<double>(c[e]);
          }
        }
        const Eigen::Matrix3d D = R * Eigen::Map<const RowMat3>(S_.row(f).data()) * Q;
        for (int e = 0; e < 2; ++e)
          edges.block<1, 3>(f, 3 * e) = (D * tmpl_.block<1, 3>(f, 3 * e).transpose()).transpose();
      }
      const Vertices moved = model_.Stitch(edges, model_.RootCentroid(q));
      J->col(col) = (Flat(moved) - target_ - st.r) / h;
      for (int f : rigid_[k]) edges.row(f) = st.edges.row(f);
      for (int f : mixed_[k]) edges.row(f) = st.edges.row(f);
    }
  }

  const BodyModel& model_;
  const PartTree& tree_;
  Eigen::VectorXd target_;
  int np_, nf_;
  ShapeParams shape_;
  FaceMat S_;
  EdgeMat tmpl_;
  bool has_blend_ = false, has_q_ = false;
  std::vector<std::vector<char>> below_;
  std::vector<std::vector<int>> rigid_, mixed_;  // per part: faces turned rigidly / updated
};

Pose FitPoseToRegistration(const BodyModel& model, const ShapeParams& shape, const Vertices& target,
                           Pose pose, int iterations, double* cost_out) {
  return PoseFitter(model, shape, target).Fit(std::move(pose), iterations, cost_out);
}

// `pose` with the translation that minimises the vertex error against `target` (the stitched
// mesh moves rigidly with the translation, so the best one is the mean residual).
Pose BestTranslation(const BodyModel& model, const ShapeParams& shape, const Vertices& target,
                     Pose pose) {
  auto v = model.Synthesize(shape, pose);
  if (v.ok()) pose.translation -= (*v - target).colwise().mean().transpose();
  return pose;
}

// Shape and pose of one registration: the linear shape fit and pose LM, alternated. The shape is
// fitted first, at the Procrustes pose: the LM started from the mean body turns parts to make up
// for the body's size and proportions (on the default dataset, rest registrations of subjects far
// from the mean came out with the root turned by 35-94° and joints bent by 80-153°, 11-17 mm from
// their own registration), and a shape fitted at such a pose is not the subject's. The rounds keep
// the (shape, pose) with the lowest error against `target`; `*error_mm` (if given) receives it.
// `ka` antisymmetric components are fitted with the k symmetric ones (0: a symmetric shape).
void FitShapeAndPose(const BodyModel& model, const Vertices& target, int k, int ka, int iterations,
                     ShapeParams* shape, Pose* pose, double* error_mm = nullptr) {
  *shape = ShapeParams{Eigen::VectorXd::Zero(k), Eigen::VectorXd::Zero(ka)};
  *pose = EstimatePose(model.body(), target);
  auto error_of = [&](const ShapeParams& s, const Pose& p) {
    auto v = model.Synthesize(s, p);
    return v.ok() ? VertexErrors(*v, target).mean_mm : std::numeric_limits<double>::infinity();
  };
  // The shape fit at `at` (its translation folded into the pose); false if the fields fail.
  auto fit_shape = [&](const Pose& at, ShapeParams* s, Pose* p) {
    Eigen::VectorXd base, asym_base;
    ShapeParams zero{Eigen::VectorXd::Zero(k), Eigen::VectorXd::Zero(ka)};
    auto F = ComponentFields(model, zero, at, k, false, &base, 1);
    if (!F.ok()) return false;
    Eigen::MatrixXd fields = std::move(*F);
    if (ka > 0) {
      auto Fa = ComponentFields(model, zero, at, ka, true, &asym_base, 1);
      if (!Fa.ok()) return false;
      fields.conservativeResize(Eigen::NoChange, k + ka);
      fields.rightCols(ka) = *Fa;
    }
    Eigen::VectorXd c;
    FieldFit(base, fields).Fit(Flat(target), k + ka, &c);
    *s = ShapeParams{c.head(k), c.tail(ka)};
    *p = BestTranslation(model, *s, target, at);
    return true;
  };
  if (k + ka > 0) fit_shape(*pose, shape, pose);
  *pose = BestTranslation(model, *shape, target, *pose);
  double best = error_of(*shape, *pose);
  for (int round = 0; round < 3; ++round) {
    ShapeParams s = *shape;
    Pose p = FitPoseToRegistration(model, s, target, *pose, iterations, nullptr);
    if (k + ka > 0 && !fit_shape(p, &s, &p)) break;
    const double e = error_of(s, p);
    if (!(e < best)) break;
    best = e;
    *shape = std::move(s);
    *pose = std::move(p);
    if (k + ka == 0) break;
  }
  if (error_mm) *error_mm = best;
}

double Median(std::vector<double> v) {
  if (v.empty()) return -1;
  std::nth_element(v.begin(), v.begin() + v.size() / 2, v.end());
  return v[v.size() / 2];
}

double Mean(const std::vector<double>& v) {
  if (v.empty()) return -1;
  return std::accumulate(v.begin(), v.end(), 0.0) / v.size();
}

// Enclosed volume of a closed mesh (divergence theorem), in the mesh's units cubed.
double MeshVolume(const Vertices& v, const Faces& faces) {
  double six_v = 0;
  for (int f = 0; f < faces.rows(); ++f)
    six_v += v.row(faces(f, 0)).dot(v.row(faces(f, 1)).cross(v.row(faces(f, 2))));
  return six_v / 6.0;
}

// Mean distance (mm) of `idx`'s vertices of `a` from `b` after the rigid motion of those vertices
// that best aligns them (Kabsch): the part's error that is not a misplacement of the part.
double RigidlyAlignedError(const Vertices& a, const Vertices& b, const std::vector<int>& idx) {
  if (idx.empty()) return 0;
  const internal::RigidAlignment r = internal::Kabsch(a, b, idx);
  double sum = 0;
  for (int i : idx)
    sum += (r.rotation * (a.row(i).transpose() - r.source_centroid) -
            (b.row(i).transpose() - r.target_centroid))
               .norm();
  return 1000.0 * sum / static_cast<double>(idx.size());
}

}  // namespace

Pose FitPoseWithFaceShapes(
    const BodyModel& model,
    const Eigen::Matrix<double, Eigen::Dynamic, 9, Eigen::RowMajor>& face_shapes,
    const Vertices& target, const Pose& start, int iterations, int differenced) {
  if (model.variant() == Variant::kVertex || face_shapes.rows() != model.num_faces() ||
      target.rows() != model.num_vertices())
    return start;
  return PoseFitter(model, face_shapes, target).Fit(start, iterations, nullptr, differenced);
}

double FitShapeAndPoseToMesh(const BodyModel& model, const Vertices& target, int k, int ka,
                             int iterations, ShapeParams* shape, Pose* pose) {
  double error_mm = std::numeric_limits<double>::infinity();
  if (model.variant() == Variant::kVertex || target.rows() != model.num_vertices() || k < 0 ||
      k > model.num_shape_components() || ka < 0 || ka > model.num_asym_components() ||
      iterations < 0 || shape == nullptr || pose == nullptr) {
    return error_mm;
  }
  FitShapeAndPose(model, target, k, ka, iterations, shape, pose, &error_mm);
  return error_mm;
}

absl::Status EvalOptions::Validate() const {
  for (int k : components)
    if (k < 0) return absl::InvalidArgumentError("components: must be >= 0");
  if (max_test_bodies < 0) return absl::InvalidArgumentError("max_test_bodies: must be >= 0");
  if (pose_shape_components < 0)
    return absl::InvalidArgumentError("pose_shape_components: must be >= 0");
  if (pose_asym_components < 0)
    return absl::InvalidArgumentError("pose_asym_components: must be >= 0");
  if (max_pose_meshes < 0) return absl::InvalidArgumentError("max_pose_meshes: must be >= 0");
  if (pose_iterations < 1) return absl::InvalidArgumentError("pose_iterations: must be >= 1");
  if (threads < 0) return absl::InvalidArgumentError("threads: must be >= 0");
  return absl::OkStatus();
}

absl::StatusOr<std::string> Evaluate(const BodyModel& model, const Dataset& data,
                                     const EvalOptions& o, double load_ms,
                                     std::vector<double>* per_vertex_error_mm) {
  SYMSCAPE_RETURN_IF_ERROR(o.Validate());
  if (data.body.num_vertices() != model.num_vertices() ||
      data.body.num_faces() != model.num_faces())
    return absl::FailedPreconditionError("the dataset's template does not match the model's");
  const auto start = Clock::now();
  auto say = [&](const std::string& s) {
    if (o.progress) o.progress(absl::StrFormat("[%6.1fs] %s", Ms(start, Clock::now()) / 1000, s));
  };
  const int threads = internal::ResolveThreads(o.threads);
  const int np = model.num_parts();
  const Pose rest = Pose::Rest(np);
  nlohmann::json report;
  report["variant"] = VariantName(model.variant());
  report["model_components"] = model.num_shape_components();
  report["model_asym_components"] = model.num_asym_components();

  // --- Shape: best reconstruction of each held-out (symmetrised) body with K components.
  const int kmax = model.num_shape_components();
  const int n_bodies = o.max_test_bodies > 0
                           ? std::min(o.max_test_bodies, data.shapes.test_sym.num_meshes)
                           : data.shapes.test_sym.num_meshes;
  Eigen::VectorXd base;
  ShapeParams zero;
  SYMSCAPE_ASSIGN_OR_RETURN(Eigen::MatrixXd fields,
                            ComponentFields(model, zero, rest, kmax, false, &base, threads));
  FieldFit fit(base, fields);
  say(absl::StrFormat("shape fields: %d components", kmax));
  std::vector<int> ks;
  for (int k : o.components) ks.push_back(std::min(k, kmax));
  std::vector<std::vector<ErrorStats>> stats(ks.size(), std::vector<ErrorStats>(n_bodies));
  std::vector<double> sym_err(n_bodies), gt_sym_err(n_bodies);
  ParallelFor(n_bodies, threads, [&](int j) {
    const Vertices x = data.shapes.test_sym.Mesh(j);
    const Eigen::VectorXd t = Flat(x);
    for (size_t i = 0; i < ks.size(); ++i) {
      const Vertices rec = Unflat(fit.Fit(t, ks[i]));
      stats[i][j] =
          VertexErrors(rec, x, (j == 0 && i + 1 == ks.size()) ? per_vertex_error_mm : nullptr);
    }
    // Symmetry of the reconstructed neutral body (no translation, all components).
    const Vertices neutral = Unflat(fit.Fit(t, kmax, nullptr, /*with_translation=*/false));
    sym_err[j] = SymmetryError(neutral, model.body().vertex_mirror) * 1000.0;
    gt_sym_err[j] = SymmetryError(x, model.body().vertex_mirror) * 1000.0;
  });
  nlohmann::json curve = nlohmann::json::array();
  for (size_t i = 0; i < ks.size(); ++i) {
    std::vector<double> mean, mx, mn;
    for (const ErrorStats& s : stats[i]) {
      mean.push_back(s.mean_mm);
      mx.push_back(s.max_mm);
      mn.push_back(s.min_mm);
    }
    curve.push_back({{"components", o.components[i]},
                     {"components_used", ks[i]},
                     {"m_abs_mm", Mean(mean)},
                     {"max_mm", Mean(mx)},
                     {"min_mm", Mean(mn)}});
  }
  report["shape_curve"] = curve;
  report["shape_test_bodies"] = n_bodies;
  report["symmetry_error_mm"] = Mean(sym_err);
  report["ground_truth_symmetry_error_mm"] = Mean(gt_sym_err);
  say("shape curve done");

  // --- Asymmetry: raw test bodies reconstructed with the symmetric space alone and with the
  // antisymmetric space added; and a symmetric body with random per-vertex asymmetry added.
  if (model.num_asym_components() > 0) {
    const int ka = model.num_asym_components();
    Eigen::VectorXd abase;
    SYMSCAPE_ASSIGN_OR_RETURN(Eigen::MatrixXd afields,
                              ComponentFields(model, zero, rest, ka, true, &abase, threads));
    Eigen::MatrixXd both(fields.rows(), kmax + ka);
    both << fields, afields;
    FieldFit fit_both(base, both);
    std::vector<double> kept, random_kept, err_sym_only, err_with_asym;
    std::mutex mu;
    const int n_raw = std::min(n_bodies, data.shapes.test_raw.num_meshes);
    ParallelFor(n_raw, threads, [&](int j) {
      const Vertices x = data.shapes.test_raw.Mesh(j);
      const Vertices xs = data.shapes.test_sym.Mesh(j);
      const Vertices a_true = 0.5 * (x - MirrorMesh(x, model.body().vertex_mirror));
      const Vertices rec = Unflat(fit_both.Fit(Flat(x), kmax + ka));
      const Vertices rec_sym = Unflat(fit.Fit(Flat(x), kmax));
      const Vertices a_rec = 0.5 * (rec - MirrorMesh(rec, model.body().vertex_mirror));
      const double frac =
          1.0 - (a_true - a_rec).squaredNorm() / std::max(1e-30, a_true.squaredNorm());
      // Random asymmetry: iid 1 mm noise, antisymmetrised, added to the symmetric body.
      std::mt19937 rng(1234 + j);
      std::normal_distribution<double> n01(0, 0.001);
      Vertices noise(x.rows(), 3);
      for (int i = 0; i < noise.size(); ++i) noise.data()[i] = n01(rng);
      noise = 0.5 * (noise - MirrorMesh(noise, model.body().vertex_mirror));
      const Vertices recn = Unflat(fit_both.Fit(Flat(xs + noise), kmax + ka));
      const Vertices recs = Unflat(fit_both.Fit(Flat(xs), kmax + ka));
      const Vertices an =
          0.5 * ((recn - recs) - MirrorMesh(recn - recs, model.body().vertex_mirror));
      const double rfrac = an.squaredNorm() / std::max(1e-30, noise.squaredNorm());
      std::lock_guard<std::mutex> l(mu);
      kept.push_back(frac);
      random_kept.push_back(rfrac);
      err_sym_only.push_back(VertexErrors(rec_sym, x).mean_mm);
      err_with_asym.push_back(VertexErrors(rec, x).mean_mm);
    });
    report["asymmetry"] = {{"real_asymmetry_kept_fraction", Mean(kept)},
                           {"random_asymmetry_kept_fraction", Mean(random_kept)},
                           {"raw_m_abs_mm_symmetric_space", Mean(err_sym_only)},
                           {"raw_m_abs_mm_with_asym_space", Mean(err_with_asym)},
                           {"asym_components", ka},
                           {"bodies", n_raw}};
    say("asymmetry done");
  }

  // --- Pose (paper Fig. 6): shape from one pose of a subject, other poses fitted with it fixed.
  const int kp = std::min(o.pose_shape_components, kmax);
  const int kpa = std::min(o.pose_asym_components, model.num_asym_components());
  std::map<int, std::vector<int>> heldout_by_subject;
  std::vector<int> mirrored, heldout_pose;
  for (int i = 0; i < data.poses.test.num_meshes; ++i) {
    const PoseRecord& r = data.poses.test_records[i];
    if (r.kind == "heldout_subject") heldout_by_subject[r.subject].push_back(i);
    if (r.kind == "mirrored") mirrored.push_back(i);
    if (r.kind == "heldout_pose") heldout_pose.push_back(i);
  }
  // At most max_pose_meshes per experiment, evenly spaced through the list: the lists are
  // ordered by subject, so the first N would all come from one or two subjects.
  auto cap = [&](const std::vector<int>& v) {
    const int n = static_cast<int>(v.size());
    if (o.max_pose_meshes <= 0 || n <= o.max_pose_meshes) return v;
    std::vector<int> out(o.max_pose_meshes);
    for (int k = 0; k < o.max_pose_meshes; ++k)
      out[k] = v[static_cast<size_t>(static_cast<int64_t>(k) * n / o.max_pose_meshes)];
    return out;
  };
  // Subject shapes: held-out subjects from their first test registration; training subjects from
  // their rest registration in the training split.
  std::map<int, int> train_rest;
  for (int i = 0; i < data.poses.train.num_meshes; ++i)
    if (data.poses.train_records[i].pose_name == "rest")
      train_rest[data.poses.train_records[i].subject] = i;
  std::map<int, ShapeParams> subject_shape;
  // Per subject, how well its shape was estimated and how far its body is from the template (the
  // pose error's dependence on the subject is read against these).
  std::map<int, nlohmann::json> subject_info;
  std::mutex mu;
  std::vector<std::pair<int, Vertices>> shape_jobs;
  std::vector<int> heldout_targets;
  for (auto& [s, idx] : heldout_by_subject) {
    shape_jobs.emplace_back(s, data.poses.test.Mesh(idx[0]));
    for (size_t k = 1; k < idx.size(); ++k) heldout_targets.push_back(idx[k]);
  }
  mirrored = cap(mirrored);
  heldout_pose = cap(heldout_pose);
  heldout_targets = cap(heldout_targets);
  std::vector<int> unmirrored;  // the same poses unmirrored, same subjects, training split
  for (int i : mirrored) {
    const PoseRecord& r = data.poses.test_records[i];
    const std::string name = r.pose_name.substr(std::string("mirror:").size());
    for (int t = 0; t < data.poses.train.num_meshes; ++t)
      if (data.poses.train_records[t].subject == r.subject &&
          data.poses.train_records[t].pose_name == name) {
        unmirrored.push_back(t);
        break;
      }
  }
  std::set<int> train_subjects;
  for (int i : mirrored) train_subjects.insert(data.poses.test_records[i].subject);
  for (int i : heldout_pose) train_subjects.insert(data.poses.test_records[i].subject);
  for (int s : train_subjects)
    if (train_rest.count(s)) shape_jobs.emplace_back(s, data.poses.train.Mesh(train_rest[s]));
  const double template_volume = MeshVolume(model.body().vertices, model.body().faces);
  const double template_height =
      model.body().vertices.col(1).maxCoeff() - model.body().vertices.col(1).minCoeff();
  ParallelFor(static_cast<int>(shape_jobs.size()), threads, [&](int i) {
    ShapeParams sh;
    Pose p;
    const Vertices& x = shape_jobs[i].second;
    double source_mm = -1;
    FitShapeAndPose(model, x, kp, kpa, o.pose_iterations, &sh, &p, &source_mm);
    nlohmann::json info;
    info["source_m_abs_mm"] = source_mm;
    double max_deg = 0;
    for (int b = 1; b < np; ++b) max_deg = std::max(max_deg, p.rotations[b].norm() * 180.0 / M_PI);
    info["source_root_deg"] = p.rotations[0].norm() * 180.0 / M_PI;
    info["source_max_joint_deg"] = max_deg;
    info["volume_ratio"] = MeshVolume(x, model.body().faces) / template_volume;
    info["height_ratio"] = (x.col(1).maxCoeff() - x.col(1).minCoeff()) / template_height;
    std::lock_guard<std::mutex> l(mu);
    subject_shape[shape_jobs[i].first] = sh;
    subject_info[shape_jobs[i].first] = std::move(info);
  });
  say(absl::StrFormat("pose experiment: %zu subject shapes", shape_jobs.size()));
  // With the oracle diagnostics, each subject's own per-face shapes too (solved from the same
  // registration as training solves its subjects' shapes): the pose fit with them has no
  // shape-space error, so it separates the pose model from the shape estimate.
  std::map<int, Eigen::Matrix<double, Eigen::Dynamic, 9, Eigen::RowMajor>> own_shape;
  if (o.pose_oracle && model.variant() != Variant::kVertex) {
    std::vector<Vertices> rests;
    for (const auto& job : shape_jobs) rests.push_back(job.second);
    auto solved = SolveRestFaceShapes(model.body(), rests, TrainOptions().lambda_smooth);
    if (!solved.ok()) return solved.status();
    for (size_t i = 0; i < shape_jobs.size(); ++i)
      own_shape[shape_jobs[i].first] = std::move((*solved)[i]);
  }
  // Each pose set is fitted from the Procrustes start (the reported numbers) and, to separate the
  // fitter's error from the model's, with the ground-truth part rotations the dataset stores:
  // the truth itself (only the translation fitted), the LM started from the truth, and the truth
  // with the shape refitted on the mesh itself (the model's floor at that pose: no fitter and no
  // shape-transfer error left).
  struct PoseErrors {
    std::vector<double> lm, oracle_pose, oracle_start, oracle_refit, lm_refit, lm_own;
    // The LM fit's error by part (each vertex in its dominant part), by subject and by mesh:
    // where the error lives.
    std::vector<double> part_sum, part_rigid_sum;  // rigid: after each part's best rigid motion
    std::vector<int64_t> part_count, part_meshes;
    std::map<int, std::vector<double>> by_subject;
    nlohmann::json by_mesh = nlohmann::json::array();
  };
  std::vector<int> part_of(model.num_vertices(), 0);
  for (int v = 0; v < model.num_vertices(); ++v) {
    double best = -1;
    for (const SkinInfluence& inf : model.body().skin_weights[v])
      if (inf.weight > best) {
        best = inf.weight;
        part_of[v] = inf.part;
      }
  }
  std::vector<std::vector<int>> part_vertices(np);
  for (int v = 0; v < model.num_vertices(); ++v) part_vertices[part_of[v]].push_back(v);
  auto pose_error = [&](const MeshSet& set, const std::vector<PoseRecord>& recs,
                        const std::vector<int>& idx) {
    const size_t n = idx.size();
    std::vector<std::array<double, 6>> errs(n, {-1, -1, -1, -1, -1, -1});
    std::vector<std::vector<double>> lm_vertex(n), lm_part_rigid(n);
    ParallelFor(static_cast<int>(n), threads, [&](int i) {
      const Vertices x = set.Mesh(idx[i]);
      auto it = subject_shape.find(recs[idx[i]].subject);
      if (it == subject_shape.end()) return;
      ShapeParams sh = it->second;
      // A mirrored registration is the mirror image of the subject: its antisymmetric part is
      // the subject's with the sign flipped (mirror(½(S − mirror S)) = −½(S − mirror S)).
      if (recs[idx[i]].kind == "mirrored") sh.asym_coefficients = -sh.asym_coefficients;
      auto error_at = [&](const ShapeParams& s, const Pose& p) {
        auto v = model.Synthesize(s, p);
        return v.ok() ? VertexErrors(*v, x).mean_mm : -1.0;
      };
      const Pose p = FitPoseToRegistration(model, sh, x, EstimatePose(model.body(), x),
                                           o.pose_iterations, nullptr);
      if (auto v = model.Synthesize(sh, p); v.ok()) {
        errs[i][0] = VertexErrors(*v, x, &lm_vertex[i]).mean_mm;
        for (int b = 0; b < np; ++b)
          lm_part_rigid[i].push_back(RigidlyAlignedError(*v, x, part_vertices[b]));
      }
      if (!o.pose_oracle) return;
      if (auto own = own_shape.find(recs[idx[i]].subject); own != own_shape.end()) {
        PoseFitter fitter(model, own->second, x);
        const Vertices v =
            fitter.MeshAt(fitter.Fit(EstimatePose(model.body(), x), o.pose_iterations, nullptr));
        if (v.rows() == x.rows()) errs[i][5] = VertexErrors(v, x).mean_mm;
      }
      auto refit_at = [&](const Pose& at) {
        Eigen::VectorXd fbase;
        ShapeParams zero_k{Eigen::VectorXd::Zero(kp), Eigen::VectorXd()};
        auto F = ComponentFields(model, zero_k, at, kp, false, &fbase, 1);
        return F.ok() ? VertexErrors(Unflat(FieldFit(fbase, *F).Fit(Flat(x), kp)), x).mean_mm
                      : -1.0;
      };
      errs[i][4] = refit_at(p);
      const Pose truth = BestTranslation(model, sh, x, recs[idx[i]].truth);
      errs[i][1] = error_at(sh, truth);
      errs[i][2] =
          error_at(sh, FitPoseToRegistration(model, sh, x, truth, o.pose_iterations, nullptr));
      errs[i][3] = refit_at(truth);
    });
    PoseErrors out;
    out.part_sum.assign(np, 0.0);
    out.part_rigid_sum.assign(np, 0.0);
    out.part_count.assign(np, 0);
    out.part_meshes.assign(np, 0);
    for (size_t i = 0; i < n; ++i) {
      if (errs[i][0] < 0) continue;
      std::vector<double> mesh_part(np, 0.0);
      for (size_t v = 0; v < lm_vertex[i].size(); ++v) {
        out.part_sum[part_of[v]] += lm_vertex[i][v];
        mesh_part[part_of[v]] += lm_vertex[i][v];
        ++out.part_count[part_of[v]];
      }
      nlohmann::json parts = nlohmann::json::object(), rigid = nlohmann::json::object();
      for (int b = 0; b < np && lm_part_rigid[i].size() == static_cast<size_t>(np); ++b) {
        if (part_vertices[b].empty()) continue;
        parts[model.body().parts.names[b]] =
            mesh_part[b] / static_cast<double>(part_vertices[b].size());
        rigid[model.body().parts.names[b]] = lm_part_rigid[i][b];
        out.part_rigid_sum[b] += lm_part_rigid[i][b];
        ++out.part_meshes[b];
      }
      out.by_subject[recs[idx[i]].subject].push_back(errs[i][0]);
      nlohmann::json entry = {{"subject", recs[idx[i]].subject},
                              {"pose", recs[idx[i]].pose_name},
                              {"m_abs_mm", errs[i][0]},
                              {"by_part_mm", parts},
                              {"by_part_rigidly_aligned_mm", rigid}};
      if (errs[i][5] >= 0) entry["own_shape_m_abs_mm"] = errs[i][5];
      out.by_mesh.push_back(std::move(entry));
    }
    for (const auto& e : errs) {
      if (e[0] >= 0) out.lm.push_back(e[0]);
      if (e[1] >= 0) out.oracle_pose.push_back(e[1]);
      if (e[2] >= 0) out.oracle_start.push_back(e[2]);
      if (e[3] >= 0) out.oracle_refit.push_back(e[3]);
      if (e[4] >= 0) out.lm_refit.push_back(e[4]);
      if (e[5] >= 0) out.lm_own.push_back(e[5]);
    }
    return out;
  };
  nlohmann::json diagnostics, breakdown;
  auto diagnose = [&](const std::string& name, const PoseErrors& e) {
    nlohmann::json parts = nlohmann::json::object(), rigid = nlohmann::json::object(),
                   subjects = nlohmann::json::object();
    for (int b = 0; b < np; ++b) {
      if (e.part_count[b] > 0) parts[model.body().parts.names[b]] = e.part_sum[b] / e.part_count[b];
      if (e.part_meshes[b] > 0)
        rigid[model.body().parts.names[b]] = e.part_rigid_sum[b] / e.part_meshes[b];
    }
    for (const auto& [s, v] : e.by_subject) subjects[std::to_string(s)] = Mean(v);
    breakdown[name] = {{"by_part_mm", parts},
                       {"by_part_rigidly_aligned_mm", rigid},
                       {"by_subject_mm", subjects},
                       {"by_mesh", e.by_mesh}};
    diagnostics[name] = {{"lm_from_procrustes_m_abs_mm", Mean(e.lm)},
                         {"truth_pose_m_abs_mm", Mean(e.oracle_pose)},
                         {"lm_from_truth_m_abs_mm", Mean(e.oracle_start)},
                         {"truth_pose_refit_shape_m_abs_mm", Mean(e.oracle_refit)},
                         {"lm_pose_refit_shape_m_abs_mm", Mean(e.lm_refit)},
                         {"lm_own_shape_m_abs_mm", Mean(e.lm_own)},
                         {"meshes", e.lm.size()}};
  };
  const auto e_heldout = pose_error(data.poses.test, data.poses.test_records, heldout_targets);
  report["pose_m_abs_mm"] = Mean(e_heldout.lm);
  report["pose_meshes"] = e_heldout.lm.size();
  diagnose("heldout_subject", e_heldout);
  say("pose experiment: held-out subjects");
  const auto e_mirror = pose_error(data.poses.test, data.poses.test_records, mirrored);
  report["pose_mirrored_m_abs_mm"] = Mean(e_mirror.lm);
  diagnose("mirrored", e_mirror);
  const auto e_unmirror = pose_error(data.poses.train, data.poses.train_records, unmirrored);
  report["pose_unmirrored_m_abs_mm"] = Mean(e_unmirror.lm);
  diagnose("unmirrored", e_unmirror);
  say("pose experiment: mirrored and unmirrored");
  const auto e_hpose = pose_error(data.poses.test, data.poses.test_records, heldout_pose);
  report["pose_heldout_m_abs_mm"] = Mean(e_hpose.lm);
  diagnose("heldout_pose", e_hpose);
  if (o.pose_oracle) report["pose_diagnostics"] = diagnostics;
  report["pose_error_breakdown"] = breakdown;
  nlohmann::json subjects = nlohmann::json::object();
  for (auto& [sid, info] : subject_info) subjects[std::to_string(sid)] = std::move(info);
  report["pose_subjects"] = std::move(subjects);
  report["pose_shape_components"] = kp;
  report["pose_asym_components"] = kpa;
  say("pose experiments done");

  // --- Timings (one thread).
  std::mt19937 rng(7);
  std::normal_distribution<double> n01(0, 1);
  auto random_pose = [&] {
    Pose p = Pose::Rest(np);
    for (auto& r : p.rotations) r = 0.2 * Eigen::Vector3d(n01(rng), n01(rng), n01(rng));
    return p;
  };
  auto time_synthesis = [&](int k) {
    std::vector<double> t;
    for (int i = 0; i < 15; ++i) {
      ShapeParams sh{Eigen::VectorXd(k), Eigen::VectorXd()};
      for (int c = 0; c < k; ++c)
        sh.coefficients[c] = n01(rng) * std::sqrt(model.data().shape_variances[c]);
      const Pose p = random_pose();
      const auto a = Clock::now();
      auto v = model.Synthesize(sh, p);
      t.push_back(Ms(a, Clock::now()));
    }
    return Median(t);
  };
  report["synthesis_ms"] = time_synthesis(std::min(10, kmax));
  report["synthesis_all_ms"] = time_synthesis(kmax);
  report["synthesis_all_components"] = kmax;
  {
    auto rig = model.MakeRig(ShapeParams{});
    if (!rig.ok()) return rig.status();
    std::vector<float> out(3 * model.num_vertices());
    const Pose p = random_pose();
    const int frames = 2000;
    const auto a = Clock::now();
    for (int i = 0; i < frames; ++i) model.Skin(*rig, p, out.data());
    report["skinning_frame_ms"] = Ms(a, Clock::now()) / frames;
  }
  report["load_ms"] = load_ms;
  report["seconds"] = Ms(start, Clock::now()) / 1000;
  return report.dump(2);
}

std::string ShapeCurveSvg(const std::vector<std::string>& reports_json) {
  const double W = 640, H = 420, L = 70, R = 150, T = 30, B = 60;
  std::vector<nlohmann::json> reps;
  double ymax = 1;
  for (const auto& s : reports_json) {
    nlohmann::json j = nlohmann::json::parse(s, nullptr, false);
    if (j.is_discarded() || !j.contains("shape_curve")) continue;
    for (const auto& p : j["shape_curve"]) ymax = std::max(ymax, p["m_abs_mm"].get<double>());
    reps.push_back(j);
  }
  ymax = std::ceil(ymax);
  auto xpos = [&](double k) {
    return L + (W - L - R) * std::log(std::max(1.0, k)) / std::log(300.0);
  };
  auto ypos = [&](double v) { return T + (H - T - B) * (1 - v / ymax); };
  std::string s = absl::StrFormat(
      "<svg xmlns='http://www.w3.org/2000/svg' width='%.0f' height='%.0f' font-family='sans-serif' "
      "font-size='12'>\n<rect width='100%%' height='100%%' fill='white'/>\n",
      W, H);
  s += absl::StrFormat(
      "<text x='%.0f' y='18' font-size='14'>M_abs on held-out bodies vs shape components</text>\n",
      L);
  s += absl::StrFormat("<line x1='%.0f' y1='%.0f' x2='%.0f' y2='%.0f' stroke='black'/>\n", L, H - B,
                       W - R, H - B);
  s += absl::StrFormat("<line x1='%.0f' y1='%.0f' x2='%.0f' y2='%.0f' stroke='black'/>\n", L, T, L,
                       H - B);
  for (int k : {2, 5, 10, 20, 50, 100, 200, 300})
    s += absl::StrFormat("<text x='%.1f' y='%.0f' text-anchor='middle'>%d</text>\n", xpos(k),
                         H - B + 18, k);
  for (int i = 0; i <= 5; ++i) {
    const double v = ymax * i / 5;
    s += absl::StrFormat("<text x='%.0f' y='%.1f' text-anchor='end'>%.1f</text>\n", L - 6,
                         ypos(v) + 4, v);
    s += absl::StrFormat("<line x1='%.0f' y1='%.1f' x2='%.0f' y2='%.1f' stroke='#ddd'/>\n", L,
                         ypos(v), W - R, ypos(v));
  }
  s += absl::StrFormat("<text x='%.0f' y='%.0f' text-anchor='middle'>components</text>\n",
                       (L + W - R) / 2, H - 20);
  s += absl::StrFormat(
      "<text x='16' y='%.0f' transform='rotate(-90 16 %.0f)' text-anchor='middle'>M_abs "
      "(mm)</text>\n",
      (T + H - B) / 2, (T + H - B) / 2);
  const char* colours[] = {"#d62728", "#1f77b4", "#2ca02c", "#ff7f0e", "#9467bd", "#8c564b"};
  for (size_t r = 0; r < reps.size(); ++r) {
    std::string pts;
    for (const auto& p : reps[r]["shape_curve"])
      pts += absl::StrFormat("%.1f,%.1f ", xpos(p["components"].get<double>()),
                             ypos(p["m_abs_mm"].get<double>()));
    const char* c = colours[r % 6];
    s += absl::StrFormat("<polyline fill='none' stroke='%s' stroke-width='2' points='%s'/>\n", c,
                         pts);
    s += absl::StrFormat("<text x='%.0f' y='%.0f' fill='%s'>%s</text>\n", W - R + 10,
                         T + 20 + 18.0 * r, c, reps[r].value("variant", "?"));
  }
  s += "</svg>\n";
  return s;
}

std::string ErrorHeatMapSvg(const Vertices& mesh, const Faces& faces,
                            const std::vector<double>& err, double max_mm,
                            const std::string& title) {
  const double W = 420, H = 720, margin = 30;
  const double xmin = mesh.col(0).minCoeff(), xmax = mesh.col(0).maxCoeff();
  const double ymin = mesh.col(1).minCoeff(), ymax = mesh.col(1).maxCoeff();
  const double scale =
      std::min((W - 2 * margin) / (xmax - xmin), (H - 2 * margin - 40) / (ymax - ymin));
  auto px = [&](int v) { return W / 2 + (mesh(v, 0) - 0.5 * (xmin + xmax)) * scale; };
  auto py = [&](int v) { return H - margin - 30 - (mesh(v, 1) - ymin) * scale; };
  std::vector<std::pair<double, int>> order;
  for (int f = 0; f < faces.rows(); ++f) {
    const Eigen::Vector3d a = mesh.row(faces(f, 0)), b = mesh.row(faces(f, 1)),
                          c = mesh.row(faces(f, 2));
    if ((b - a).cross(c - a).z() <= 0) continue;  // back-facing (viewer on +z)
    order.emplace_back((a.z() + b.z() + c.z()) / 3, f);
  }
  std::sort(order.begin(), order.end());
  std::string s = absl::StrFormat(
      "<svg xmlns='http://www.w3.org/2000/svg' width='%.0f' height='%.0f' font-family='sans-serif' "
      "font-size='12'>\n<rect width='100%%' height='100%%' fill='white'/>\n<text x='10' "
      "y='18'>%s</text>\n",
      W, H, title);
  for (const auto& [z, f] : order) {
    const double e = (err[faces(f, 0)] + err[faces(f, 1)] + err[faces(f, 2)]) / 3;
    const double t = std::min(1.0, std::max(0.0, e / max_mm));
    // Blue (0) -> green -> red (max).
    const int r = static_cast<int>(255 * std::min(1.0, 2 * t));
    const int g = static_cast<int>(255 * (1 - std::abs(2 * t - 1)));
    const int b = static_cast<int>(255 * std::max(0.0, 1 - 2 * t));
    s += absl::StrFormat("<polygon points='%.1f,%.1f %.1f,%.1f %.1f,%.1f' fill='rgb(%d,%d,%d)'/>\n",
                         px(faces(f, 0)), py(faces(f, 0)), px(faces(f, 1)), py(faces(f, 1)),
                         px(faces(f, 2)), py(faces(f, 2)), r, g, b);
  }
  s += absl::StrFormat("<text x='10' y='%.0f'>0 mm (blue) to %.1f mm (red)</text>\n", H - 12,
                       max_mm);
  s += "</svg>\n";
  return s;
}

}  // namespace symscape
