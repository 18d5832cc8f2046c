// `symscape-model eval`: the paper's experiments on the held-out sets (model.md "Measures").
#ifndef SYMSCAPE_EVAL_H_
#define SYMSCAPE_EVAL_H_

#include <functional>
#include <string>
#include <vector>

#include "absl/status/status.h"
#include "absl/status/statusor.h"
#include "symscape/body_model.h"
#include "symscape/dataset.h"

namespace symscape {

struct EvalOptions {
  std::vector<int> components = {2, 5, 10, 20, 50, 100, 200, 300};  // shape curve points, >= 0
  int max_test_bodies = 0;  // shape experiments on at most this many test bodies (0 = all)
  // Components used to estimate a subject's shape from one pose (at most the model's): by default
  // the whole shape space, as the paper fits the model to the subject's first pose. Chosen on the
  // training split's subjects (the unmirrored set: training poses of training subjects): on the
  // default model 300 components give 5.15 mm there against 5.90 with the 50 used before (their
  // rest registrations are reproduced to 1.5-2.1 mm against 2.4-4.9).
  int pose_shape_components = 300;
  // Antisymmetric components estimated with them (the pose subjects are raw, asymmetric bodies;
  // a mirrored registration gets the subject's antisymmetric coefficients negated). 0 keeps the
  // shape symmetric, as for the variants without an antisymmetric space.
  int pose_asym_components = 0;
  int max_pose_meshes = 40;  // per pose experiment (0 = all)
  int pose_iterations = 15;  // Levenberg-Marquardt iterations per pose fit, >= 1
  // Also fit every pose mesh with its ground-truth part rotations (fixed, as the LM start, and
  // with the shape refitted), reported as pose_diagnostics: separates fitter from model error.
  bool pose_oracle = true;
  int threads = 0;  // 0 = all cores
  std::function<void(const std::string&)> progress;

  absl::Status Validate() const;
};

// Runs every experiment and returns the report as JSON text: variant, shape_curve
// [{components, m_abs_mm, max_mm, min_mm}], symmetry_error_mm, asymmetry, pose_m_abs_mm,
// pose_mirrored_m_abs_mm, pose_unmirrored_m_abs_mm, pose_heldout_m_abs_mm, pose_diagnostics
// (with pose_oracle: per pose set, the LM fit next to fits using the dataset's true rotations and
// with the shape refitted on the mesh itself, and with the subject's own per-face shapes, which
// leaves out the shape space's error), pose_error_breakdown (per pose set, the LM fit's error by
// part, each vertex in its dominant part, also after each part's best rigid motion, by subject
// and by mesh), pose_subjects (per subject: the error of its estimated shape and pose on the
// registration they were estimated from, that pose's root and largest joint angle, and its body's
// volume and height against the template's), synthesis_ms,
// synthesis_all_ms, skinning_frame_ms, load_ms (filled by the caller when it loaded the file;
// -1 otherwise). `per_vertex_error_mm` receives the per-vertex error of the first test body with
// all components (for the heat map); may be null.
absl::StatusOr<std::string> Evaluate(const BodyModel& model, const Dataset& data,
                                     const EvalOptions& options, double load_ms,
                                     std::vector<double>* per_vertex_error_mm);

// Levenberg-Marquardt fit of the part rotations and translation of `target` (a registration)
// by the model's pose path with the per-face shape matrices held fixed (|F| x 9, row-major),
// started from `start`. Returns `start` unchanged for a kVertex model or mismatched sizes. The
// first `differenced` iterations (every one when negative) take finite-difference Jacobians (3
// stitches per part); the later ones update the last one along the accepted step (Broyden).
Pose FitPoseWithFaceShapes(
    const BodyModel& model,
    const Eigen::Matrix<double, Eigen::Dynamic, 9, Eigen::RowMajor>& face_shapes,
    const Vertices& target, const Pose& start, int iterations, int differenced = -1);

// Shape (k symmetric and ka antisymmetric components, linear least squares) and pose (the
// Levenberg-Marquardt fit above, `iterations` per round) of `target`, a mesh of the model's
// topology in metres, vertex to vertex, alternated from the target's Procrustes pose as the pose
// experiments fit them. Returns the mean vertex error (mm) of the (shape, pose) kept; +infinity,
// with *shape and *pose untouched, for a kVertex model, a target without the model's vertex count,
// k outside 0..num_shape_components(), ka outside 0..num_asym_components() or iterations < 0.
double FitShapeAndPoseToMesh(const BodyModel& model, const Vertices& target, int k, int ka,
                             int iterations, ShapeParams* shape, Pose* pose);

// SVG charts: M_abs against components for one or more eval reports (JSON texts), and a
// per-vertex error heat map of a mesh (front view, colour scale 0..max_mm).
std::string ShapeCurveSvg(const std::vector<std::string>& reports_json);
std::string ErrorHeatMapSvg(const Vertices& mesh, const Faces& faces,
                            const std::vector<double>& vertex_error_mm, double max_mm,
                            const std::string& title);

}  // namespace symscape

#endif  // SYMSCAPE_EVAL_H_
