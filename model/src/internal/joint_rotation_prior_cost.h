// Weak prior on the relative rotation of a joint (paper Section 5 leaves θ unregularised; a small
// pull keeps parts that a partial scan does not see from wandering).
#ifndef SYMSCAPE_INTERNAL_JOINT_ROTATION_PRIOR_COST_H_
#define SYMSCAPE_INTERNAL_JOINT_ROTATION_PRIOR_COST_H_

#include <Eigen/Core>
#include <ceres/autodiff_cost_function.h>
#include <ceres/rotation.h>

namespace symscape::internal {

// With world rotations R_a (parent) and R_b (child) the relative rotation is R_aᵀ R_b; the
// residual is w (R_aᵀ R_b − R_ref) as 9 numbers, zero when the joint is at its reference
// rotation R_ref (the rest pose: identity). ‖·‖² = 4 w² (1 − cos φ) for a deviation by φ.
class JointRotationPriorCost {
 public:
  static constexpr int kNumResiduals = 9;

  JointRotationPriorCost(const Eigen::Matrix3d& reference, double weight)
      : reference_(reference), weight_(weight) {}

  template <typename T>
  bool operator()(const T* const parent_rotation, const T* const child_rotation,
                  T* residual) const {
    T Ra[9], Rb[9];  // column-major
    ceres::AngleAxisToRotationMatrix(parent_rotation, Ra);
    ceres::AngleAxisToRotationMatrix(child_rotation, Rb);
    for (int i = 0; i < 3; ++i) {
      for (int j = 0; j < 3; ++j) {
        // (R_aᵀ R_b)_ij = Σ_k Ra(k,i) Rb(k,j); column-major: M(r,c) = M[r + 3c].
        T s = T(0);
        for (int k = 0; k < 3; ++k) s += Ra[k + 3 * i] * Rb[k + 3 * j];
        residual[3 * i + j] = T(weight_) * (s - T(reference_(i, j)));
      }
    }
    return true;
  }

  // Ceres takes ownership.
  static ceres::CostFunction* Create(const Eigen::Matrix3d& reference, double weight) {
    return new ceres::AutoDiffCostFunction<JointRotationPriorCost, kNumResiduals, 3, 3>(
        new JointRotationPriorCost(reference, weight));
  }

 private:
  Eigen::Matrix3d reference_;
  double weight_;
};

}  // namespace symscape::internal

#endif  // SYMSCAPE_INTERNAL_JOINT_ROTATION_PRIOR_COST_H_
