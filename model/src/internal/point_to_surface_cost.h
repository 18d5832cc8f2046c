// Scan-to-model and model-to-scan point terms of the pose step (paper Eq. 11, data term), with the
// model surface moved rigidly by its part's world rotation and translation.
#ifndef SYMSCAPE_INTERNAL_POINT_TO_SURFACE_COST_H_
#define SYMSCAPE_INTERNAL_POINT_TO_SURFACE_COST_H_

#include <ceres/autodiff_cost_function.h>
#include <ceres/rotation.h>

#include <Eigen/Core>

namespace symscape::internal {

// A model surface point x = R(ω) a + c + t of part b, where ω is the part's world rotation
// (axis-angle), t its translation, c the part's pivot and a the point's offset from the pivot in
// the part's rest-aligned frame (a = R_b(θ₀)ᵀ (x₀ − c) for the current pose θ₀). With its normal
// n = R(ω) n_a and a target point z the residual is
//   r = [ w_plane n·(x − z),  w_point (x − z) ]
// point-to-plane (so the surface can slide) plus a smaller point-to-point part (well posed when
// the normal is unreliable).
class PointToSurfaceCost {
 public:
  static constexpr int kNumResiduals = 4;

  PointToSurfaceCost(const Eigen::Vector3d& offset, const Eigen::Vector3d& normal,
                     const Eigen::Vector3d& pivot, const Eigen::Vector3d& target,
                     double plane_weight, double point_weight)
      : offset_(offset),
        normal_(normal),
        pivot_(pivot),
        target_(target),
        plane_weight_(plane_weight),
        point_weight_(point_weight) {}

  template <typename T>
  bool operator()(const T* const rotation,     // world axis-angle of the part, 3
                  const T* const translation,  // translation of the part, 3
                  T* residual) const {
    const T a[3] = {T(offset_.x()), T(offset_.y()), T(offset_.z())};
    const T na[3] = {T(normal_.x()), T(normal_.y()), T(normal_.z())};
    T x[3], n[3];
    ceres::AngleAxisRotatePoint(rotation, a, x);
    ceres::AngleAxisRotatePoint(rotation, na, n);
    T d[3];
    for (int i = 0; i < 3; ++i) d[i] = x[i] + T(pivot_[i]) + translation[i] - T(target_[i]);
    residual[0] = T(plane_weight_) * (n[0] * d[0] + n[1] * d[1] + n[2] * d[2]);
    for (int i = 0; i < 3; ++i) residual[1 + i] = T(point_weight_) * d[i];
    return true;
  }

  // Ceres takes ownership.
  static ceres::CostFunction* Create(const Eigen::Vector3d& offset, const Eigen::Vector3d& normal,
                                     const Eigen::Vector3d& pivot, const Eigen::Vector3d& target,
                                     double plane_weight, double point_weight) {
    return new ceres::AutoDiffCostFunction<PointToSurfaceCost, kNumResiduals, 3, 3>(
        new PointToSurfaceCost(offset, normal, pivot, target, plane_weight, point_weight));
  }

 private:
  Eigen::Vector3d offset_, normal_, pivot_, target_;
  double plane_weight_, point_weight_;
};

}  // namespace symscape::internal

#endif  // SYMSCAPE_INTERNAL_POINT_TO_SURFACE_COST_H_
