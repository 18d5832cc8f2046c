// Pose parameters θ, forward kinematics over the part tree, and pose mirroring.
#ifndef SYMSCAPE_POSE_H_
#define SYMSCAPE_POSE_H_

#include <vector>

#include <Eigen/Core>
#include <Eigen/Geometry>

#include "absl/status/status.h"
#include "absl/status/statusor.h"
#include "symscape/body_template.h"

namespace symscape {

// θ: one axis-angle rotation per part, relative to its parent and expressed in world-aligned
// (rest-pose) axes, about the part's joint; plus a global translation in metres.
// The world rotation of part b is R_world(parent(b)) · R(rotations[b]).
struct Pose {
  std::vector<Eigen::Vector3d> rotations;  // |B| axis-angle vectors, radians
  Eigen::Vector3d translation = Eigen::Vector3d::Zero();

  // The rest pose (all identity) for `num_parts` parts.
  static Pose Rest(int num_parts);
  // Flat layout used on the wire and in files: 3|B| rotation numbers, then 3 translation numbers.
  Eigen::VectorXd ToVector() const;
  // InvalidArgument when the length is not 3 * num_parts + 3 or a value is not finite.
  static absl::StatusOr<Pose> FromVector(const Eigen::VectorXd& v, int num_parts);
};

// World rotation of every part (forward kinematics of rotations only).
std::vector<Eigen::Matrix3d> WorldRotations(const PartTree& tree, const Pose& pose);

// Rigid transform of every part: x' = R_b x + t_b, composing
// M_b = M_parent · T(j_b) · R(θ_b) · T(−j_b), then the global translation.
std::vector<Eigen::Isometry3d> PartTransforms(const PartTree& tree, const Vertices& joints,
                                              const Pose& pose);

// θ_sym: part σb gets A R_b A (axis-angle (ω_x, −ω_y, −ω_z)); translation x flips.
Pose MirrorPose(const PartTree& tree, const Pose& pose);

// Axis-angle <-> rotation matrix helpers (robust at zero angle).
Eigen::Matrix3d AxisAngleToMatrix(const Eigen::Vector3d& w);
Eigen::Vector3d MatrixToAxisAngle(const Eigen::Matrix3d& R);

}  // namespace symscape

#endif  // SYMSCAPE_POSE_H_
