// Training the model from a prepared dataset (model.md "Training"; paper Section 4).
#ifndef SYMSCAPE_TRAIN_H_
#define SYMSCAPE_TRAIN_H_

#include <functional>
#include <string>

#include "absl/status/status.h"
#include "absl/status/statusor.h"
#include "symscape/body_model.h"
#include "symscape/dataset.h"

namespace symscape {

struct TrainOptions {
  Variant variant = Variant::kSymmetric;
  int shape_components = 300;  // kept at most (bounded by the data: bodies - 1), >= 0
  int asym_components = 50;    // antisymmetric space (kSymmetric only), >= 0
  int max_shape_bodies = 0;    // use at most this many training bodies (0 = all)
  int alternations = 2;        // W/Q alternations (Eq. 4-6), >= 1
  double lambda_smooth = 0.1;  // λ1 of Eq. 9, scaled by the mean squared edge length
  double lambda_sym = 1000.0;  // λ2 of Eq. 10 (kSymmetric only), same scaling
  double pose_ridge = 0.01;    // ridge of the pose coefficients Q^q towards 0 (relative)
  // Added to pose_ridge for every joint slot a face uses past the first: the ridge grows with the
  // number of pose coefficients a face has to fit the training poses with. >= 0.
  double pose_ridge_per_joint = 0.0;
  // Rank limit on each face's pose coefficients (model.md: keep the number of pose coefficients
  // small): the map from the face's pose features to Q − Q⁰ is replaced by its best rank-r
  // approximation in the training error's metric, r in [1, 8]; 0 or 9 = no limit (9 is full rank).
  // Rank 3 costs little (validation 6.30 against 6.22 mm without refits, 3 joint slots: the pose
  // deformation of a face is nearly rank 3) but does not help unseen poses, so it is off.
  int pose_rank = 0;
  // This many of the training set's MakeHuman poses (evenly spread over their sorted names; never
  // rest) are left out of the pose training, with every interpolation involving them, and the
  // model's error on their registrations (poses fitted by the model, subject shapes known) is
  // reported as training_info's pose_validation_residual. For choosing settings without the test
  // set; 0 = train on every pose.
  int validation_poses = 0;
  // Q⁰ = I (Q(0) = I: the rest-pose geometry belongs to S, as the subject shapes the pose training
  // uses were solved with Q = I). False regresses Q⁰ too (ridge towards I); kept for comparison.
  bool fix_rest_q = true;
  // Training poses measured from each subject's own rest registration (its Procrustes rotations
  // taken as θ = 0), so that they agree with the subject shapes, which are solved with R = I.
  // It cuts the Procrustes-pose training residual but not the fitted error (the fitter absorbs
  // the offset, and the pose refits below start from either), so it is off by default.
  bool subject_relative_poses = false;
  // Each part's training rotation is estimated (Procrustes) from the vertices with at least this
  // skinning weight on it (its rigid core); 0 = every vertex whose dominant part it is.
  double pose_core_weight = 0.0;
  // The blend W of each face may also use the parts adjacent to its own (parent, children) in
  // its free slots, not only the parts its vertices' skin weights name.
  bool blend_neighbour_parts = false;
  // At most this many parts per face in the blend W (model.md: only a few non-zero), in
  // [1, kMaxBlendParts]: the face's own part and its strongest skin-weight parts (then, with
  // blend_neighbour_parts, the adjacent ones). 1 makes R_f the face part's rotation, as SCAPE's.
  // On the default dataset's validation split (5 poses, no refits, 3 joint slots) 2 parts give
  // 6.22 mm as 4 do (the W step already puts the weight on at most two parts) and 1 gives 6.34 mm,
  // so the support stays at kMaxBlendParts.
  int blend_parts = kMaxBlendParts;
  // Joint slots of Q each face fills (model.md: Q is linear in the (R − I) features of the joints
  // adjacent to the face's part), in [1, kJointsPerFace]: the face part's own joints (its own and
  // its children's) nearest first, then, with neighbour_joints, the adjacent parts' (the parent's
  // own joint and the siblings'), nearest first. On the default dataset, with two refit rounds,
  // 3 slots give 5.58 mm on the validation poses against 5.62 mm with 2 (and held-out poses 4.99
  // against 5.03 mm, held-out subjects 6.43 against 6.62); 4 slots with the neighbours' joints fit
  // the training poses better and extrapolate worse (validation 6.89 against 6.40 mm without
  // refits), so the default is the three nearest own joints.
  int joints_per_face = 3;
  bool neighbour_joints = false;
  // After the W/Q alternations, refit every training pose with the trained model (LM, the
  // subject's own shape) and train W and Q again at those poses; this many rounds, in [0, 5].
  // Each round moves the poses on: after one, some (gym01's forearms and shins by 20–25°) are
  // still far from where the final model fits them. With 5 validation poses on the default
  // dataset the validation residual is 6.40 mm with no refit, 5.79 with one and 5.62 with two,
  // for about 300 s more CPU per round (about 70% more training time for the second). On the full
  // eval the second round moves held-out poses from 5.23 to 5.03 mm, held-out subjects from 7.00
  // to 6.62 mm and mirrored poses from 6.23 to 5.95 mm, so the default is two. A third round (3
  // joint slots) leaves validation at 5.58 mm (training poses 4.47 against 4.52 mm) for 47% more
  // CPU: the remaining error is not the poses' convergence.
  int pose_refits = 2;
  int pose_refit_iterations = 8;                     // LM iterations per refitted pose, in [1, 100]
  int threads = 0;                                   // 0 = all cores
  std::function<void(const std::string&)> progress;  // one line per step (may be empty)

  absl::Status Validate() const;  // InvalidArgument naming the field
};

// Trains `options.variant` on `data`: per-part Procrustes poses, W/Q alternation (with the
// symmetric tying for kSymmetric), per-body shape solves and PCA, the joint regressor, and for
// kSymmetric the antisymmetric shape space from the raw bodies. FailedPrecondition when the
// dataset is too small for the request.
absl::StatusOr<ModelData> Train(const Dataset& data, const TrainOptions& options);

// Each rest-pose mesh's own per-face shape matrices S_f (|F| x 9, row-major), solved as training
// solves the pose subjects' shapes: Eq. 7-9 with Q = I and no symmetry term (real subjects are
// asymmetric), λ1 = `lambda_smooth` scaled by the mean squared edge length. One factorisation
// for all meshes. InvalidArgument for a mesh that does not have the template's vertex count.
absl::StatusOr<std::vector<Eigen::Matrix<double, Eigen::Dynamic, 9, Eigen::RowMajor>>>
SolveRestFaceShapes(const BodyTemplate& body, const std::vector<Vertices>& rest_meshes,
                    double lambda_smooth);

// Per-part rigid rotations (world, Procrustes/Kabsch) aligning the template's part vertices with
// `mesh`, converted to a Pose (relative rotations; translation 0).
Pose EstimatePose(const BodyTemplate& body, const Vertices& mesh);

}  // namespace symscape

#endif  // SYMSCAPE_TRAIN_H_
