#include "internal/fit_pose_library.h"

#include <algorithm>
#include <cmath>
#include <limits>
#include <string>

#include <Eigen/Geometry>

#include "symscape/train.h"

namespace symscape::internal {

double PoseDifference(const PartTree& tree, const Pose& a, const Pose& b) {
  const std::vector<Eigen::Matrix3d> wa = WorldRotations(tree, a), wb = WorldRotations(tree, b);
  double worst = 0;
  for (size_t p = 0; p < wa.size() && p < wb.size(); ++p) {
    worst = std::max(worst, Eigen::AngleAxisd(wa[p].transpose() * wb[p]).angle());
  }
  return worst;
}

PoseLibrary BuildPoseLibrary(const BodyTemplate& body, const DatasetPoses& poses) {
  const PartTree& tree = body.parts;
  const int nb = tree.size();
  int subject = std::numeric_limits<int>::max();
  for (const PoseRecord& r : poses.train_records) subject = std::min(subject, r.subject);
  std::vector<Pose> kept;
  const Pose rest = Pose::Rest(nb);
  const auto consider = [&](const Pose& p) {
    for (const Eigen::Vector3d& w : p.rotations) {
      if (!w.allFinite()) return;
    }
    if (PoseDifference(tree, p, rest) < kLibraryMinDifferenceRad) return;
    for (const Pose& k : kept) {
      if (PoseDifference(tree, p, k) < kLibraryMinDifferenceRad) return;
    }
    kept.push_back(p);
  };
  const int n = std::min<int>(poses.train.num_meshes, static_cast<int>(poses.train_records.size()));
  for (int i = 0; i < n; ++i) {
    if (poses.train_records[i].subject != subject) continue;
    Pose p = EstimatePose(body, poses.train.Mesh(i));
    p.translation.setZero();
    consider(p);
    consider(MirrorPose(tree, p));
  }
  PoseLibrary out(static_cast<Eigen::Index>(kept.size()), 3 * nb);
  for (size_t k = 0; k < kept.size(); ++k) {
    for (int b = 0; b < nb; ++b) out.block<1, 3>(static_cast<Eigen::Index>(k), 3 * b) = kept[k].rotations[b].transpose();
  }
  return out;
}

std::optional<Pose> ArmsOutPose(const PartTree& tree, const Vertices& joints) {
  if (joints.rows() != tree.size()) return std::nullopt;
  Pose p = Pose::Rest(tree.size());
  for (const auto& [side, x] : {std::pair<const char*, double>{"L", 1.0}, {"R", -1.0}}) {
    const int upper = tree.Find(std::string("upperarm.") + side);
    const int fore = tree.Find(std::string("forearm.") + side);
    const int hand = tree.Find(std::string("hand.") + side);
    if (upper < 0 || fore < 0 || hand < 0) return std::nullopt;
    // In the rest pose every world rotation is the identity, so the upper arm's world rotation
    // is its parent-relative one and the forearm's is relative to the upper arm's.
    const Eigen::Vector3d out(x, 0, 0);
    const Eigen::Vector3d upper_dir = (joints.row(fore) - joints.row(upper)).transpose();
    const Eigen::Vector3d fore_dir = (joints.row(hand) - joints.row(fore)).transpose();
    if (upper_dir.norm() < 1e-9 || fore_dir.norm() < 1e-9) return std::nullopt;
    const Eigen::Matrix3d ru = Eigen::Quaterniond::FromTwoVectors(upper_dir, out).toRotationMatrix();
    const Eigen::Matrix3d rf = Eigen::Quaterniond::FromTwoVectors(fore_dir, out).toRotationMatrix();
    p.rotations[upper] = MatrixToAxisAngle(ru);
    p.rotations[fore] = MatrixToAxisAngle(ru.transpose() * rf);
  }
  return p;
}

std::vector<Pose> LibraryPoses(const ModelData& data) {
  const int nb = data.body.num_parts();
  std::vector<Pose> out;
  if (data.pose_library.cols() != 3 * nb) return out;
  for (Eigen::Index k = 0; k < data.pose_library.rows(); ++k) {
    if (!data.pose_library.row(k).allFinite()) continue;
    Pose p = Pose::Rest(nb);
    for (int b = 0; b < nb; ++b) p.rotations[b] = data.pose_library.block<1, 3>(k, 3 * b).transpose();
    out.push_back(std::move(p));
  }
  return out;
}

}  // namespace symscape::internal
