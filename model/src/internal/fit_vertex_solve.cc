#include "internal/fit_vertex_solve.h"

#include <algorithm>

namespace symscape::internal {

VertexSolver::VertexSolver(const Faces& faces, int num_vertices)
    : faces_(faces), num_vertices_(num_vertices) {
  std::vector<Eigen::Triplet<double>> triplets;
  triplets.reserve(faces.rows() * 9 + num_vertices);
  for (int i = 0; i < num_vertices; ++i) triplets.emplace_back(i, i, 0.0);
  for (int f = 0; f < faces.rows(); ++f) {
    for (int a = 0; a < 3; ++a) {
      for (int b = 0; b < 3; ++b) triplets.emplace_back(faces(f, a), faces(f, b), 0.0);
    }
  }
  A_.resize(num_vertices, num_vertices);
  A_.setFromTriplets(triplets.begin(), triplets.end());
  A_.makeCompressed();
  face_entries_.resize(faces.rows());
  for (int f = 0; f < faces.rows(); ++f) {
    for (int a = 0; a < 3; ++a) {
      for (int b = 0; b < 3; ++b) face_entries_[f][3 * a + b] = Entry(faces(f, a), faces(f, b));
    }
  }
  diagonal_entries_.resize(num_vertices);
  for (int i = 0; i < num_vertices; ++i) diagonal_entries_[i] = Entry(i, i);

  // LᵀL of the stitching rows e_2 = v_b − v_a and e_3 = v_c − v_a of every face (a, b, c).
  base_values_ = Eigen::VectorXd::Zero(A_.nonZeros());
  for (int f = 0; f < faces.rows(); ++f) {
    for (int k = 1; k <= 2; ++k) {
      // Local indices 0 (a) and k; the row is +1 at k, −1 at 0.
      base_values_[face_entries_[f][0]] += 1;
      base_values_[face_entries_[f][4 * k]] += 1;
      base_values_[face_entries_[f][k]] -= 1;
      base_values_[face_entries_[f][3 * k]] -= 1;
    }
  }
  llt_.analyzePattern(A_);
}

int VertexSolver::Entry(int row, int col) const {
  const int* begin = A_.innerIndexPtr() + A_.outerIndexPtr()[col];
  const int* end = A_.innerIndexPtr() + A_.outerIndexPtr()[col + 1];
  const int* it = std::lower_bound(begin, end, row);
  return static_cast<int>(it - A_.innerIndexPtr());
}

absl::Status VertexSolver::Solve(const EdgeMatrix& edges,
                                 const std::vector<PointConstraint>& constraints,
                                 const Vertices& v0, double damping, Vertices* out) {
  if (edges.rows() != faces_.rows() || v0.rows() != num_vertices_) {
    return absl::InternalError("VertexSolver: inconsistent sizes");
  }
  Eigen::Map<Eigen::VectorXd> values(A_.valuePtr(), A_.nonZeros());
  values = base_values_;
  Eigen::MatrixX3d rhs = Eigen::MatrixX3d::Zero(num_vertices_, 3);
  for (int f = 0; f < faces_.rows(); ++f) {
    const Eigen::RowVector3d e2 = edges.block<1, 3>(f, 0), e3 = edges.block<1, 3>(f, 3);
    rhs.row(faces_(f, 0)) -= e2 + e3;
    rhs.row(faces_(f, 1)) += e2;
    rhs.row(faces_(f, 2)) += e3;
  }
  for (size_t c = 0; c < constraints.size(); ++c) {
    const PointConstraint& pc = constraints[c];
    const int f = pc.face;
    if (f < 0) {
      const int i = pc.vertex;
      values[diagonal_entries_[i]] += pc.weight;
      rhs.row(i) += pc.weight * pc.target.transpose();
      continue;
    }
    for (int a = 0; a < 3; ++a) {
      rhs.row(faces_(f, a)) += pc.weight * pc.bary[a] * pc.target.transpose();
      for (int b = 0; b < 3; ++b)
        values[face_entries_[f][3 * a + b]] += pc.weight * pc.bary[a] * pc.bary[b];
    }
  }
  for (int i = 0; i < num_vertices_; ++i) {
    values[diagonal_entries_[i]] += damping;
    rhs.row(i) += damping * v0.row(i);
  }
  llt_.factorize(A_);
  if (llt_.info() != Eigen::Success) {
    return absl::InternalError("VertexSolver: the normal matrix is not positive definite");
  }
  *out = llt_.solve(rhs);
  if (!out->allFinite()) return absl::InternalError("VertexSolver: non-finite solution");
  return absl::OkStatus();
}

}  // namespace symscape::internal
