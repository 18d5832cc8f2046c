// Every Ceres cost functor of the fit: a hand-computed residual and a gradient check.
#include <ceres/ceres.h>
#include <ceres/gradient_checker.h>

#include <memory>
#include <random>
#include <vector>

#include <Eigen/Geometry>

#include "gtest/gtest.h"
#include "internal/edge_energy_cost.h"
#include "internal/joint_connection_cost.h"
#include "internal/joint_rotation_prior_cost.h"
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
  std::unique_ptr<ceres::CostFunction> cost(JointConnectionCost::Create(
      Eigen::Vector3d(0.1, 0.2, -0.1), Eigen::Vector3d(0, 1, 0), Eigen::Vector3d(0.1, 1.2, -0.1),
      5.0));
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
  std::unique_ptr<ceres::CostFunction> cost(JointRotationPriorCost::Create(
      AxisAngleToMatrix(Eigen::Vector3d(0.1, 0.2, 0.3)), 1.5));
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
