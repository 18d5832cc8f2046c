// Pose parameters, forward kinematics and pose mirroring (model.md "The deformation", "Symmetry").
#include "symscape/pose.h"

#include <algorithm>
#include <cmath>
#include <string>
#include <vector>

#include "absl/strings/str_cat.h"
#include "internal/kinematics.h"

namespace symscape {
namespace {

// Below this angle (radians) the Rodrigues coefficients use their Taylor series; the error of
// the truncated series is below 1e-25 there.
constexpr double kSmallAngle = 1e-6;

const char* const kAxisNames[3] = {"x", "y", "z"};

}  // namespace

Pose Pose::Rest(int num_parts) {
  Pose pose;
  pose.rotations.assign(static_cast<size_t>(std::max(0, num_parts)), Eigen::Vector3d::Zero());
  return pose;
}

Eigen::VectorXd Pose::ToVector() const {
  const int n = static_cast<int>(rotations.size());
  Eigen::VectorXd v(3 * n + 3);
  for (int b = 0; b < n; ++b) v.segment<3>(3 * b) = rotations[b];
  v.segment<3>(3 * n) = translation;
  return v;
}

absl::StatusOr<Pose> Pose::FromVector(const Eigen::VectorXd& v, int num_parts) {
  if (num_parts < 1) {
    return absl::InvalidArgumentError(
        absl::StrCat("pose: num_parts must be >= 1, got ", num_parts));
  }
  const int64_t expected = 3 * static_cast<int64_t>(num_parts) + 3;
  if (v.size() != expected) {
    return absl::InvalidArgumentError(absl::StrCat(
        "pose: expected 3 * ", num_parts, " + 3 = ", expected, " numbers, got ", v.size()));
  }
  for (int64_t i = 0; i < v.size(); ++i) {
    if (!std::isfinite(v[i])) {
      const int64_t part = i / 3;
      if (part < num_parts) {
        return absl::InvalidArgumentError(absl::StrCat("pose[", i, "] (rotation of part ", part,
                                                       ", ", kAxisNames[i % 3], ") is not finite"));
      }
      return absl::InvalidArgumentError(
          absl::StrCat("pose[", i, "] (translation ", kAxisNames[i % 3], ") is not finite"));
    }
  }
  Pose pose = Rest(num_parts);
  for (int b = 0; b < num_parts; ++b) pose.rotations[b] = v.segment<3>(3 * b);
  pose.translation = v.segment<3>(3 * num_parts);
  return pose;
}

Eigen::Matrix3d AxisAngleToMatrix(const Eigen::Vector3d& w) {
  // Rodrigues: R = cos θ I + a [ω]x + b ω ωᵀ with a = sin θ / θ, b = (1 − cos θ) / θ².
  // b is evaluated as 2 (sin(θ/2) / θ)² to avoid the cancellation in 1 − cos θ. Every entry is
  // written out so that mirrored inputs (ω_x, −ω_y, −ω_z) give exactly sign-flipped outputs.
  const double x = w.x(), y = w.y(), z = w.z();
  const double theta2 = x * x + y * y + z * z;
  const double theta = std::sqrt(theta2);
  double a, b, c;
  if (theta < kSmallAngle) {
    a = 1.0 - theta2 / 6.0;
    b = 0.5 - theta2 / 24.0;
    c = 1.0 - 0.5 * theta2;
  } else {
    a = std::sin(theta) / theta;
    const double h = std::sin(0.5 * theta) / theta;
    b = 2.0 * h * h;
    c = std::cos(theta);
  }
  Eigen::Matrix3d R;
  R(0, 0) = c + b * x * x;
  R(0, 1) = b * x * y - a * z;
  R(0, 2) = b * x * z + a * y;
  R(1, 0) = b * x * y + a * z;
  R(1, 1) = c + b * y * y;
  R(1, 2) = b * y * z - a * x;
  R(2, 0) = b * x * z - a * y;
  R(2, 1) = b * y * z + a * x;
  R(2, 2) = c + b * z * z;
  return R;
}

Eigen::Vector3d MatrixToAxisAngle(const Eigen::Matrix3d& R) {
  // v = sin θ · n from the antisymmetric part, cos θ from the trace; θ = atan2 is accurate on the
  // whole range. Near π the direction from v is ill-conditioned, so for θ > π/2 the axis comes
  // from the symmetric part (R + Rᵀ)/2 − cos θ I = (1 − cos θ) n nᵀ instead.
  const Eigen::Vector3d v(0.5 * (R(2, 1) - R(1, 2)), 0.5 * (R(0, 2) - R(2, 0)),
                          0.5 * (R(1, 0) - R(0, 1)));
  const double s = v.norm();
  const double c = std::clamp(0.5 * (R.trace() - 1.0), -1.0, 1.0);
  const double theta = std::atan2(s, c);
  if (c > 0.0) {
    // θ < π/2: θ / sin θ is smooth; use its series near zero.
    const double scale = theta < 1e-4 ? 1.0 + theta * theta / 6.0 : theta / s;
    return scale * v;
  }
  const Eigen::Matrix3d B = 0.5 * (R + R.transpose()) - c * Eigen::Matrix3d::Identity();
  int i = 0;
  B.diagonal().maxCoeff(&i);
  const double one_minus_c = 1.0 - c;  // in [1, 2]
  const double ni = std::sqrt(std::max(B(i, i), 0.0) / one_minus_c);
  if (ni <= 0.0) return Eigen::Vector3d::Zero();  // not a rotation; no meaningful axis
  Eigen::Vector3d n = B.col(i) / (one_minus_c * ni);
  n.normalize();
  if (n.dot(v) < 0.0) n = -n;  // sin θ ≥ 0 picks the sign (either sign is exact at θ = π)
  return theta * n;
}

namespace internal {

void ComputeWorldRotations(const PartTree& tree, const Pose& pose, Eigen::Matrix3d* world) {
  const int n = tree.size();
  for (int b = 0; b < n; ++b) {
    const Eigen::Matrix3d local = b < static_cast<int>(pose.rotations.size())
                                      ? AxisAngleToMatrix(pose.rotations[b])
                                      : Eigen::Matrix3d::Identity();
    const int p = tree.parent[b];
    // World-aligned relative rotations (pose.h): R_world(b) = R_world(parent(b)) · R(θ_b).
    world[b] = (p >= 0 && p < b) ? Eigen::Matrix3d(world[p] * local) : local;
  }
}

void ComputePartTransforms(const PartTree& tree, const Vertices& joints, const Pose& pose,
                           Affine34* out) {
  const int n = tree.size();
  for (int b = 0; b < n; ++b) {
    const Eigen::Matrix3d local = b < static_cast<int>(pose.rotations.size())
                                      ? AxisAngleToMatrix(pose.rotations[b])
                                      : Eigen::Matrix3d::Identity();
    const Eigen::Vector3d j =
        b < joints.rows() ? Eigen::Vector3d(joints.row(b).transpose()) : Eigen::Vector3d::Zero();
    // T(j) R T(−j): x ↦ R x + (j − R j).
    const Eigen::Vector3d t_local = j - local * j;
    const int p = tree.parent[b];
    if (p >= 0 && p < b) {
      const auto Rp = out[p].leftCols<3>();
      out[b].leftCols<3>() = Rp * local;
      out[b].col(3) = Rp * t_local + out[p].col(3);
    } else {
      out[b].leftCols<3>() = local;
      out[b].col(3) = t_local;
    }
  }
  // The global translation applies after the whole chain.
  for (int b = 0; b < n; ++b) out[b].col(3) += pose.translation;
}

void PoseFeatures(const Eigen::Matrix3d& R, double* features9) {
  for (int r = 0; r < 3; ++r) {
    for (int c = 0; c < 3; ++c) features9[3 * r + c] = R(r, c) - (r == c ? 1.0 : 0.0);
  }
}

}  // namespace internal

std::vector<Eigen::Matrix3d> WorldRotations(const PartTree& tree, const Pose& pose) {
  std::vector<Eigen::Matrix3d> world(static_cast<size_t>(tree.size()));
  if (!world.empty()) internal::ComputeWorldRotations(tree, pose, world.data());
  return world;
}

std::vector<Eigen::Isometry3d> PartTransforms(const PartTree& tree, const Vertices& joints,
                                              const Pose& pose) {
  const int n = tree.size();
  std::vector<internal::Affine34> m(static_cast<size_t>(n));
  if (n > 0) internal::ComputePartTransforms(tree, joints, pose, m.data());
  std::vector<Eigen::Isometry3d> out(static_cast<size_t>(n));
  for (int b = 0; b < n; ++b) {
    out[b].setIdentity();
    out[b].linear() = m[b].leftCols<3>();
    out[b].translation() = m[b].col(3);
  }
  return out;
}

Pose MirrorPose(const PartTree& tree, const Pose& pose) {
  // θ_sym (model.md "Symmetry"): part σb gets A R_b A, i.e. axis-angle (ω_x, −ω_y, −ω_z).
  Pose out = pose;
  const int n = static_cast<int>(pose.rotations.size());
  for (int b = 0; b < n; ++b) {
    const int m = b < static_cast<int>(tree.mirror.size()) ? tree.mirror[b] : b;
    if (m < 0 || m >= n) continue;  // invalid tree: leave the part as it is
    const Eigen::Vector3d& w = pose.rotations[b];
    out.rotations[m] = Eigen::Vector3d(w.x(), -w.y(), -w.z());
  }
  out.translation.x() = -pose.translation.x();
  return out;
}

}  // namespace symscape
