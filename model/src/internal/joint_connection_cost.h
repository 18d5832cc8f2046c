// Keeps neighbouring parts connected at their joint while the pose step moves every part by its
// own world rotation and translation.
#ifndef SYMSCAPE_INTERNAL_JOINT_CONNECTION_COST_H_
#define SYMSCAPE_INTERNAL_JOINT_CONNECTION_COST_H_

#include <Eigen/Core>
#include <ceres/autodiff_cost_function.h>
#include <ceres/rotation.h>

namespace symscape::internal {

// The joint j between parent part a and child part b, at the current position p_j. Carried by the
// parent it moves to R(ω_a) a_j + c_a + t_a (a_j its offset from the parent's pivot c_a in the
// parent's rest-aligned frame); carried by the child, whose pivot is the joint itself, to p_j +
// t_b.
//   r = w ((R(ω_a) a_j + c_a + t_a) − (p_j + t_b))
class JointConnectionCost {
 public:
  static constexpr int kNumResiduals = 3;

  JointConnectionCost(const Eigen::Vector3d& parent_offset, const Eigen::Vector3d& parent_pivot,
                      const Eigen::Vector3d& joint, double weight)
      : parent_offset_(parent_offset),
        parent_pivot_(parent_pivot),
        joint_(joint),
        weight_(weight) {}

  template <typename T>
  bool operator()(const T* const parent_rotation,     // 3, world axis-angle of part a
                  const T* const parent_translation,  // 3
                  const T* const child_translation,   // 3
                  T* residual) const {
    const T a[3] = {T(parent_offset_.x()), T(parent_offset_.y()), T(parent_offset_.z())};
    T x[3];
    ceres::AngleAxisRotatePoint(parent_rotation, a, x);
    for (int i = 0; i < 3; ++i) {
      residual[i] = T(weight_) * ((x[i] + T(parent_pivot_[i]) + parent_translation[i]) -
                                  (T(joint_[i]) + child_translation[i]));
    }
    return true;
  }

  // Ceres takes ownership.
  static ceres::CostFunction* Create(const Eigen::Vector3d& parent_offset,
                                     const Eigen::Vector3d& parent_pivot,
                                     const Eigen::Vector3d& joint, double weight) {
    return new ceres::AutoDiffCostFunction<JointConnectionCost, kNumResiduals, 3, 3, 3>(
        new JointConnectionCost(parent_offset, parent_pivot, joint, weight));
  }

 private:
  Eigen::Vector3d parent_offset_, parent_pivot_, joint_;
  double weight_;
};

}  // namespace symscape::internal

#endif  // SYMSCAPE_INTERNAL_JOINT_CONNECTION_COST_H_
