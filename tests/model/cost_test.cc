// Every Ceres cost functor of the fit: a hand-computed residual and a gradient check.
#include <algorithm>
#include <cmath>
#include <memory>
#include <random>
#include <vector>

#include <Eigen/Geometry>
#include <ceres/ceres.h>
#include <ceres/gradient_checker.h>
#include <ceres/rotation.h>

#include "gtest/gtest.h"
#include "internal/edge_energy_cost.h"
#include "internal/joint_connection_cost.h"
#include "internal/joint_rotation_prior_cost.h"
#include "internal/normal_equations_cost.h"
#include "internal/point_to_surface_cost.h"
#include "symscape/pose.h"

namespace symscape::internal {
namespace {

// Typed null: Ceres 2.1 also has a deprecated LocalParameterization overload.
const std::vector<const ceres::Manifold*>* const kEuclidean = nullptr;

bool Probe(const ceres::CostFunction& cost, const std::vector<const double*>& parameters,
           std::string* log) {
  ceres::GradientChecker checker(&cost, kEuclidean, ceres::NumericDiffOptions());
  ceres::GradientChecker::ProbeResults results;
  const bool ok = checker.Probe(parameters.data(), 1e-6, &results);
  *log = results.error_log;
  return ok;
}

std::vector<double> Evaluate(const ceres::CostFunction& cost,
                             const std::vector<const double*>& parameters) {
  std::vector<double> r(cost.num_residuals());
  EXPECT_TRUE(cost.Evaluate(parameters.data(), r.data(), nullptr));
  return r;
}

TEST(PointToSurfaceCostTest, ResidualIsPlaneAndPointDistance) {
  // Rotating offset (0.1, 0, 0) by 90° about z gives (0, 0.1, 0); pivot (1, 2, 3); t (0, 0, 0.5).
  std::unique_ptr<ceres::CostFunction> cost(PointToSurfaceCost::Create(
      Eigen::Vector3d(0.1, 0, 0), Eigen::Vector3d(1, 0, 0), Eigen::Vector3d(1, 2, 3),
      Eigen::Vector3d(1, 2, 3), /*plane_weight=*/2.0, /*point_weight=*/0.5));
  const double omega[3] = {0, 0, M_PI / 2};
  const double t[3] = {0, 0, 0.5};
  const std::vector<double> r = Evaluate(*cost, {omega, t});
  // x − z = (0, 0.1, 0.5); the normal (1, 0, 0) rotates to (0, 1, 0).
  EXPECT_NEAR(r[0], 2.0 * 0.1, 1e-12);
  EXPECT_NEAR(r[1], 0.0, 1e-12);
  EXPECT_NEAR(r[2], 0.5 * 0.1, 1e-12);
  EXPECT_NEAR(r[3], 0.5 * 0.5, 1e-12);
}

TEST(PointToSurfaceCostTest, JacobiansMatchFiniteDifferences) {
  std::unique_ptr<ceres::CostFunction> cost(PointToSurfaceCost::Create(
      Eigen::Vector3d(0.05, -0.2, 0.1), Eigen::Vector3d(0, 0.6, 0.8), Eigen::Vector3d(0.1, 1, 0),
      Eigen::Vector3d(0.2, 0.8, 0.1), 3.0, 1.0));
  const double omega[3] = {0.3, -0.2, 0.1};
  const double t[3] = {0.01, -0.02, 0.03};
  std::string log;
  EXPECT_TRUE(Probe(*cost, {omega, t}, &log)) << log;
  const double zero[3] = {0, 0, 0};
  EXPECT_TRUE(Probe(*cost, {zero, t}, &log)) << log;  // axis-angle at the identity
}

// PointToSurfaceResidual rotating through Ceres's unit quaternion: its dual numbers are accurate
// to rounding at every angle, where AngleAxisRotatePoint (the templated residual's rotation) is
// first order below θ² = ε and loses about ε/θ in its derivatives above.
struct QuaternionPointResidual {
  Eigen::Vector3d a, na, c, z;
  double plane_weight, point_weight;
  template <typename T>
  bool operator()(const T* const rotation, const T* const translation, T* residual) const {
    T q[4];
    ceres::AngleAxisToQuaternion(rotation, q);
    const T av[3] = {T(a.x()), T(a.y()), T(a.z())};
    const T nv[3] = {T(na.x()), T(na.y()), T(na.z())};
    T x[3], n[3];
    ceres::UnitQuaternionRotatePoint(q, av, x);
    ceres::UnitQuaternionRotatePoint(q, nv, n);
    T d[3];
    for (int i = 0; i < 3; ++i) d[i] = x[i] + T(c[i]) + translation[i] - T(z[i]);
    residual[0] = T(plane_weight) * (n[0] * d[0] + n[1] * d[1] + n[2] * d[2]);
    for (int i = 0; i < 3; ++i) residual[1 + i] = T(point_weight) * d[i];
    return true;
  }
};

// Largest |a − b| over n numbers, relative to the largest |b| (or 1 when b is smaller).
double RelativeDifference(const double* a, const double* b, int n) {
  double diff = 0, scale = 1;
  for (int i = 0; i < n; ++i) {
    diff = std::max(diff, std::abs(a[i] - b[i]));
    scale = std::max(scale, std::abs(b[i]));
  }
  return diff / scale;
}

// Residuals and both Jacobians of `cost` against `reference`, the worst relative difference.
double CompareWithReference(const ceres::CostFunction& cost, const ceres::CostFunction& reference,
                            const double* omega, const double* t) {
  const double* parameters[2] = {omega, t};
  double r[4] = {}, jw[12] = {}, jt[12] = {}, r_ref[4] = {}, jw_ref[12] = {}, jt_ref[12] = {};
  double* jacobians[2] = {jw, jt};
  double* jacobians_ref[2] = {jw_ref, jt_ref};
  EXPECT_TRUE(cost.Evaluate(parameters, r, jacobians));
  EXPECT_TRUE(reference.Evaluate(parameters, r_ref, jacobians_ref));
  return std::max({RelativeDifference(r, r_ref, 4), RelativeDifference(jw, jw_ref, 12),
                   RelativeDifference(jt, jt_ref, 12)});
}

TEST(PointToSurfaceCostTest, AnalyticJacobiansMatchAutomaticDifferentiation) {
  std::mt19937 rng(17);
  std::uniform_real_distribution<double> uni(-1, 1);
  const auto random_vector = [&](double scale) -> Eigen::Vector3d {
    return Eigen::Vector3d(uni(rng), uni(rng), uni(rng)) * scale;
  };
  // Rotation angles from exactly zero through the series/closed-form switch at 0.01 to π.
  const double kAngles[] = {0.0,       1e-12, 1e-9, 1e-7, 1e-5,        1e-3, 0.0099999,
                            0.0100001, 0.3,   1.0,  2.5,  M_PI - 1e-6, M_PI};
  constexpr double kTolerance = 1e-12;
  for (int trial = 0; trial < 20; ++trial) {
    const Eigen::Vector3d a = random_vector(0.3), na = random_vector(1).normalized();
    const Eigen::Vector3d c = random_vector(1), z = c + random_vector(0.3);
    const double plane_weight = 1 + 10 * std::abs(uni(rng)), point_weight = std::abs(uni(rng));
    std::unique_ptr<ceres::CostFunction> cost(
        PointToSurfaceCost::Create(a, na, c, z, plane_weight, point_weight));
    std::unique_ptr<ceres::CostFunction> templated(
        PointToSurfaceResidual::CreateAutoDiff(a, na, c, z, plane_weight, point_weight));
    ceres::AutoDiffCostFunction<QuaternionPointResidual, 4, 3, 3> quaternion(
        new QuaternionPointResidual{a, na, c, z, plane_weight, point_weight});
    const Eigen::Vector3d t = random_vector(0.05);
    for (double angle : kAngles) {
      const Eigen::Vector3d omega = random_vector(1).normalized() * angle;
      SCOPED_TRACE(::testing::Message() << "trial " << trial << ", θ = " << angle);
      EXPECT_LT(CompareWithReference(*cost, quaternion, omega.data(), t.data()), kTolerance);
      // The templated residual's derivatives are exact at zero and good to ~ε/θ elsewhere.
      if (angle == 0 || angle >= 0.01) {
        EXPECT_LT(CompareWithReference(*cost, *templated, omega.data(), t.data()), kTolerance);
      }
    }
  }
}

TEST(PointToSurfaceCostTest, EvaluatesOnlyTheRequestedJacobians) {
  std::unique_ptr<ceres::CostFunction> cost(PointToSurfaceCost::Create(
      Eigen::Vector3d(0.05, -0.2, 0.1), Eigen::Vector3d(0, 0.6, 0.8), Eigen::Vector3d(0.1, 1, 0),
      Eigen::Vector3d(0.2, 0.8, 0.1), 3.0, 1.0));
  const double omega[3] = {0.3, -0.2, 0.1};
  const double t[3] = {0.01, -0.02, 0.03};
  const double* parameters[2] = {omega, t};
  double r_all[4], jw_all[12], jt_all[12];
  double* all[2] = {jw_all, jt_all};
  ASSERT_TRUE(cost->Evaluate(parameters, r_all, all));
  for (int which = 0; which < 2; ++which) {
    double r[4], j[12];
    std::fill(j, j + 12, -7.0);
    double* one[2] = {nullptr, nullptr};
    one[which] = j;
    ASSERT_TRUE(cost->Evaluate(parameters, r, one));
    for (int i = 0; i < 4; ++i) EXPECT_EQ(r[i], r_all[i]);
    for (int i = 0; i < 12; ++i) EXPECT_EQ(j[i], all[which][i]);
  }
  double r[4];
  ASSERT_TRUE(cost->Evaluate(parameters, r, nullptr));
  for (int i = 0; i < 4; ++i) EXPECT_EQ(r[i], r_all[i]);
}

// Terms of a part at rotation ω and translation t: near their targets (residuals far inside the
// loss scale, the series branch of PartPointsCost::Scaling), about at the scale, and far beyond it
// (outliers), with their own weights and loss scales; one has no loss.
std::vector<PartPointsCost::Term> SomePartTerms(const double* omega, const double* t) {
  std::mt19937 rng(9);
  std::uniform_real_distribution<double> u(-1, 1);
  double R[9];
  ceres::AngleAxisToRotationMatrix(omega, R);  // column-major
  const Eigen::Map<const Eigen::Matrix3d> rotation(R);
  std::vector<PartPointsCost::Term> terms;
  for (int i = 0; i < 12; ++i) {
    PartPointsCost::Term term;
    term.offset = Eigen::Vector3d(u(rng), u(rng), u(rng)) * 0.2;
    term.normal = Eigen::Vector3d(u(rng), u(rng), u(rng)).normalized();
    const double reach = i < 3 ? 1e-5 : i < 6 ? 0.002 : i < 9 ? 0.05 : 0.5;
    // The residual's d = R a + (c − z) + t is `reach` times a random vector.
    term.pivot_minus_target = -(rotation * term.offset) - Eigen::Vector3d(t[0], t[1], t[2]) +
                              Eigen::Vector3d(u(rng), u(rng), u(rng)) * reach;
    term.plane_weight = i % 2 == 0 ? 40.0 : 25.0;
    term.point_weight = 0.3 * term.plane_weight;
    term.loss_scale = i == 11 ? 0.0 : term.plane_weight * (i % 3 == 0 ? 0.05 : 0.02);
    terms.push_back(term);
  }
  return terms;
}

// The range of s/a² that `terms` cover at (omega, t): both branches of Scaling and the outliers.
void ExpectTermsSpanTheLoss(const std::vector<PartPointsCost::Term>& terms, const double* omega,
                            const double* t) {
  double smallest = std::numeric_limits<double>::infinity(), largest = 0;
  for (const PartPointsCost::Term& term : terms) {
    if (!(term.loss_scale > 0)) continue;
    const std::unique_ptr<ceres::CostFunction> one(
        PointToSurfaceCost::Create(term.offset, term.normal, Eigen::Vector3d::Zero(),
                                   -term.pivot_minus_target, term.plane_weight, term.point_weight));
    const std::vector<double> r = Evaluate(*one, {omega, t});
    const double x = Eigen::Map<const Eigen::Vector4d>(r.data()).squaredNorm() /
                     (term.loss_scale * term.loss_scale);
    smallest = std::min(smallest, x);
    largest = std::max(largest, x);
  }
  EXPECT_LT(smallest, 1e-3);
  EXPECT_GT(largest, 10.0);
}

// One PartPointsCost block has the cost and the gradient of one PointToSurfaceCost block per term,
// each under ceres::CauchyLoss of the term's scale (the pose step's terms before they were
// grouped).
TEST(PartPointsCostTest, CostAndGradientAreThoseOfOneCauchyBlockPerTerm) {
  const Eigen::Vector3d pivot(0.1, 1.0, -0.2);
  for (const Eigen::Vector3d& w : {Eigen::Vector3d(0.3, -0.2, 0.1), Eigen::Vector3d(0, 0, 0)}) {
    double omega[3] = {w.x(), w.y(), w.z()};
    double t[3] = {0.01, -0.02, 0.03};
    const std::vector<PartPointsCost::Term> terms = SomePartTerms(omega, t);
    ExpectTermsSpanTheLoss(terms, omega, t);
    ceres::Problem separate, grouped;
    for (const PartPointsCost::Term& term : terms) {
      // PointToSurfaceCost takes the pivot and the target: any pair with their difference.
      const Eigen::Vector3d target = pivot - term.pivot_minus_target;
      ceres::LossFunction* loss =
          term.loss_scale > 0 ? new ceres::CauchyLoss(term.loss_scale) : nullptr;
      separate.AddResidualBlock(PointToSurfaceCost::Create(term.offset, term.normal, pivot, target,
                                                           term.plane_weight, term.point_weight),
                                loss, omega, t);
    }
    grouped.AddResidualBlock(new PartPointsCost(terms), nullptr, omega, t);
    double cost_separate = 0, cost_grouped = 0;
    std::vector<double> g_separate, g_grouped;
    ASSERT_TRUE(separate.Evaluate(ceres::Problem::EvaluateOptions(), &cost_separate, nullptr,
                                  &g_separate, nullptr));
    ASSERT_TRUE(grouped.Evaluate(ceres::Problem::EvaluateOptions(), &cost_grouped, nullptr,
                                 &g_grouped, nullptr));
    EXPECT_GT(cost_separate, 0);
    EXPECT_NEAR(cost_grouped, cost_separate, 1e-12 * cost_separate);
    ASSERT_EQ(g_grouped.size(), 6u);
    ASSERT_EQ(g_separate.size(), 6u);
    const double g_norm = Eigen::Map<const Eigen::VectorXd>(g_separate.data(), 6).norm();
    EXPECT_GT(g_norm, 0);
    for (int k = 0; k < 6; ++k) EXPECT_NEAR(g_grouped[k], g_separate[k], 1e-10 * g_norm) << k;
  }
}

TEST(PartPointsCostTest, JacobiansMatchFiniteDifferences) {
  const double t[3] = {0.01, -0.02, 0.03};
  for (const Eigen::Vector3d& w : {Eigen::Vector3d(0.3, -0.2, 0.1), Eigen::Vector3d(0, 0, 0)}) {
    const double omega[3] = {w.x(), w.y(), w.z()};
    const PartPointsCost cost(SomePartTerms(omega, t));
    EXPECT_EQ(cost.num_residuals(), 12 * PartPointsCost::kNumResiduals);
    std::string log;
    EXPECT_TRUE(Probe(cost, {omega, t}, &log)) << log;
  }
}

// Cost ½‖r‖², gradient Jᵀr and JᵀJ of `cost` at (omega, t), over the blocks whose Jacobians are
// asked for (`want`; all when empty), from its residuals and Jacobians as Ceres would form them.
struct NormalEquations {
  double cost = 0;
  Eigen::VectorXd gradient;
  Eigen::MatrixXd JtJ;
};
NormalEquations NormalEquationsOf(const ceres::CostFunction& cost, const double* omega,
                                  const double* t, std::vector<bool> want = {true, true}) {
  using RowMajor = Eigen::Matrix<double, Eigen::Dynamic, Eigen::Dynamic, Eigen::RowMajor>;
  const int m = cost.num_residuals();
  std::vector<double> r(m), jw(3 * m), jt(3 * m);
  double* jacobians[2] = {want[0] ? jw.data() : nullptr, want[1] ? jt.data() : nullptr};
  const double* parameters[2] = {omega, t};
  EXPECT_TRUE(cost.Evaluate(parameters, r.data(), jacobians));
  const Eigen::Map<const Eigen::VectorXd> rv(r.data(), m);
  RowMajor J(m, 0);
  for (int b = 0; b < 2; ++b) {
    if (!want[b]) continue;
    J.conservativeResize(m, J.cols() + 3);
    J.rightCols(3) = Eigen::Map<const RowMajor>(jacobians[b], m, 3);
  }
  NormalEquations out;
  out.cost = 0.5 * rv.squaredNorm();
  out.gradient = J.transpose() * rv;
  out.JtJ = J.transpose() * J;
  // The cost alone, as Ceres evaluates a candidate step: the same.
  std::vector<double> r_only(m);
  EXPECT_TRUE(cost.Evaluate(parameters, r_only.data(), nullptr));
  EXPECT_NEAR(0.5 * Eigen::Map<const Eigen::VectorXd>(r_only.data(), m).squaredNorm(), out.cost,
              1e-12 * out.cost);
  return out;
}

void ExpectSameNormalEquations(const NormalEquations& a, const NormalEquations& b) {
  EXPECT_GT(a.cost, 0);
  EXPECT_NEAR(b.cost, a.cost, 1e-10 * a.cost);
  ASSERT_EQ(b.gradient.size(), a.gradient.size());
  EXPECT_GT(a.gradient.norm(), 0);
  EXPECT_LT((b.gradient - a.gradient).norm(), 1e-9 * a.gradient.norm());
  EXPECT_LT((b.JtJ - a.JtJ).norm(), 1e-9 * a.JtJ.norm());
}

// The wrapper hands Ceres 7 residuals per part with the part's cost, gradient and Gauss-Newton
// matrix, for every subset of the blocks Ceres may ask Jacobians for, and when the terms are too
// few to fix every direction (one term: JᵀJ of rank 4, factored by its eigenvectors).
TEST(NormalEquationsCostTest, KeepsTheCostGradientAndGaussNewtonMatrix) {
  for (const Eigen::Vector3d& w : {Eigen::Vector3d(0.3, -0.2, 0.1), Eigen::Vector3d(0, 0, 0)}) {
    const double omega[3] = {w.x(), w.y(), w.z()};
    const double t[3] = {0.01, -0.02, 0.03};
    std::vector<PartPointsCost::Term> all = SomePartTerms(omega, t);
    for (const std::vector<PartPointsCost::Term>& terms :
         {all, std::vector<PartPointsCost::Term>(all.begin() + 4, all.begin() + 5)}) {
      const PartPointsCost inner(terms);
      const NormalEquationsCost<PartPointsCost> wrapped(std::make_unique<PartPointsCost>(terms));
      EXPECT_EQ(wrapped.num_residuals(), 7);
      for (const std::vector<bool>& want :
           {std::vector<bool>{true, true}, {true, false}, {false, true}}) {
        ExpectSameNormalEquations(NormalEquationsOf(inner, omega, t, want),
                                  NormalEquationsOf(wrapped, omega, t, want));
      }
    }
  }
}

// So a Levenberg-Marquardt solve takes the same steps: the same iterations, to the same point.
TEST(NormalEquationsCostTest, LevenbergMarquardtTakesTheSameSteps) {
  const double omega0[3] = {0.3, -0.2, 0.1};
  const double t0[3] = {0.01, -0.02, 0.03};
  const std::vector<PartPointsCost::Term> terms = SomePartTerms(omega0, t0);
  double omega[2][3], t[2][3];
  ceres::Solver::Summary summary[2];
  for (int k = 0; k < 2; ++k) {
    // Started away from where the terms were made, so that the solve has far to go.
    for (int i = 0; i < 3; ++i) {
      omega[k][i] = omega0[i] + 0.2;
      t[k][i] = t0[i] - 0.05;
    }
    ceres::Problem problem;
    problem.AddResidualBlock(
        k == 0 ? static_cast<ceres::CostFunction*>(new PartPointsCost(terms))
               : new NormalEquationsCost<PartPointsCost>(std::make_unique<PartPointsCost>(terms)),
        nullptr, omega[k], t[k]);
    ceres::Solver::Options options;
    options.max_num_iterations = 30;
    options.linear_solver_type = ceres::DENSE_QR;
    ceres::Solve(options, &problem, &summary[k]);
  }
  EXPECT_GT(summary[0].iterations.size(), 3u);
  EXPECT_LT(summary[0].final_cost, 0.5 * summary[0].initial_cost);
  ASSERT_EQ(summary[1].iterations.size(), summary[0].iterations.size());
  for (size_t i = 0; i < summary[0].iterations.size(); ++i) {
    const double c = summary[0].iterations[i].cost;
    EXPECT_NEAR(summary[1].iterations[i].cost, c, 1e-8 * c) << i;
  }
  for (int i = 0; i < 3; ++i) {
    EXPECT_NEAR(omega[1][i], omega[0][i], 1e-8) << i;
    EXPECT_NEAR(t[1][i], t[0][i], 1e-8) << i;
  }
}

// g(s) = sqrt(ρ(s)/s) and g'(s) on both sides of the series' switch (s/a² = 1e-3) and at a zero
// residual, against closed forms in long double: g = sqrt(L), g' = L'/(2 a² g) with L = log1p(x)/x
// and L' = (x/(1 + x) − log1p(x))/x², the latter by its alternating series Σ_k (−1)^k k
// x^(k−1)/(k+1) where the closed form cancels.
TEST(PartPointsCostTest, LossScalingMatchesItsClosedFormAndDerivative) {
  const double b = 0.04;
  for (double x : {0.0, 1e-6, 5e-4, 0.999e-3, 1.001e-3, 0.02, 1.0, 30.0}) {
    double g, dg;
    PartPointsCost::Scaling(x * b, b, &g, &dg);
    const long double lx = x;
    long double L = 1, dL = -0.5L;
    if (x > 0) L = std::log1p(lx) / lx;
    if (x >= 0.01) {
      dL = (lx / (1 + lx) - std::log1p(lx)) / (lx * lx);
    } else {
      dL = 0;
      long double power = 1;  // x^(k-1)
      for (int k = 1; k < 30; ++k) {
        dL += (k % 2 == 0 ? 1 : -1) * k * power / (k + 1);
        power *= lx;
      }
    }
    const long double g_ref = std::sqrt(L);
    const long double dg_ref = dL / (2 * b * g_ref);
    EXPECT_NEAR(g, static_cast<double>(g_ref), 1e-15) << x;
    EXPECT_NEAR(dg, static_cast<double>(dg_ref), 1e-11 * std::abs(static_cast<double>(dg_ref)))
        << x;
  }
}

TEST(JointConnectionCostTest, ZeroWhenPartsMoveTogether) {
  // The parent rotates by R about its pivot; the child's translation is where the joint went.
  const Eigen::Vector3d pivot(0, 1, 0), joint(0.3, 1.2, 0);
  const Eigen::Vector3d omega(0.2, 0.4, -0.1);
  const Eigen::Vector3d t_parent(0.01, 0.02, 0.03);
  const Eigen::Vector3d moved = AxisAngleToMatrix(omega) * (joint - pivot) + pivot + t_parent;
  const Eigen::Vector3d t_child = moved - joint;
  std::unique_ptr<ceres::CostFunction> cost(
      JointConnectionCost::Create(joint - pivot, pivot, joint, 10.0));
  const std::vector<double> r = Evaluate(*cost, {omega.data(), t_parent.data(), t_child.data()});
  for (double v : r) EXPECT_NEAR(v, 0.0, 1e-12);
  const Eigen::Vector3d off = t_child + Eigen::Vector3d(0.001, 0, 0);
  const std::vector<double> r2 = Evaluate(*cost, {omega.data(), t_parent.data(), off.data()});
  EXPECT_NEAR(r2[0], -0.01, 1e-12);
}

TEST(JointConnectionCostTest, JacobiansMatchFiniteDifferences) {
  std::unique_ptr<ceres::CostFunction> cost(
      JointConnectionCost::Create(Eigen::Vector3d(0.1, 0.2, -0.1), Eigen::Vector3d(0, 1, 0),
                                  Eigen::Vector3d(0.1, 1.2, -0.1), 5.0));
  const double omega[3] = {-0.4, 0.1, 0.25};
  const double ta[3] = {0.1, 0, 0};
  const double tb[3] = {0, 0.2, -0.1};
  std::string log;
  EXPECT_TRUE(Probe(*cost, {omega, ta, tb}, &log)) << log;
}

TEST(JointRotationPriorCostTest, ZeroAtTheReferenceAndKnownAwayFromIt) {
  const Eigen::Vector3d wa(0.3, -0.2, 0.5);
  std::unique_ptr<ceres::CostFunction> cost(
      JointRotationPriorCost::Create(Eigen::Matrix3d::Identity(), 2.0));
  for (double v : Evaluate(*cost, {wa.data(), wa.data()})) EXPECT_NEAR(v, 0.0, 1e-12);
  // Child rotated by φ about the parent's x axis: ‖r‖² = 4 w² · 2 (1 − cos φ).
  const double phi = 0.3;
  const Eigen::Vector3d wb =
      MatrixToAxisAngle(AxisAngleToMatrix(wa) * AxisAngleToMatrix(Eigen::Vector3d(phi, 0, 0)));
  const std::vector<double> r = Evaluate(*cost, {wa.data(), wb.data()});
  double sq = 0;
  for (double v : r) sq += v * v;
  EXPECT_NEAR(sq, 4.0 * 2.0 * (1 - std::cos(phi)) * 2.0, 1e-9);
}

TEST(JointRotationPriorCostTest, JacobiansMatchFiniteDifferences) {
  std::unique_ptr<ceres::CostFunction> cost(
      JointRotationPriorCost::Create(AxisAngleToMatrix(Eigen::Vector3d(0.1, 0.2, 0.3)), 1.5));
  const double wa[3] = {0.2, -0.5, 0.1};
  const double wb[3] = {-0.3, 0.2, 0.4};
  std::string log;
  EXPECT_TRUE(Probe(*cost, {wa, wb}, &log)) << log;
}

// Random blended edges over 3 parts.
struct EdgeProblem {
  std::vector<std::vector<int>> parts;
  std::vector<std::vector<double>> weights;
  std::vector<Eigen::Vector3d> u, d;
  std::vector<double> c;
};

EdgeProblem MakeEdgeProblem(int num_parts, int num_edges, uint32_t seed) {
  std::mt19937 rng(seed);
  std::uniform_real_distribution<double> uni(-1, 1);
  EdgeProblem p;
  for (int e = 0; e < num_edges; ++e) {
    const int n = 1 + e % 2;
    std::vector<int> parts;
    std::vector<double> w;
    for (int i = 0; i < n; ++i) parts.push_back((e + i) % num_parts);
    if (n == 1) {
      w = {1.0};
    } else {
      const double a = 0.5 + 0.4 * uni(rng);
      w = {a, 1 - a};
    }
    p.parts.push_back(parts);
    p.weights.push_back(w);
    p.u.emplace_back(uni(rng), uni(rng), uni(rng));
    p.d.emplace_back(uni(rng), uni(rng), uni(rng));
    p.c.push_back(0.5 + 0.5 * (uni(rng) + 1));
  }
  return p;
}

double DirectEnergy(const EdgeProblem& p, const std::vector<Eigen::Vector3d>& omega) {
  double e = 0;
  for (size_t k = 0; k < p.u.size(); ++k) {
    Eigen::Vector3d x = Eigen::Vector3d::Zero();
    for (size_t i = 0; i < p.parts[k].size(); ++i) {
      x += p.weights[k][i] * AxisAngleToMatrix(omega[p.parts[k][i]]) * p.u[k];
    }
    e += p.c[k] * (x - p.d[k]).squaredNorm();
  }
  return e;
}

TEST(EdgeEnergyCostTest, EqualsTheSumOverEdges) {
  constexpr int kParts = 3;
  const EdgeProblem p = MakeEdgeProblem(kParts, 40, 3);
  EdgeEnergyCost::Accumulator acc(kParts);
  for (size_t k = 0; k < p.u.size(); ++k) {
    acc.Add(p.parts[k].data(), p.weights[k].data(), static_cast<int>(p.parts[k].size()), p.u[k],
            p.d[k], p.c[k]);
  }
  double constant = 0;
  std::unique_ptr<ceres::CostFunction> cost(EdgeEnergyCost::Create(acc, &constant));
  ASSERT_EQ(cost->num_residuals(), 3 * 3 * kParts);  // H has full rank here
  for (uint32_t trial = 0; trial < 3; ++trial) {
    std::mt19937 rng(trial);
    std::uniform_real_distribution<double> uni(-1.5, 1.5);
    std::vector<Eigen::Vector3d> omega(kParts);
    for (auto& w : omega) w = Eigen::Vector3d(uni(rng), uni(rng), uni(rng));
    const std::vector<const double*> params = {omega[0].data(), omega[1].data(), omega[2].data()};
    double sq = 0;
    for (double v : Evaluate(*cost, params)) sq += v * v;
    EXPECT_NEAR(sq + constant, DirectEnergy(p, omega), 1e-9 * DirectEnergy(p, omega));
  }
}

TEST(EdgeEnergyCostTest, JacobiansMatchFiniteDifferences) {
  constexpr int kParts = 3;
  const EdgeProblem p = MakeEdgeProblem(kParts, 12, 5);
  EdgeEnergyCost::Accumulator acc(kParts);
  for (size_t k = 0; k < p.u.size(); ++k) {
    acc.Add(p.parts[k].data(), p.weights[k].data(), static_cast<int>(p.parts[k].size()), p.u[k],
            p.d[k], p.c[k]);
  }
  std::unique_ptr<ceres::CostFunction> cost(EdgeEnergyCost::Create(acc, nullptr));
  const double w0[3] = {0.1, 0.2, -0.3}, w1[3] = {0, 0, 0}, w2[3] = {-0.7, 0.4, 0.2};
  std::string log;
  EXPECT_TRUE(Probe(*cost, {w0, w1, w2}, &log)) << log;
}

TEST(EdgeEnergyCostTest, MinimisedByTheRotationsThatMadeTheEdges) {
  constexpr int kParts = 2;
  EdgeProblem p = MakeEdgeProblem(kParts, 30, 9);
  const std::vector<Eigen::Vector3d> truth = {Eigen::Vector3d(0.3, -0.1, 0.2),
                                              Eigen::Vector3d(-0.2, 0.5, 0.1)};
  for (size_t k = 0; k < p.u.size(); ++k) {
    p.d[k].setZero();
    for (size_t i = 0; i < p.parts[k].size(); ++i) {
      p.d[k] += p.weights[k][i] * AxisAngleToMatrix(truth[p.parts[k][i]]) * p.u[k];
    }
  }
  EdgeEnergyCost::Accumulator acc(kParts);
  for (size_t k = 0; k < p.u.size(); ++k) {
    acc.Add(p.parts[k].data(), p.weights[k].data(), static_cast<int>(p.parts[k].size()), p.u[k],
            p.d[k], p.c[k]);
  }
  std::vector<Eigen::Vector3d> omega(kParts, Eigen::Vector3d::Zero());
  ceres::Problem problem;
  problem.AddResidualBlock(EdgeEnergyCost::Create(acc, nullptr), nullptr,
                           std::vector<double*>{omega[0].data(), omega[1].data()});
  ceres::Solver::Options options;
  options.linear_solver_type = ceres::DENSE_QR;
  ceres::Solver::Summary summary;
  ceres::Solve(options, &problem, &summary);
  for (int b = 0; b < kParts; ++b) EXPECT_LT((omega[b] - truth[b]).norm(), 1e-6) << b;
}

}  // namespace
}  // namespace symscape::internal
