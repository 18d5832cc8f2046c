// Allocation-free forward kinematics shared by pose.cc and the skinning path.
#ifndef SYMSCAPE_INTERNAL_KINEMATICS_H_
#define SYMSCAPE_INTERNAL_KINEMATICS_H_

#include <Eigen/Core>

#include "symscape/body_template.h"
#include "symscape/pose.h"
#include "symscape/types.h"

namespace symscape::internal {

// A rigid transform x' = R x + t stored as [R | t].
using Affine34 = Eigen::Matrix<double, 3, 4>;

// Writes the world rotation of every part into `world` (tree.size() entries). Parts without an
// entry in pose.rotations count as identity (callers validate the pose first).
void ComputeWorldRotations(const PartTree& tree, const Pose& pose, Eigen::Matrix3d* world);

// Writes M_b = M_parent · T(j_b) · R(θ_b) · T(−j_b), then the global translation, for every part
// into `out` (tree.size() entries). Missing joints or rotations count as zero / identity.
void ComputePartTransforms(const PartTree& tree, const Vertices& joints, const Pose& pose,
                           Affine34* out);

// The 9 pose features of a relative rotation, (R − I) row-major (body_model.h).
void PoseFeatures(const Eigen::Matrix3d& R, double* features9);

}  // namespace symscape::internal

#endif  // SYMSCAPE_INTERNAL_KINEMATICS_H_
