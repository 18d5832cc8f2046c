#include "internal/fit_pose_library.h"

#include <algorithm>
#include <cmath>
#include <limits>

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
