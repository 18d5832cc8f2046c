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
  int shape_components = 300;     // kept at most (bounded by the data: bodies - 1), >= 0
  int asym_components = 50;       // antisymmetric space (kSymmetric only), >= 0
  int max_shape_bodies = 0;       // use at most this many training bodies (0 = all)
  int alternations = 2;           // W/Q alternations (Eq. 4-6), >= 1
  double lambda_smooth = 0.1;     // λ1 of Eq. 9, scaled by the mean squared edge length
  double lambda_sym = 1000.0;     // λ2 of Eq. 10 (kSymmetric only), same scaling
  double pose_ridge = 0.01;       // ridge of the pose coefficients Q^q towards 0 (relative)
  // Q⁰ = I (Q(0) = I: the rest-pose geometry belongs to S, as the subject shapes the pose training
  // uses were solved with Q = I). False regresses Q⁰ too (ridge towards I); kept for comparison.
  bool fix_rest_q = true;
  int threads = 0;                // 0 = all cores
  std::function<void(const std::string&)> progress;  // one line per step (may be empty)

  absl::Status Validate() const;  // InvalidArgument naming the field
};

// Trains `options.variant` on `data`: per-part Procrustes poses, W/Q alternation (with the
// symmetric tying for kSymmetric), per-body shape solves and PCA, the joint regressor, and for
// kSymmetric the antisymmetric shape space from the raw bodies. FailedPrecondition when the
// dataset is too small for the request.
absl::StatusOr<ModelData> Train(const Dataset& data, const TrainOptions& options);

// Per-part rigid rotations (world, Procrustes/Kabsch) aligning the template's part vertices with
// `mesh`, converted to a Pose (relative rotations; translation 0).
Pose EstimatePose(const BodyTemplate& body, const Vertices& mesh);

}  // namespace symscape

#endif  // SYMSCAPE_TRAIN_H_
