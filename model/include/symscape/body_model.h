// The symmetricSCAPE body model (and its baselines): trained parameters and the runtime that
// synthesises meshes T(β, θ) and poses shaped bodies by linear blend skinning.
#ifndef SYMSCAPE_BODY_MODEL_H_
#define SYMSCAPE_BODY_MODEL_H_

#include <array>
#include <cstdint>
#include <functional>
#include <memory>
#include <mutex>
#include <string>
#include <vector>

#include <Eigen/Core>

#include "absl/status/status.h"
#include "absl/status/statusor.h"
#include "symscape/body_template.h"
#include "symscape/pose.h"
#include "symscape/types.h"

namespace symscape {

enum class Variant : uint32_t {
  kSymmetric = 0,  // symmetricSCAPE: tied W and Q, symmetric shape space (+ antisymmetric space)
  kBlend = 1,      // BlendSCAPE: no symmetry terms
  kScape = 2,      // SCAPE: each face rigidly in one part (one-hot W)
  kVertex = 3,     // SMPL-style: skinning + PCA of vertex offsets + pose correctives
};
const char* VariantName(Variant v);
absl::StatusOr<Variant> ParseVariant(const std::string& name);

// Pose features of a joint c (the joint between part c and its parent): the 9 entries of
// (R(θ_c) − I), row-major, so that every feature is zero in the rest pose.
inline constexpr int kFeaturesPerJoint = 9;
// Each face's pose-dependent deformation depends on (up to) this many joints near it (unused
// slots are -1 with zero coefficients; the training chooses how many it fills,
// TrainOptions::joints_per_face). Four slots hold every joint of the chest (its own, the neck's and
// both shoulders') and of the pelvis (abdomen and hips). Model files before format 3 have two
// slots and load with the others empty.
inline constexpr int kJointsPerFace = 4;
inline constexpr int kQCoeffsPerFace = 9 * (1 + kJointsPerFace * kFeaturesPerJoint);  // 333
// Blend weights: at most this many parts influence one face.
inline constexpr int kMaxBlendParts = 4;

// Everything a trained model holds. Plain data: BodyModel::Create() validates it.
// Matrices are row-major 3x3 blocks flattened to 9 numbers.
struct ModelData {
  Variant variant = Variant::kSymmetric;
  BodyTemplate body;

  // --- BlendSCAPE part blend W (Eq. 1): per face, parts (-1 = unused slot) and weights on the
  // simplex.
  Eigen::Matrix<int, Eigen::Dynamic, kMaxBlendParts, Eigen::RowMajor> blend_parts;
  Eigen::Matrix<float, Eigen::Dynamic, kMaxBlendParts, Eigen::RowMajor> blend_weights;

  // --- Pose-dependent deformation Q_f(θ) = Q⁰_f + Σ_q θ̂_q Q^q_f.
  // face_joints(f, j): the part whose parent joint drives feature block j (-1 = none).
  Eigen::Matrix<int, Eigen::Dynamic, kJointsPerFace, Eigen::RowMajor> face_joints;
  // |F| x 333: Q⁰ (9), then for joint slot j and feature i the 3x3 matrix Q^{j,i} (9 each).
  Eigen::Matrix<float, Eigen::Dynamic, kQCoeffsPerFace, Eigen::RowMajor> pose_coeffs;

  // --- Shape S_f(β) = S⁰_f + Σ_s β_s S^s_f (+ Σ_a γ_a A^a_f for the antisymmetric space).
  Eigen::Matrix<float, Eigen::Dynamic, 9, Eigen::RowMajor> shape_mean;  // |F| x 9
  // K x 9|F|, principal components, unit norm, ordered by decreasing variance.
  Eigen::Matrix<float, Eigen::Dynamic, Eigen::Dynamic, Eigen::RowMajor> shape_basis;
  Eigen::VectorXf shape_variances;  // K, variance of each coefficient
  // Antisymmetric shape space (kSymmetric only; may be empty): Ka x 9|F| and Ka variances.
  Eigen::Matrix<float, Eigen::Dynamic, Eigen::Dynamic, Eigen::RowMajor> asym_basis;
  Eigen::VectorXf asym_variances;

  // --- kVertex only: mean offset |V| x 3, basis K x 3|V| (x,y,z interleaved per vertex), pose
  // correctives (16 joints * 9 features) x 3|V|. Shape variances reuse shape_variances.
  VerticesF vertex_mean_offset;
  Eigen::Matrix<float, Eigen::Dynamic, Eigen::Dynamic, Eigen::RowMajor> vertex_basis;
  Eigen::Matrix<float, Eigen::Dynamic, Eigen::Dynamic, Eigen::RowMajor> vertex_pose_basis;

  // --- Skinning path: joints regressed from a shaped rest mesh as J = Σ_i w_i v_i per part.
  struct RegressorEntry {
    int part = 0;
    int vertex = 0;
    float weight = 0.0f;
  };
  std::vector<RegressorEntry> joint_regressor;

  // --- Pose library for the fit (may be empty): distinct training poses (per-part Procrustes
  // rotations of training registrations, root included) and their mirror images, one per row as
  // 3|B| axis-angle numbers (Pose::ToVector() without the translation). Fitting a scan far from
  // the rest pose starts from the best-matching of these; test poses never go in.
  Eigen::Matrix<double, Eigen::Dynamic, Eigen::Dynamic, Eigen::RowMajor> pose_library;
  // The same rows as the model itself fits their training registrations (empty, or as many rows
  // as pose_library): the search places a scan on the library's Procrustes poses skinned onto the
  // mean body, and the articulated fit then starts from, and is pulled towards, these.
  Eigen::Matrix<double, Eigen::Dynamic, Eigen::Dynamic, Eigen::RowMajor> pose_library_fitted;

  // --- Provenance.
  std::string manifest_digest;  // digest of the training data manifest
  std::string training_info;    // JSON: options, timings, data sizes
};

// Shape parameters: coefficients of the (symmetric) shape space and of the antisymmetric space.
// Either may be shorter than the model's component count (missing entries are zero).
struct ShapeParams {
  Eigen::VectorXd coefficients;
  Eigen::VectorXd asym_coefficients;
};

// A shaped body ready for real-time posing (paper Section 6.1): T(β, 0), the joints regressed from
// it, and sparse per-vertex weights.
struct SkinningRig {
  VerticesF rest;              // |V| x 3 shaped rest mesh, metres
  Vertices joints;             // |B| x 3
  std::vector<int> offsets;    // CSR offsets into parts/weights, |V| + 1
  std::vector<int> parts;      // influence parts
  std::vector<float> weights;  // influence weights
};

class BodyModel {
 public:
  // Validates `data` (counts, index ranges, finiteness) and prefactors the stitching system once.
  // InvalidArgument naming the first inconsistent field.
  static absl::StatusOr<std::shared_ptr<const BodyModel>> Create(ModelData data);

  const ModelData& data() const { return data_; }
  // Builds a model from `data` (as Create, with its errors; the data is then gone), runs `use` on
  // it and gives the data back, moved, never copied: for a caller that builds a model only to
  // compute more of its own data (the fitted pose library), so that the data is held once.
  // `use` must not keep a pointer to the model.
  static absl::StatusOr<ModelData> WithModel(ModelData data,
                                             const std::function<void(const BodyModel&)>& use);
  const BodyTemplate& body() const { return data_.body; }
  Variant variant() const { return data_.variant; }
  int num_vertices() const { return data_.body.num_vertices(); }
  int num_faces() const { return data_.body.num_faces(); }
  int num_parts() const { return data_.body.num_parts(); }
  int num_shape_components() const;
  int num_asym_components() const { return static_cast<int>(data_.asym_basis.rows()); }

  // InvalidArgument naming the field when `shape` has more components than the model or
  // non-finite values, or `pose` has the wrong number of parts or non-finite values.
  absl::Status ValidateParams(const ShapeParams& shape, const Pose& pose) const;

  // T(β, θ): the full model mesh (per-face R S Q, then the stitching solve). Placement: the root
  // part's vertex centroid follows the root's rigid transform of the template.
  absl::StatusOr<Vertices> Synthesize(const ShapeParams& shape, const Pose& pose) const;

  // Per-face shape matrices S_f(β), row-major 9 numbers per face (|F| x 9).
  absl::StatusOr<Eigen::Matrix<double, Eigen::Dynamic, 9, Eigen::RowMajor>> FaceShapes(
      const ShapeParams& shape) const;
  // Per-face pose-dependent matrices Q_f(θ) (|F| x 9) and blended rotations R_f(θ) (|F| x 9).
  // When pose_mirror_exact(), every Q_f is computed a mirror pair at a time, from one face's
  // coefficients (the same bits as face by face).
  void FacePoseDeformations(const Pose& pose,
                            Eigen::Matrix<double, Eigen::Dynamic, 9, Eigen::RowMajor>* Q,
                            Eigen::Matrix<double, Eigen::Dynamic, 9, Eigen::RowMajor>* R) const;
  // The same for the rows `faces` only, into Q and R that already have num_faces() rows (from the
  // call above); the other rows are left as they are. Leaves both untouched when the pose is
  // invalid, the matrices have another row count or a face index is out of range.
  void FacePoseDeformations(const Pose& pose, const std::vector<int>& faces,
                            Eigen::Matrix<double, Eigen::Dynamic, 9, Eigen::RowMajor>* Q,
                            Eigen::Matrix<double, Eigen::Dynamic, 9, Eigen::RowMajor>* R) const;
  // The faces whose Q_f or R_f depend on the rotation of any part in `parts` (a face blended with
  // one of them, or with one of them among its pose-dependent joints), ascending. Turning a part
  // turns its descendants too: a caller that changes part b's rotation passes b's descendants as
  // well, unless their world rotations are set back (as a search that keeps a hand still does not).
  std::vector<int> FacesDependingOn(const std::vector<int>& parts) const;
  // Whether every mirror face's pose coefficients are exactly (in float) its partner's with the
  // signs of Eq. 3, as the trainers write them; checked when the model is created.
  bool pose_mirror_exact() const;
  // Stitching (model.md): vertices minimising Σ_f Σ_k ‖(v_k − v_1) − e_{f,k}‖² given the target
  // edges of every face (|F| x 6: e_2 then e_3), then translated so that the root part's vertex
  // centroid is at `root_centroid`. Uses the factor computed in Create().
  Vertices Stitch(const Eigen::Matrix<double, Eigen::Dynamic, 6, Eigen::RowMajor>& edges,
                  const Eigen::Vector3d& root_centroid) const;
  // Stitch() for `sets` edge sets at once, each placed with the root part's centroid at the
  // origin: the vertex displacements of edge changes (the stitching is linear). `fill(f, e)`
  // writes face f's numbers of every set, e_2 then e_3 of set i at e[6i]. One pass over the
  // factor serves every set; each result is the same as Stitch(set i's edges, 0), bit for bit.
  std::vector<Vertices> StitchDisplacements(
      int sets, const std::function<void(int f, double* e)>& fill) const;
  // The transpose of StitchDisplacements' map from edges to displacements: for per-vertex
  // `forces` (|V| x 3) the per-face gradients g (|F| x 6, laid out as the edges) with
  // Σ_v forces_v · D(e)_v = Σ_f g_f · e_f for every edge set e, D(e) = Stitch(e, 0). The gradient
  // of a function of the stitched vertices with respect to the edges, in one solve. Empty when
  // `forces` does not have a row per vertex (as Stitch() for a wrong edge count).
  Eigen::Matrix<double, Eigen::Dynamic, 6, Eigen::RowMajor> StitchEdgeGradients(
      const Vertices& forces) const;
  // Where the root part's centroid goes under `pose` (rigid transform of the template's).
  Eigen::Vector3d RootCentroid(const Pose& pose) const;

  // The skinning path: T(β, 0) once, joints regressed from it.
  absl::StatusOr<SkinningRig> MakeRig(const ShapeParams& shape) const;
  // Linear blend skinning of `rig` into `out` (|V| x 3 float, row-major xyz). `pose` must have
  // num_parts() rotations (validate with ValidateParams first).
  void Skin(const SkinningRig& rig, const Pose& pose, float* out) const;

  // Joint positions regressed from a mesh with the template's topology.
  Vertices RegressJoints(const Vertices& mesh) const;

  // Data derived from this model alone that another module builds once and keeps for the model's
  // lifetime (the fit's model-constant precomputation, src/internal/fit_model_cache.h). The first
  // call runs `build`; concurrent calls wait for it; later calls return the same object. If
  // `build` throws, nothing is kept and the next call builds again. One slot, one such module.
  std::shared_ptr<const void> DerivedData(
      const std::function<std::shared_ptr<const void>()>& build) const {
    std::lock_guard<std::mutex> lock(derived_->mutex);
    if (derived_->value == nullptr) derived_->value = build();
    return derived_->value;
  }

 private:
  explicit BodyModel(ModelData data);
  absl::Status Prepare();

  ModelData data_;
  struct Impl;
  std::shared_ptr<const Impl> impl_;
  struct DerivedSlot {
    std::mutex mutex;
    std::shared_ptr<const void> value;
  };
  // Behind a pointer so that BodyModel stays copyable (a copy has the same data, so sharing the
  // slot is right).
  std::shared_ptr<DerivedSlot> derived_ = std::make_shared<DerivedSlot>();
};

}  // namespace symscape

#endif  // SYMSCAPE_BODY_MODEL_H_
