// The free-vertex step of the fit (paper Eq. 11 with β, θ fixed): the stitching normal matrix
// plus point terms, a sparse SPD system whose pattern never changes, so its symbolic analysis is
// done once per fit and every iteration only refactors numerically.
#ifndef SYMSCAPE_INTERNAL_FIT_VERTEX_SOLVE_H_
#define SYMSCAPE_INTERNAL_FIT_VERTEX_SOLVE_H_

#include <array>
#include <memory>
#include <vector>

#include <Eigen/Core>
#include <Eigen/SparseCholesky>
#include <Eigen/SparseCore>

#include "absl/status/status.h"
#include "internal/fit_mesh.h"
#include "symscape/types.h"

namespace symscape::internal {

// A point pulling a barycentric combination of one face's vertices (face >= 0), or one vertex
// (face < 0), towards `target` with `weight`.
struct PointConstraint {
  int face = -1;
  int vertex = -1;
  Eigen::Vector3d bary = Eigen::Vector3d(1, 0, 0);
  Eigen::Vector3d target = Eigen::Vector3d::Zero();
  double weight = 0;
};

class VertexSolver {
 public:
  VertexSolver(const Faces& faces, int num_vertices);

  // V = argmin Σ_f Σ_k ‖(v_k − v_1) − e_fk‖² + Σ_c w_c ‖Σ_j b_cj v_cj − z_c‖² + μ ‖V − V₀‖²,
  // μ a tiny damping that makes the system definite when the points leave a translation free.
  // Internal on inconsistent sizes or a failed factorisation.
  absl::Status Solve(const EdgeMatrix& edges, const std::vector<PointConstraint>& constraints,
                     const Vertices& v0, double damping, Vertices* out);

 private:
  int Entry(int row, int col) const;  // index into the value array

  Faces faces_;
  int num_vertices_;
  Eigen::SparseMatrix<double> A_;  // full symmetric pattern
  Eigen::VectorXd base_values_;    // LᵀL in A_'s value layout
  std::vector<std::array<int, 9>> face_entries_;
  std::vector<int> diagonal_entries_;
  Eigen::SimplicialLLT<Eigen::SparseMatrix<double>, Eigen::Lower> llt_;
};

}  // namespace symscape::internal

#endif  // SYMSCAPE_INTERNAL_FIT_VERTEX_SOLVE_H_
