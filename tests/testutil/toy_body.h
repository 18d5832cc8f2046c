// A small, exactly mirror-symmetric toy body and "untrained" models on it, built in code for
// tests (PMP-style helpers). Everything here is deterministic for a given seed and takes
// milliseconds to build.
#ifndef SYMSCAPE_TESTUTIL_TOY_BODY_H_
#define SYMSCAPE_TESTUTIL_TOY_BODY_H_

#include <cstdint>
#include <string>

#include "absl/status/status.h"
#include "symscape/body_model.h"
#include "symscape/body_template.h"
#include "symscape/pose.h"
#include "symscape/types.h"

namespace symscape::testutil {

// The toy's layout unit: every box of the body is a whole number of units.
inline constexpr double kToyUnitM = 0.025;

// A blocky T-pose body on a voxel grid symmetric about x = 0: the union of boxes for the pelvis,
// abdomen, chest, neck, head, upper arms, forearms, hands, thighs, shins and feet (1.70 m tall,
// 1.75 m arm span, metres, y up, facing +z, left at +x, feet on y = 0). The surface is the
// boundary of the voxel set: closed, 2-manifold, one piece, genus 0. Each boundary quad is split
// into two triangles and every triangle f on the x >= 0 side is followed by its mirror, so
// face_mirror pairs faces (2m, 2m + 1) and no face is its own mirror. Parts follow
// DefaultPartTree(); joints sit at the centres of the contact rectangles between a part and its
// parent (the pelvis pivot at the pelvis centre); skin weights blend the two parts of a joint
// smoothly within a few centimetres of it, exactly mirror-symmetric.
// `resolution` subdivides each unit into resolution³ voxels: 1 gives 4,080 vertices and 8,156
// faces, 2 gives 16,314 vertices and 32,624 faces (for timing at realistic sizes).
BodyTemplate MakeToyTemplate(int resolution = 1);

// How MakeToyModelData builds an untrained model on the toy template.
struct ToyModelOptions {
  Variant variant = Variant::kSymmetric;  // kSymmetric and kBlend get the same (symmetric) data;
                                          // kScape gets one-hot W; kVertex gets vertex fields
  int num_shape_components = 4;           // symmetric shape space (vertex_basis for kVertex), >= 0
  int num_asym_components = 0;            // antisymmetric space (kSymmetric only), >= 0
  // Magnitude of the random pose-dependent deformation: per unit pose feature, the entries of
  // Q^{j,i} (SCAPE variants, dimensionless) or the vertex correctives (kVertex, metres).
  // 0 gives Q = I / no correctives.
  double pose_coeff_scale = 0.01;
  uint32_t seed = 1;
  int resolution = 1;  // MakeToyTemplate(resolution)
};

// An untrained but exactly mirror-symmetric model on the toy template (model.md "Symmetry"):
// - W: the average of the face's vertex skin weights (at most 4 parts), tied by
//   w_{σf,σb} = w_{f,b}.
// - face_joints: the (up to) 2 joints of the face's part (its own parent joint and its children's)
//   nearest to the face centroid; the mirror face uses the mirrored joints in the same slots.
// - Q⁰ = I, Q^{j,i}_f = G_{c,i} · exp(−d²/2(0.12 m)²) with a random matrix G per joint c and
//   feature i, d the distance from the face centroid to the joint, tied by
//   Q^{j,i}_{σf} = s_i A Q^{j,i}_f A (s_i the sign of feature i under the mirror).
// - S⁰ = I; shape components, orthonormalised in this order: uniform scale, girth, limb length,
//   torso length, then seeded random smooth symmetric fields (sums of Gaussian bumps of 3x3
//   matrices with their mirrors). Variances (0.04 · sqrt(3|F|))² / (1 + s)², so the first
//   component's standard deviation is a 4% scale change. Antisymmetric components are random
//   bump fields minus their mirrors, with variances (0.01 · sqrt(3|F|))² / (1 + a)².
// - kVertex: zero mean offset, vertex components (uniform scale about the root centroid, then
//   random smooth symmetric displacement fields), random smooth pose correctives tied by the
//   mirror relation.
// - joint_regressor: for each joint the vertices on the border of its contact rectangle (the
//   pelvis: a ring around its middle) with equal weights, so regressing the template gives its
//   joints.
// Orthonormalisation costs O(K² |F|): keep K below ~50 in tests.
ModelData MakeToyModelData(const ToyModelOptions& options);
// The default options with the given component count and seed.
ModelData MakeToyModelData(int num_shape_components, uint32_t seed);

// A random pose: every rotation uniform in direction with angle uniform in [0, max_angle_rad]
// (the root's too), translation uniform in [-max_translation_m, max_translation_m]³.
Pose RandomPose(int num_parts, double max_angle_rad, double max_translation_m, uint32_t seed);

// Random shape coefficients β_s ~ N(0, variance_s) for the first `num_components` components
// (clamped to the model's count), asym coefficients likewise for `num_asym_components`.
ShapeParams RandomShape(const ModelData& data, int num_components, int num_asym_components,
                        uint32_t seed);

// `num_points` points uniformly distributed by area on the mesh, each moved along a random
// direction by N(0, noise_sigma_m) per axis.
Vertices SampleSurface(const Vertices& mesh, const Faces& faces, int num_points,
                       double noise_sigma_m, uint32_t seed);

// OK when the mesh is closed and 2-manifold with consistent orientation (every edge in exactly
// two faces, once in each direction; every vertex's faces form one fan) and in one piece;
// otherwise FailedPrecondition saying what is wrong.
absl::Status CheckClosedManifold(const Faces& faces, int num_vertices);

}  // namespace symscape::testutil

#endif  // SYMSCAPE_TESTUTIL_TOY_BODY_H_
