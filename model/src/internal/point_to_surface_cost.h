// Scan-to-model and model-to-scan point terms of the pose step (paper Eq. 11, data term), with the
// model surface moved rigidly by its part's world rotation and translation.
#ifndef SYMSCAPE_INTERNAL_POINT_TO_SURFACE_COST_H_
#define SYMSCAPE_INTERNAL_POINT_TO_SURFACE_COST_H_

#include <cmath>
#include <utility>
#include <vector>

#include <Eigen/Core>
#include <Eigen/Geometry>  // cross
#include <ceres/autodiff_cost_function.h>
#include <ceres/cost_function.h>
#include <ceres/rotation.h>
#include <ceres/sized_cost_function.h>

namespace symscape::internal {

// A model surface point x = R(ω) a + c + t of part b, where ω is the part's world rotation
// (axis-angle), t its translation, c the part's pivot and a the point's offset from the pivot in
// the part's rest-aligned frame (a = R_b(θ₀)ᵀ (x₀ − c) for the current pose θ₀). With its normal
// n = R(ω) n_a and a target point z the residual is
//   r = [ w_plane n·(x − z),  w_point (x − z) ]
// point-to-plane (so the surface can slide) plus a smaller point-to-point part (well posed when
// the normal is unreliable).
//
// The templated form of the residual, for automatic differentiation. The fit evaluates the same
// residual with hand-derived Jacobians (PointToSurfaceCost below, through PartPointsCost, which
// holds all of a part's terms); this one is the reference they are tested against.
class PointToSurfaceResidual {
 public:
  static constexpr int kNumResiduals = 4;

  PointToSurfaceResidual(const Eigen::Vector3d& offset, const Eigen::Vector3d& normal,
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
  static ceres::CostFunction* CreateAutoDiff(const Eigen::Vector3d& offset,
                                             const Eigen::Vector3d& normal,
                                             const Eigen::Vector3d& pivot,
                                             const Eigen::Vector3d& target, double plane_weight,
                                             double point_weight) {
    return new ceres::AutoDiffCostFunction<PointToSurfaceResidual, kNumResiduals, 3, 3>(
        new PointToSurfaceResidual(offset, normal, pivot, target, plane_weight, point_weight));
  }

 private:
  Eigen::Vector3d offset_, normal_, pivot_, target_;
  double plane_weight_, point_weight_;
};

// The residual above with analytic Jacobians: the pose step evaluates thousands of these terms
// per Ceres iteration, and dual numbers would rotate two points with 6 derivatives each and build
// the rotation twice per term. With R = R(ω), θ = |ω| and the right Jacobian of SO(3)
//   J_r(ω) = I − (1 − cos θ)/θ² [ω]× + (θ − sin θ)/θ³ [ω]×²,
// R(ω + δ) ≈ R Exp(J_r δ), so ∂(R v)/∂ω = −R [v]× J_r. Since R [v]× = [R v]× R and
// R J_r = J_rᵀ = J_l (R commutes with [ω]×), this is −[R v]× J_l with
//   J_l(ω) = I + (1 − cos θ)/θ² [ω]× + (θ − sin θ)/θ³ [ω]×²,
// which needs no product with R. With x_r = R a, n = R n_a and d = x − z:
//   ∂d/∂ω = −[x_r]× J_l,  ∂d/∂t = I,
//   ∂(n·d)/∂ω = −(dᵀ [n]× + nᵀ [x_r]×) J_l = −(n × (x_r − d))ᵀ J_l,  ∂(n·d)/∂t = nᵀ.
class PointToSurfaceCost
    : public ceres::SizedCostFunction<PointToSurfaceResidual::kNumResiduals, 3, 3> {
 public:
  static constexpr int kNumResiduals = PointToSurfaceResidual::kNumResiduals;

  // One term's constants: a, n_a, c − z (the constant part of d) and the two weights.
  struct Term {
    Eigen::Vector3d offset, normal, pivot_minus_target;
    double plane_weight = 1, point_weight = 1;
  };

  PointToSurfaceCost(const Eigen::Vector3d& offset, const Eigen::Vector3d& normal,
                     const Eigen::Vector3d& pivot, const Eigen::Vector3d& target,
                     double plane_weight, double point_weight)
      : term_{offset, normal, pivot - target, plane_weight, point_weight} {}

  bool Evaluate(double const* const* parameters, double* residuals,
                double** jacobians) const override {
    const Rotation rot(parameters[0], jacobians != nullptr && jacobians[0] != nullptr);
    Evaluate(rot, term_, parameters[1], residuals, jacobians == nullptr ? nullptr : jacobians[0],
             jacobians == nullptr ? nullptr : jacobians[1]);
    return true;
  }

  // R(ω) and J_l(ω) (the latter only when asked for), shared by every point of a part.
  struct Rotation {
    Rotation(const double* omega_in, bool with_jacobian) {
      const Eigen::Map<const Eigen::Vector3d> omega(omega_in);
      // sin θ/θ, (1 − cos θ)/θ² and (θ − sin θ)/θ³, finite at θ = 0.
      double s1, c2, s3;
      Coefficients(omega.squaredNorm(), &s1, &c2, &s3);
      const Eigen::Matrix3d W = Skew(omega);
      const Eigen::Matrix3d W2 = W * W;
      // Rodrigues: R = I + sin θ/θ [ω]× + (1 − cos θ)/θ² [ω]×².
      R = Eigen::Matrix3d::Identity() + s1 * W + c2 * W2;
      if (with_jacobian) Jl = Eigen::Matrix3d::Identity() + c2 * W + s3 * W2;
    }
    Eigen::Matrix3d R, Jl;
  };

  // One point's residual (4) and, where not null, its row-major 4 × 3 Jacobians in ω (which
  // needs rot.Jl) and t.
  static void Evaluate(const Rotation& rot, const Term& term, const double* t_in, double* residuals,
                       double* jacobian_omega, double* jacobian_t) {
    const double plane_weight = term.plane_weight, point_weight = term.point_weight;
    const Eigen::Map<const Eigen::Vector3d> t(t_in);
    const Eigen::Vector3d xr = rot.R * term.offset;
    const Eigen::Vector3d n = rot.R * term.normal;
    const Eigen::Vector3d d = xr + term.pivot_minus_target + t;
    residuals[0] = plane_weight * n.dot(d);
    for (int i = 0; i < 3; ++i) residuals[1 + i] = point_weight * d[i];
    // Ceres stores each Jacobian row-major, kNumResiduals × 3.
    using Jacobian = Eigen::Matrix<double, kNumResiduals, 3, Eigen::RowMajor>;
    if (jacobian_omega != nullptr) {
      const Eigen::Vector3d g = n.cross(xr - d);
      Eigen::Map<Jacobian> J(jacobian_omega);
      J.row(0) = -plane_weight * (rot.Jl.transpose() * g).transpose();
      // −[x_r]× J_l column by column: −x_r × (J_l e_k) = (J_l e_k) × x_r.
      for (int k = 0; k < 3; ++k) {
        J.block<3, 1>(1, k) = point_weight * rot.Jl.col(k).cross(xr);
      }
    }
    if (jacobian_t != nullptr) {
      Eigen::Map<Jacobian> J(jacobian_t);
      J.row(0) = plane_weight * n.transpose();
      J.bottomRows<3>() = point_weight * Eigen::Matrix3d::Identity();
    }
  }

  // Ceres takes ownership.
  static ceres::CostFunction* Create(const Eigen::Vector3d& offset, const Eigen::Vector3d& normal,
                                     const Eigen::Vector3d& pivot, const Eigen::Vector3d& target,
                                     double plane_weight, double point_weight) {
    return new PointToSurfaceCost(offset, normal, pivot, target, plane_weight, point_weight);
  }

  // sin θ/θ, (1 − cos θ)/θ² and (θ − sin θ)/θ³ from θ², with one sincos of θ/2 = h:
  // sin θ = 2 sin h cos h, and (1 − cos θ)/θ² = ½ (sin h/h)², which does not cancel. θ − sin θ
  // does: its rounding error of about ε θ makes (θ − sin θ)/θ³ wrong by ε/θ², but it multiplies
  // [ω]×² (of size θ²), so J_l is still good to about ε. At θ = 0 the closed forms divide by zero,
  // so below θ = 0.01 the series through θ⁴ is used: its first dropped terms are θ⁶/5040,
  // θ⁶/40320 and θ⁶/362880, at most 2e-16 there.
  static void Coefficients(double theta2, double* s1, double* c2, double* s3) {
    constexpr double kSeriesTheta2 = 1e-4;  // θ = 0.01
    if (theta2 < kSeriesTheta2) {
      *s1 = 1.0 - theta2 / 6.0 * (1.0 - theta2 / 20.0);
      *c2 = 0.5 - theta2 / 24.0 * (1.0 - theta2 / 30.0);
      *s3 = 1.0 / 6.0 - theta2 / 120.0 * (1.0 - theta2 / 42.0);
      return;
    }
    const double theta = std::sqrt(theta2);
    const double h = 0.5 * theta;
    const double sin_h = std::sin(h), cos_h = std::cos(h);
    const double sin_theta = 2.0 * sin_h * cos_h;
    const double sinc_h = sin_h / h;
    *s1 = sin_theta / theta;
    *c2 = 0.5 * sinc_h * sinc_h;
    *s3 = (theta - sin_theta) / (theta2 * theta);
  }

 private:
  static Eigen::Matrix3d Skew(const Eigen::Vector3d& v) {
    Eigen::Matrix3d m;
    m << 0, -v.z(), v.y(), v.z(), 0, -v.x(), -v.y(), v.x(), 0;
    return m;
  }

  Term term_;
};

// Every point term of one part in one residual block, each with Ceres's Cauchy loss of its own
// scale a: ρ(s) = a² log(1 + s/a²) of the term's squared residual s = ‖r‖². The cost
// ½ Σ_i ρ(s_i) is that of one PointToSurfaceCost block per point under ceres::CauchyLoss(a), and
// so is the gradient, but Ceres handles one block per part instead of thousands (its per-block
// work was most of the pose step). The residuals are r̃ = g(s) r with g(s) = sqrt(ρ(s)/s), so that
// ‖r̃‖² = ρ(s), and their Jacobian is the exact one,
//   ∂r̃/∂x = g J + 2 g'(s) r (rᵀ J),
// (Ceres's own robust blocks scale r and J by sqrt(ρ'(s)) instead, a different Gauss-Newton model
// of the same cost). With x = s/a², L(x) = log(1 + x)/x: g = sqrt(L), g' = L'(x) / (2 a² g),
// L'(x) = (x/(1 + x) − log(1 + x))/x², by its series near 0. A scale a <= 0 means no loss.
class PartPointsCost : public ceres::CostFunction {
 public:
  static constexpr int kNumResiduals = PointToSurfaceCost::kNumResiduals;
  struct Term : PointToSurfaceCost::Term {
    double loss_scale = 0;
  };

  explicit PartPointsCost(std::vector<Term> terms) : terms_(std::move(terms)) {
    set_num_residuals(kNumResiduals * static_cast<int>(terms_.size()));
    mutable_parameter_block_sizes()->push_back(3);
    mutable_parameter_block_sizes()->push_back(3);
  }

  bool Evaluate(double const* const* parameters, double* residuals,
                double** jacobians) const override {
    const bool want_omega = jacobians != nullptr && jacobians[0] != nullptr;
    const bool want_t = jacobians != nullptr && jacobians[1] != nullptr;
    const PointToSurfaceCost::Rotation rot(parameters[0], want_omega);
    for (size_t i = 0; i < terms_.size(); ++i) {
      EvaluateTerm(rot, terms_[i], parameters[1], residuals + kNumResiduals * i,
                   want_omega ? jacobians[0] + kNumResiduals * 3 * i : nullptr,
                   want_t ? jacobians[1] + kNumResiduals * 3 * i : nullptr);
    }
    return true;
  }

  // The Gauss-Newton parts of the same residuals, term by term (no m x 6 Jacobian is written):
  // ‖r‖² into *squared_norm and, unless null, JᵀJ and Jᵀr over (ω, t), for NormalEquationsCost.
  bool NormalEquations(double const* const* parameters, double* squared_norm, Eigen::MatrixXd* JtJ,
                       Eigen::VectorXd* Jtr) const {
    const bool want = JtJ != nullptr && Jtr != nullptr;
    const PointToSurfaceCost::Rotation rot(parameters[0], want);
    Eigen::Matrix<double, 6, 6> A = Eigen::Matrix<double, 6, 6>::Zero();
    Eigen::Matrix<double, 6, 1> g = Eigen::Matrix<double, 6, 1>::Zero();
    Eigen::Matrix<double, kNumResiduals, 6, Eigen::RowMajor> J;
    Eigen::Matrix<double, kNumResiduals, 3, Eigen::RowMajor> jw, jt;
    Residual r;
    double r2 = 0;
    for (const Term& term : terms_) {
      EvaluateTerm(rot, term, parameters[1], r.data(), want ? jw.data() : nullptr,
                   want ? jt.data() : nullptr);
      r2 += r.squaredNorm();
      if (!want) continue;
      J << jw, jt;
      A.noalias() += J.transpose() * J;
      g.noalias() += J.transpose() * r;
    }
    *squared_norm = r2;
    if (want) {
      *JtJ = A;
      *Jtr = g;
    }
    return std::isfinite(r2);
  }

  // g(s) and g'(s) for the squared scale b = a².
  static void Scaling(double s, double b, double* g, double* dg) {
    const double x = s / b;
    double L, dL;
    if (x < 1e-3) {
      // log(1 + x)/x = 1 − x/2 + x²/3 − x³/4 + x⁴/5 − …; the first dropped terms, x⁵/6 and
      // 6x⁵/7 in the derivative, are below 1e-15 here.
      L = 1 - x * (1.0 / 2 - x * (1.0 / 3 - x * (1.0 / 4 - x / 5)));
      dL = -1.0 / 2 + x * (2.0 / 3 - x * (3.0 / 4 - x * (4.0 / 5 - x * (5.0 / 6))));
    } else {
      const double log1px = std::log1p(x);
      L = log1px / x;
      dL = (x / (1 + x) - log1px) / (x * x);
    }
    *g = std::sqrt(L);
    *dg = dL / (2 * b * *g);
  }

 private:
  using Jacobian = Eigen::Matrix<double, kNumResiduals, 3, Eigen::RowMajor>;
  using Residual = Eigen::Matrix<double, kNumResiduals, 1>;

  // One term's scaled residual and, where not null, its Jacobians (row-major 4 x 3).
  static void EvaluateTerm(const PointToSurfaceCost::Rotation& rot, const Term& term,
                           const double* t, double* r, double* jw, double* jt) {
    PointToSurfaceCost::Evaluate(rot, term, t, r, jw, jt);
    if (!(term.loss_scale > 0)) return;
    Eigen::Map<Residual> rv(r);
    double g, dg;
    Scaling(rv.squaredNorm(), term.loss_scale * term.loss_scale, &g, &dg);
    // J ← g J + 2 g' r rᵀ J, with the residual before scaling.
    const Residual two_dg_r = 2 * dg * rv;
    for (double* j : {jw, jt}) {
      if (j == nullptr) continue;
      Eigen::Map<Jacobian> J(j);
      const Eigen::RowVector3d rJ = rv.transpose() * J;
      J = g * J + two_dg_r * rJ;
    }
    rv *= g;
  }

  std::vector<Term> terms_;
};

}  // namespace symscape::internal

#endif  // SYMSCAPE_INTERNAL_POINT_TO_SURFACE_COST_H_
