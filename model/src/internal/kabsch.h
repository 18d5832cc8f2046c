// The best rigid rotation between two point sets (Kabsch), shared by training's per-part
// Procrustes poses and eval's rigidly aligned part errors, so that both measure a part's
// rotation the same way.
#ifndef SYMSCAPE_INTERNAL_KABSCH_H_
#define SYMSCAPE_INTERNAL_KABSCH_H_

#include <vector>

#include <Eigen/Core>
#include <Eigen/SVD>

namespace symscape::internal {

struct RigidAlignment {
  Eigen::Matrix3d rotation = Eigen::Matrix3d::Identity();
  Eigen::Vector3d source_centroid = Eigen::Vector3d::Zero();
  Eigen::Vector3d target_centroid = Eigen::Vector3d::Zero();
};

// The rotation R minimising Σ_i ‖R (x_i − x̄) − (y_i − ȳ)‖² over the rows `idx` of `x` and `y`
// (anything indexable as (row, column), e.g. Vertices or a MeshView), with the two centroids.
// A reflection is never returned: when the best orthogonal map would be one, the smallest
// singular direction is flipped. `idx` must not be empty.
template <typename Source, typename Target>
RigidAlignment Kabsch(const Source& x, const Target& y, const std::vector<int>& idx) {
  RigidAlignment a;
  for (int i : idx) {
    a.source_centroid += Eigen::Vector3d(x(i, 0), x(i, 1), x(i, 2));
    a.target_centroid += Eigen::Vector3d(y(i, 0), y(i, 1), y(i, 2));
  }
  a.source_centroid /= static_cast<double>(idx.size());
  a.target_centroid /= static_cast<double>(idx.size());
  Eigen::Matrix3d H = Eigen::Matrix3d::Zero();
  for (int i : idx)
    H += (Eigen::Vector3d(y(i, 0), y(i, 1), y(i, 2)) - a.target_centroid) *
         (Eigen::Vector3d(x(i, 0), x(i, 1), x(i, 2)) - a.source_centroid).transpose();
  Eigen::JacobiSVD<Eigen::Matrix3d> svd(H, Eigen::ComputeFullU | Eigen::ComputeFullV);
  Eigen::Matrix3d D = Eigen::Matrix3d::Identity();
  if ((svd.matrixU() * svd.matrixV().transpose()).determinant() < 0) D(2, 2) = -1;
  // Evaluated as a new matrix (not assigned into a.rotation), as it always was: Eigen orders the
  // product's sums differently for the two, and a changed last bit moves every trained model.
  const Eigen::Matrix3d rotation = svd.matrixU() * D * svd.matrixV().transpose();
  a.rotation = rotation;
  return a;
}

}  // namespace symscape::internal

#endif  // SYMSCAPE_INTERNAL_KABSCH_H_
