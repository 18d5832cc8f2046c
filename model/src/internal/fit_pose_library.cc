#include "internal/fit_pose_library.h"

#include <algorithm>
#include <cmath>
#include <limits>
#include <optional>
#include <string>
#include <utility>
#include <vector>

#include <Eigen/Geometry>

#include "internal/parallel.h"
#include "symscape/eval.h"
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

namespace {

// A library row: its Procrustes pose, the training mesh it came from and whether it is that
// mesh's mirror image.
struct LibraryRow {
  Pose pose;
  int mesh = 0;
  bool mirrored = false;
};

std::vector<LibraryRow> SelectLibraryRows(const BodyTemplate& body, const DatasetPoses& poses) {
  const PartTree& tree = body.parts;
  int subject = std::numeric_limits<int>::max();
  for (const PoseRecord& r : poses.train_records) subject = std::min(subject, r.subject);
  std::vector<LibraryRow> kept;
  const Pose rest = Pose::Rest(tree.size());
  const auto consider = [&](const Pose& p, int mesh, bool mirrored) {
    for (const Eigen::Vector3d& w : p.rotations) {
      if (!w.allFinite()) return;
    }
    if (PoseDifference(tree, p, rest) < kLibraryMinDifferenceRad) return;
    for (const LibraryRow& k : kept) {
      if (PoseDifference(tree, p, k.pose) < kLibraryMinDifferenceRad) return;
    }
    kept.push_back({p, mesh, mirrored});
  };
  const int n = std::min<int>(poses.train.num_meshes, static_cast<int>(poses.train_records.size()));
  for (int i = 0; i < n; ++i) {
    if (poses.train_records[i].subject != subject) continue;
    Pose p = EstimatePose(body, poses.train.Mesh(i));
    p.translation.setZero();
    consider(p, i, false);
    consider(MirrorPose(tree, p), i, true);
  }
  return kept;
}

PoseLibrary ToRows(const std::vector<Pose>& poses, int nb) {
  PoseLibrary out(static_cast<Eigen::Index>(poses.size()), 3 * nb);
  for (size_t k = 0; k < poses.size(); ++k) {
    for (int b = 0; b < nb; ++b) {
      out.block<1, 3>(static_cast<Eigen::Index>(k), 3 * b) = poses[k].rotations[b].transpose();
    }
  }
  return out;
}

}  // namespace

PoseLibrary BuildPoseLibrary(const BodyTemplate& body, const DatasetPoses& poses) {
  std::vector<Pose> rows;
  for (LibraryRow& r : SelectLibraryRows(body, poses)) rows.push_back(std::move(r.pose));
  return ToRows(rows, body.parts.size());
}

absl::StatusOr<int> AddPoseLibrary(const BodyTemplate& body, const DatasetPoses& poses, int threads,
                                   ModelData* data) {
  data->pose_library = BuildPoseLibrary(body, poses);
  data->pose_library_fitted.resize(0, 0);
  if (data->variant == Variant::kVertex || data->pose_library.rows() == 0) return 0;
  int refitted = 0;
  PoseLibrary fitted;
  absl::StatusOr<ModelData> back =
      BodyModel::WithModel(std::move(*data), [&](const BodyModel& model) {
        fitted = RefitPoseLibrary(body, poses, model, threads, &refitted);
      });
  if (!back.ok()) return back.status();
  *data = *std::move(back);
  data->pose_library_fitted = std::move(fitted);
  return refitted;
}

PoseLibrary RefitPoseLibrary(const BodyTemplate& body, const DatasetPoses& poses,
                             const BodyModel& model, int threads, int* refitted_rows) {
  const std::vector<LibraryRow> selected = SelectLibraryRows(body, poses);
  std::vector<int> meshes;
  for (const LibraryRow& r : selected) meshes.push_back(r.mesh);
  std::sort(meshes.begin(), meshes.end());
  meshes.erase(std::unique(meshes.begin(), meshes.end()), meshes.end());
  std::vector<std::optional<Pose>> refitted(meshes.size());
  const int components = std::min(kLibraryRefitComponents, model.num_shape_components());
  ParallelFor(static_cast<int>(meshes.size()), ResolveThreads(threads), [&](int j) {
    ShapeParams shape;
    Pose pose;
    const double mm = FitShapeAndPoseToMesh(model, poses.train.Mesh(meshes[j]), components, 0,
                                            kLibraryRefitIterations, &shape, &pose);
    bool finite = std::isfinite(mm);
    for (const Eigen::Vector3d& w : pose.rotations) finite = finite && w.allFinite();
    if (finite) {
      pose.translation.setZero();
      refitted[j] = std::move(pose);
    }
  });
  std::vector<Pose> rows;
  int replaced = 0;
  for (const LibraryRow& r : selected) {
    const size_t j = std::lower_bound(meshes.begin(), meshes.end(), r.mesh) - meshes.begin();
    if (!refitted[j].has_value()) {
      rows.push_back(r.pose);
    } else {
      rows.push_back(r.mirrored ? MirrorPose(body.parts, *refitted[j]) : *refitted[j]);
      ++replaced;
    }
  }
  if (refitted_rows != nullptr) *refitted_rows = replaced;
  return ToRows(rows, body.parts.size());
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
    const Eigen::Matrix3d ru =
        Eigen::Quaterniond::FromTwoVectors(upper_dir, out).toRotationMatrix();
    const Eigen::Matrix3d rf = Eigen::Quaterniond::FromTwoVectors(fore_dir, out).toRotationMatrix();
    p.rotations[upper] = MatrixToAxisAngle(ru);
    p.rotations[fore] = MatrixToAxisAngle(ru.transpose() * rf);
  }
  return p;
}

std::vector<Pose> LibraryPoses(const ModelData& data, bool fitted) {
  const int nb = data.body.num_parts();
  std::vector<Pose> out;
  if (data.pose_library.cols() != 3 * nb) return out;
  const bool use_fitted = fitted && data.pose_library_fitted.rows() == data.pose_library.rows() &&
                          data.pose_library_fitted.cols() == 3 * nb;
  for (Eigen::Index k = 0; k < data.pose_library.rows(); ++k) {
    if (!data.pose_library.row(k).allFinite()) continue;
    const bool row_fitted = use_fitted && data.pose_library_fitted.row(k).allFinite();
    const auto& rows = row_fitted ? data.pose_library_fitted : data.pose_library;
    Pose p = Pose::Rest(nb);
    for (int b = 0; b < nb; ++b) p.rotations[b] = rows.block<1, 3>(k, 3 * b).transpose();
    out.push_back(std::move(p));
  }
  return out;
}

}  // namespace symscape::internal
