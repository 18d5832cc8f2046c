// A cost function that hands Ceres the normal equations of another instead of its residuals.
#ifndef SYMSCAPE_INTERNAL_NORMAL_EQUATIONS_COST_H_
#define SYMSCAPE_INTERNAL_NORMAL_EQUATIONS_COST_H_

#include <algorithm>
#include <cmath>
#include <memory>
#include <vector>

#include <Eigen/Cholesky>
#include <Eigen/Core>
#include <Eigen/Eigenvalues>
#include <ceres/cost_function.h>

namespace symscape::internal {

// Wraps a cost function of m residuals over n parameters (all blocks together) as one of n + 1
// residuals with the same cost ½‖r‖², gradient Jᵀr and Gauss-Newton matrix JᵀJ at every point:
// with JᵀJ = L Lᵀ, the residuals are ρ = L⁻¹ Jᵀr and e = sqrt(‖r‖² − ‖ρ‖²), and their Jacobian is
// Lᵀ over e's row of zeros. A Levenberg-Marquardt step sees nothing but these (its linear system,
// the Jacobi scaling from JᵀJ's diagonal, the model's predicted decrease Jᵀr·δ + ½δᵀJᵀJδ and the
// cost), so Ceres takes the same steps, while its own work per iteration (column scaling, the
// normal matrix, the validity checks) is over n + 1 rows instead of m. The pose step's point terms
// are hundreds of residuals per part over 6 parameters.
//
// `Source` is a ceres::CostFunction that also forms the three itself (without writing its m x n
// Jacobian), as
//   bool NormalEquations(double const* const* parameters, double* squared_norm,
//                        Eigen::MatrixXd* JtJ, Eigen::VectorXd* Jtr) const;
// over all its parameters in block order, JtJ and Jtr null when only the cost is wanted.
//
// A singular JᵀJ (too few terms to fix every direction) is factored by its eigenvectors instead:
// the residuals of the directions it does not see are zero (Jᵀr has no part along them). When
// Ceres asks for no Jacobians, only the cost matters: the residuals are ‖r‖ and zeros. The blocks
// Ceres holds constant get no Jacobian; the factorisation is then over the others' part of JᵀJ.
template <typename Source>
class NormalEquationsCost : public ceres::CostFunction {
 public:
  explicit NormalEquationsCost(std::unique_ptr<Source> source) : source_(std::move(source)) {
    int n = 0;
    for (const int size : source_->parameter_block_sizes()) {
      mutable_parameter_block_sizes()->push_back(size);
      n += size;
    }
    num_parameters_ = n;
    set_num_residuals(n + 1);
  }

  const Source& source() const { return *source_; }

  bool Evaluate(double const* const* parameters, double* residuals,
                double** jacobians) const override {
    const std::vector<int32_t>& sizes = parameter_block_sizes();
    const int blocks = static_cast<int>(sizes.size());
    std::fill(residuals, residuals + num_parameters_ + 1, 0.0);
    double r2 = 0;
    bool any = false;
    for (int b = 0; jacobians != nullptr && b < blocks; ++b) any = any || jacobians[b] != nullptr;
    if (!any) {
      if (!source_->NormalEquations(parameters, &r2, nullptr, nullptr)) return false;
      residuals[num_parameters_] = std::sqrt(r2);
      return std::isfinite(residuals[num_parameters_]);
    }
    Eigen::MatrixXd full_A;
    Eigen::VectorXd full_g;
    if (!source_->NormalEquations(parameters, &r2, &full_A, &full_g)) return false;
    // The wanted blocks' rows and columns: block b's at offset[b] of the wanted ones, start[b] of
    // all.
    std::vector<int> offset(blocks, -1), start(blocks, 0);
    int k = 0;
    for (int b = 0, s = 0; b < blocks; s += sizes[b], ++b) {
      start[b] = s;
      if (jacobians[b] == nullptr) continue;
      offset[b] = k;
      k += sizes[b];
    }
    Eigen::MatrixXd A(k, k);
    Eigen::VectorXd g(k);
    for (int b = 0; b < blocks; ++b) {
      if (offset[b] < 0) continue;
      g.segment(offset[b], sizes[b]) = full_g.segment(start[b], sizes[b]);
      for (int c = 0; c < blocks; ++c) {
        if (offset[c] < 0) continue;
        A.block(offset[b], offset[c], sizes[b], sizes[c]) =
            full_A.block(start[b], start[c], sizes[b], sizes[c]);
      }
    }
    Eigen::MatrixXd Jt(k, k);  // the new Jacobian, a row per residual
    Eigen::VectorXd rho(k);
    const Eigen::LLT<Eigen::MatrixXd> llt(A);
    bool factored = false;
    if (llt.info() == Eigen::Success) {
      Jt = llt.matrixU();
      rho = llt.matrixL().solve(g);
      // An ill-conditioned factor can overshoot the projection's bound ‖ρ‖ ≤ ‖r‖.
      factored = rho.allFinite() && rho.squaredNorm() <= r2 * (1 + 1e-9) + 1e-300;
    }
    if (!factored) {
      const Eigen::SelfAdjointEigenSolver<Eigen::MatrixXd> eig(A);
      if (eig.info() != Eigen::Success) return false;
      const Eigen::VectorXd& lambda = eig.eigenvalues();
      const double floor = 1e-12 * std::max(0.0, lambda.maxCoeff());
      for (int i = 0; i < k; ++i) {
        const double l = lambda[i] > floor ? lambda[i] : 0.0;
        Jt.row(i) = std::sqrt(l) * eig.eigenvectors().col(i).transpose();
        rho[i] = l > 0 ? eig.eigenvectors().col(i).dot(g) / std::sqrt(l) : 0.0;
      }
    }
    for (int i = 0; i < k; ++i) residuals[i] = rho[i];
    residuals[num_parameters_] = std::sqrt(std::max(0.0, r2 - rho.squaredNorm()));
    for (int b = 0; b < blocks; ++b) {
      if (jacobians[b] == nullptr) continue;
      Eigen::Map<RowMajor> out(jacobians[b], num_parameters_ + 1, sizes[b]);
      out.setZero();
      out.topRows(k) = Jt.middleCols(offset[b], sizes[b]);
    }
    return std::isfinite(residuals[num_parameters_]) && rho.allFinite();
  }

 private:
  using RowMajor = Eigen::Matrix<double, Eigen::Dynamic, Eigen::Dynamic, Eigen::RowMajor>;
  std::unique_ptr<Source> source_;
  int num_parameters_ = 0;
};

}  // namespace symscape::internal

#endif  // SYMSCAPE_INTERNAL_NORMAL_EQUATIONS_COST_H_
