// The stitching energy of the pose step (paper Eq. 11, E_cost with β and V fixed):
//   E(ω) = Σ_f Σ_k c ‖ Σ_b w_fb R(ω_b) u_fk − d_fk ‖²,   u_fk = S_f Q_f ē_fk,  d_fk = v_k − v_1,
// over the world rotations ω_b of all parts. It is quadratic in the rotation matrices, so it is
// summed once into 3x3 blocks A_bc = Σ c w_fb w_fc u uᵀ and B_b = Σ c w_fb d uᵀ:
//   E = Σ_bc tr(R_bᵀ R_c A_bc) − 2 Σ_b tr(R_bᵀ B_b) + Σ c ‖d‖²
// and written as residuals Σ_i ‖Lᵀ x_i − h_i‖² + const, where x_i stacks row i of every R_b,
// H = [A_bc] = L Lᵀ and L h_i = g_i (row i of every B_b). One residual block of 3·rank(H)
// residuals then replaces two per face, and costs nothing per face when Ceres evaluates it.
#ifndef SYMSCAPE_INTERNAL_EDGE_ENERGY_COST_H_
#define SYMSCAPE_INTERNAL_EDGE_ENERGY_COST_H_

#include <algorithm>
#include <cmath>
#include <utility>
#include <vector>

#include <Eigen/Core>
#include <Eigen/Eigenvalues>
#include <ceres/dynamic_autodiff_cost_function.h>
#include <ceres/rotation.h>

namespace symscape::internal {

class EdgeEnergyCost {
 public:
  static constexpr int kStride = 6;

  // Sums the per-edge terms; then Create() the cost function.
  class Accumulator {
   public:
    explicit Accumulator(int num_parts)
        : num_parts_(num_parts),
          H_(Eigen::MatrixXd::Zero(3 * num_parts, 3 * num_parts)),
          G_(Eigen::MatrixXd::Zero(3, 3 * num_parts)) {}

    // One edge: parts[0..n) with blend weights, shaped and pose-deformed template edge u, target
    // edge d, weight c >= 0.
    void Add(const int* parts, const double* weights, int n, const Eigen::Vector3d& u,
             const Eigen::Vector3d& d, double c) {
      const Eigen::Matrix3d uu = u * u.transpose();
      for (int i = 0; i < n; ++i) {
        const int b = parts[i];
        for (int j = 0; j < n; ++j) {
          H_.block<3, 3>(3 * b, 3 * parts[j]) += c * weights[i] * weights[j] * uu;
        }
        // g_i(b) = row i of B_b = c w_b d_i uᵀ.
        G_.block<3, 3>(0, 3 * b) += c * weights[i] * d * u.transpose();
      }
      constant_ += c * d.squaredNorm();
    }

    int num_parts() const { return num_parts_; }
    const Eigen::MatrixXd& H() const { return H_; }
    const Eigen::MatrixXd& G() const { return G_; }
    double constant() const { return constant_; }

   private:
    int num_parts_;
    Eigen::MatrixXd H_;  // 3B x 3B, blocks A_bc
    Eigen::MatrixXd G_;  // 3 x 3B, row i: row i of every B_b
    double constant_ = 0;
  };

  // Residual-form square root of the accumulated energy. `constant` receives what the residuals
  // omit, so that E = ‖r‖² + constant.
  EdgeEnergyCost(const Accumulator& acc, double* constant) : num_parts_(acc.num_parts()) {
    Eigen::SelfAdjointEigenSolver<Eigen::MatrixXd> eig(acc.H());
    const Eigen::VectorXd& lambda = eig.eigenvalues();
    const double cutoff = std::max(lambda.maxCoeff(), 0.0) * 1e-12;
    std::vector<int> keep;
    for (int k = 0; k < lambda.size(); ++k) {
      if (lambda[k] > cutoff && lambda[k] > 0) keep.push_back(k);
    }
    const int r = static_cast<int>(keep.size());
    Lt_.resize(r, 3 * num_parts_);
    h_.resize(3, r);
    double omitted = acc.constant();
    for (int q = 0; q < r; ++q) {
      const int k = keep[q];
      const double s = std::sqrt(lambda[k]);
      Lt_.row(q) = s * eig.eigenvectors().col(k).transpose();
      for (int i = 0; i < 3; ++i) {
        h_(i, q) = eig.eigenvectors().col(k).dot(acc.G().row(i)) / s;
        omitted -= h_(i, q) * h_(i, q);
      }
    }
    if (constant != nullptr) *constant = omitted;
  }

  int num_residuals() const { return 3 * static_cast<int>(Lt_.rows()); }

  template <typename T>
  bool operator()(T const* const* rotations, T* residual) const {
    const int n3 = 3 * num_parts_;
    std::vector<T> x(3 * n3);  // x_i stacked: x[i * n3 + 3b + j] = R_b(i, j)
    for (int b = 0; b < num_parts_; ++b) {
      T R[9];  // column-major
      ceres::AngleAxisToRotationMatrix(rotations[b], R);
      for (int i = 0; i < 3; ++i) {
        for (int j = 0; j < 3; ++j) x[i * n3 + 3 * b + j] = R[i + 3 * j];
      }
    }
    const int r = static_cast<int>(Lt_.rows());
    for (int i = 0; i < 3; ++i) {
      for (int q = 0; q < r; ++q) {
        T s = T(-h_(i, q));
        for (int c = 0; c < n3; ++c) {
          if (Lt_(q, c) != 0.0) s += Lt_(q, c) * x[i * n3 + c];
        }
        residual[i * r + q] = s;
      }
    }
    return true;
  }

  // One parameter block (world axis-angle, 3) per part, in part order. Ceres takes ownership.
  static ceres::CostFunction* Create(const Accumulator& acc, double* constant) {
    auto* functor = new EdgeEnergyCost(acc, constant);
    auto* cost = new ceres::DynamicAutoDiffCostFunction<EdgeEnergyCost, kStride>(functor);
    for (int b = 0; b < acc.num_parts(); ++b) cost->AddParameterBlock(3);
    cost->SetNumResiduals(functor->num_residuals());
    return cost;
  }

 private:
  int num_parts_;
  Eigen::MatrixXd Lt_;  // rank x 3B
  Eigen::MatrixXd h_;   // 3 x rank
};

}  // namespace symscape::internal

#endif  // SYMSCAPE_INTERNAL_EDGE_ENERGY_COST_H_
