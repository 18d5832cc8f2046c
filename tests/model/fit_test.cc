// Fitting the toy model to synthetic scans: round trips, placements, partial views, outliers,
// stopping, bad input. Plus the fit's internal pieces (closest points, KD-tree, V solve).
#include "symscape/fit.h"

#include <algorithm>
#include <atomic>
#include <cmath>
#include <cstdio>
#include <limits>
#include <memory>
#include <numeric>
#include <random>
#include <string>
#include <thread>
#include <vector>

#include <Eigen/Geometry>

#include "gtest/gtest.h"
#include "internal/correspondence.h"
#include "internal/fit_align.h"
#include "internal/fit_limb_search.h"
#include "internal/fit_mesh.h"
#include "internal/fit_model_cache.h"
#include "internal/fit_pose_library.h"
#include "internal/fit_vertex_solve.h"
#include "symscape/body_template.h"
#include "symscape/dataset.h"
#include "symscape/scan_synth.h"
#include "testutil/synthetic_scan.h"
#include "testutil/toy_body.h"

namespace symscape {
namespace {

using testutil::MeanVertexDistance;

class FitTest : public ::testing::Test {
 protected:
  static void SetUpTestSuite() {
    testutil::ToyModelOptions o;
    o.num_shape_components = 4;
    o.num_asym_components = 2;
    o.seed = 11;
    data_ = new ModelData(testutil::MakeToyModelData(o));
    absl::StatusOr<std::shared_ptr<const BodyModel>> m = BodyModel::Create(*data_);
    ASSERT_TRUE(m.ok()) << m.status();
    model_ = new std::shared_ptr<const BodyModel>(*m);
  }
  static void TearDownTestSuite() {
    delete model_;
    delete data_;
  }
  const BodyModel& model() const { return **model_; }
  int parts() const { return model().num_parts(); }

  testutil::ScanFixture Scan(uint32_t seed, double max_angle, const ScanSynthOptions& synth,
                             int asym = 0) const {
    const ShapeParams shape = testutil::RandomShape(*data_, 4, asym, seed);
    Pose pose = testutil::RandomPose(parts(), max_angle, 0.05, seed);
    absl::StatusOr<testutil::ScanFixture> s = testutil::MakeScan(model(), shape, pose, synth);
    EXPECT_TRUE(s.ok()) << s.status();
    return *s;
  }

  static ScanSynthOptions Synth(int points, uint32_t seed) {
    ScanSynthOptions o;
    o.num_points = points;
    o.noise_sigma_m = 0.001;
    o.seed = seed;
    return o;
  }

  FitOptions Options() const {
    FitOptions o;
    o.shape_components = 4;
    return o;
  }

  static ModelData* data_;
  static std::shared_ptr<const BodyModel>* model_;
};

ModelData* FitTest::data_ = nullptr;
std::shared_ptr<const BodyModel>* FitTest::model_ = nullptr;

TEST(FitMeshTest, ComponentEdgesEntryMajorMatchTheOneByOneProductToTheBit) {
  // The β step takes its first components from the entry-major copy; the fit's results stay
  // those of the one-by-one product only if every sum is formed in the same order. 70 matrices:
  // more than one block of the kernel's loop.
  constexpr int kCount = 70, kStride = 73, kFaces = 50;
  std::mt19937 rng(21);
  std::normal_distribution<double> normal;
  for (int f = 0; f < kFaces; ++f) {
    double R[9], qe[6];
    for (double& x : R) x = normal(rng);
    for (double& x : qe) x = normal(rng);
    std::vector<float> one_by_one(9 * kCount), entry_major(9 * kStride, 0.0f);
    for (int c = 0; c < kCount; ++c) {
      for (int i = 0; i < 9; ++i) {
        one_by_one[9 * c + i] = static_cast<float>(normal(rng));
        entry_major[i * kStride + c] = one_by_one[9 * c + i];
      }
    }
    std::vector<double> want(6 * kCount), got(6 * kCount, std::nan(""));
    for (int c = 0; c < kCount; ++c) {
      internal::ComponentFaceEdges(R, one_by_one.data() + 9 * c, qe, want.data() + 6 * c);
    }
    internal::ComponentFaceEdgesEntryMajor(R, entry_major.data(), kStride, kCount, qe, got.data());
    for (int k = 0; k < 6 * kCount; ++k) {
      ASSERT_EQ(got[k], want[k]) << "face " << f << " component " << k / 6 << " entry " << k % 6;
    }
  }
  // And the product itself: R S ē against a plain evaluation.
  double R[9] = {0, -1, 0, 1, 0, 0, 0, 0, 1};  // 90° about z
  const float S[9] = {2, 0, 0, 0, 3, 0, 0, 0, 4};
  const double qe[6] = {1, 0, 0, 0, 1, 1};
  double e[6];
  internal::ComponentFaceEdges(R, S, qe, e);
  const double expect[6] = {0, 2, 0, -3, 0, 4};
  for (int k = 0; k < 6; ++k) EXPECT_DOUBLE_EQ(e[k], expect[k]) << k;
}

TEST(FitMeshTest, ComponentEdgeDotsAreTheComponentEdgesTransposed) {
  // The coarse β step's gradient: dots of an edge gradient g with every component's edges,
  // accumulated into what the output held.
  constexpr int kCount = 23, kStride = 25, kFaces = 40;
  std::mt19937 rng(23);
  std::normal_distribution<double> normal;
  for (int f = 0; f < kFaces; ++f) {
    double R[9], qe[6], g[6];
    for (double& x : R) x = normal(rng);
    for (double& x : qe) x = normal(rng);
    for (double& x : g) x = normal(rng);
    std::vector<float> entry_major(9 * kStride);
    for (float& x : entry_major) x = static_cast<float>(normal(rng));
    std::vector<double> edges(6 * kCount);
    internal::ComponentFaceEdgesEntryMajor(R, entry_major.data(), kStride, kCount, qe,
                                           edges.data());
    std::vector<double> dots(kCount + 1, 0.5);  // one past the end stays as it was
    internal::ComponentEdgeDotsEntryMajor(R, entry_major.data(), kStride, kCount, qe, g,
                                          dots.data());
    for (int c = 0; c < kCount; ++c) {
      double want = 0.5;
      for (int k = 0; k < 6; ++k) want += g[k] * edges[6 * c + k];
      EXPECT_NEAR(dots[c], want, 1e-10 * (1 + std::abs(want)))
          << "face " << f << " component " << c;
    }
    EXPECT_EQ(dots[kCount], 0.5);
  }
}

TEST(FitMeshTest, PointTermForceAndCurvatureAreThoseOfTheTermsRows) {
  // The rows of a point term: w k_plane nᵀ and w k_point I against the residual e. For any
  // displacement g of the point: Σ_rows (row · g)(row · e) = g · force, Σ_rows (row · g)² =
  // curvature.
  std::mt19937 rng(29);
  std::normal_distribution<double> normal;
  for (int t = 0; t < 20; ++t) {
    const Eigen::Vector3d n = Eigen::Vector3d(normal(rng), normal(rng), normal(rng)).normalized();
    const Eigen::Vector3d e(normal(rng), normal(rng), normal(rng));
    const Eigen::Vector3d g(normal(rng), normal(rng), normal(rng));
    const double w = 0.5 + std::abs(normal(rng)), kp = 1.0 + t * 0.1, kq = 0.3;
    Eigen::Matrix<double, 4, 3> rows;
    rows.row(0) = w * kp * n.transpose();
    rows.bottomRows<3>() = w * kq * Eigen::Matrix3d::Identity();
    const double want_dot = (rows * g).dot(rows * e);
    const double want_curvature = (rows * g).squaredNorm();
    EXPECT_NEAR(g.dot(internal::PointTermForce(n, e, w, kp, kq)), want_dot,
                1e-12 * (1 + std::abs(want_dot)));
    EXPECT_NEAR(internal::PointTermCurvature(n, g, w, kp, kq), want_curvature,
                1e-12 * (1 + want_curvature));
  }
}

TEST(FitComponentsTest, ForceDotsAreTheForcesOnEachComponentsDisplacements) {
  // The held β steps' gradient: Σ_v F_v · D_c(v) for every component, through the stitching's
  // transpose, against the displacements themselves. The components are the entry-major ones,
  // two past the copy and two antisymmetric, in a bent pose.
  testutil::ToyModelOptions o;
  o.num_shape_components = internal::kEntryMajorComponents + 2;
  o.num_asym_components = 2;
  o.seed = 13;
  absl::StatusOr<std::shared_ptr<const BodyModel>> model =
      BodyModel::Create(testutil::MakeToyModelData(o));
  ASSERT_TRUE(model.ok()) << model.status();
  const BodyModel& m = **model;
  absl::StatusOr<std::shared_ptr<const internal::FitModelCache>> cache =
      internal::GetFitModelCache(m);
  ASSERT_TRUE(cache.ok()) << cache.status();
  Pose pose = Pose::Rest(m.num_parts());
  std::mt19937 rng(31);
  std::normal_distribution<double> normal;
  for (int b = 1; b < m.num_parts(); ++b) {
    pose.rotations[b] = 0.4 * Eigen::Vector3d(normal(rng), normal(rng), normal(rng));
  }
  internal::FaceMatrix Q, R;
  m.FacePoseDeformations(pose, &Q, &R);
  internal::EdgeMatrix qe;
  internal::PoseDeformEdges(Q, (*cache)->template_edges, &qe);
  std::vector<internal::ShapeComponent> comps;
  for (int c = 0; c < o.num_shape_components; ++c) comps.push_back({false, c});
  comps.push_back({true, 1});
  comps.push_back({true, 0});
  int first = -1;
  ASSERT_EQ(internal::EntryMajorCount(**cache, comps, &first), internal::kEntryMajorComponents);
  EXPECT_EQ(first, 0);
  Vertices forces(m.num_vertices(), 3);
  for (int64_t i = 0; i < forces.size(); ++i) forces.data()[i] = normal(rng);
  const std::vector<Vertices> D = internal::ComponentDisplacements(m, **cache, R, qe, comps);
  const Eigen::VectorXd dots = internal::ComponentForceDots(m, **cache, R, qe, comps, forces);
  ASSERT_EQ(D.size(), comps.size());
  ASSERT_EQ(dots.size(), static_cast<Eigen::Index>(comps.size()));
  for (size_t c = 0; c < comps.size(); ++c) {
    const double want = (forces.array() * D[c].array()).sum();
    EXPECT_NEAR(dots[c], want, 1e-9 * std::max(1.0, std::abs(want)))
        << (comps[c].asym ? "antisymmetric " : "symmetric ") << comps[c].index;
    EXPECT_GT(std::abs(want), 1e-6) << c;  // a component that moves the body
  }
  // A later run of them (the components a β step adds to held displacements) reads the
  // entry-major copy from its first and gives the same displacements and dots, bit for bit.
  const int skip = 3;
  const std::vector<internal::ShapeComponent> tail(comps.begin() + skip, comps.end());
  ASSERT_EQ(internal::EntryMajorCount(**cache, tail, &first),
            internal::kEntryMajorComponents - skip);
  EXPECT_EQ(first, skip);
  const std::vector<Vertices> D_tail = internal::ComponentDisplacements(m, **cache, R, qe, tail);
  const Eigen::VectorXd dots_tail = internal::ComponentForceDots(m, **cache, R, qe, tail, forces);
  ASSERT_EQ(D_tail.size(), tail.size());
  for (size_t c = 0; c < tail.size(); ++c) {
    EXPECT_EQ((D_tail[c] - D[skip + c]).cwiseAbs().maxCoeff(), 0.0) << c;
    EXPECT_EQ(dots_tail[static_cast<Eigen::Index>(c)], dots[static_cast<Eigen::Index>(skip + c)])
        << c;
  }
}

// A toy whose component k is the toy's first, its uniform scale (which every point observes); the
// first takes k's random field.
ModelData ToyWithScaleAt(const testutil::ToyModelOptions& o, int k) {
  ModelData data = testutil::MakeToyModelData(o);
  const Eigen::RowVectorXf first = data.shape_basis.row(0);
  data.shape_basis.row(0) = data.shape_basis.row(k);
  data.shape_basis.row(k) = first;
  std::swap(data.shape_variances[0], data.shape_variances[k]);
  return data;
}

TEST(FitComponentsTest, RecoversAComponentPastTheEntryMajorOnes) {
  // The β step takes components 0 .. kEntryMajorComponents − 1 from the cache's entry-major copy
  // and the rest (and, in learned mode, the antisymmetric ones) one by one from the model's rows.
  // A body made of one component past the copy must come back in that component.
  testutil::ToyModelOptions o;
  o.num_shape_components = internal::kEntryMajorComponents + 4;
  o.num_asym_components = 2;
  o.seed = 5;
  // A scaled body must be explained by component k.
  const int k = internal::kEntryMajorComponents + 2;
  const ModelData data = ToyWithScaleAt(o, k);
  absl::StatusOr<std::shared_ptr<const BodyModel>> model = BodyModel::Create(data);
  ASSERT_TRUE(model.ok()) << model.status();
  ShapeParams shape;
  shape.coefficients = Eigen::VectorXd::Zero(o.num_shape_components);
  shape.coefficients[k] = 2.0 * std::sqrt(data.shape_variances[k]);
  ScanSynthOptions synth;
  synth.num_points = 4000;
  synth.noise_sigma_m = 0.001;
  synth.seed = 9;
  absl::StatusOr<testutil::ScanFixture> s =
      testutil::MakeScan(**model, shape, Pose::Rest((*model)->num_parts()), synth);
  ASSERT_TRUE(s.ok()) << s.status();
  // Every β step exact, the default, and the displacements computed only when the components
  // change (every other step a held one, so a wrong held gradient would leave component k off).
  for (int steps : {1, 4, 1000}) {
    FitOptions options;
    options.shape_components = o.num_shape_components;
    options.symmetry = SymmetryMode::kLearned;
    options.shape_displacement_steps = steps;
    absl::StatusOr<FitResult> r = Fit(**model, s->scan.cloud, options);
    ASSERT_TRUE(r.ok()) << r.status();
    ASSERT_EQ(r->shape.coefficients.size(), o.num_shape_components);
    EXPECT_NEAR(r->shape.coefficients[k], shape.coefficients[k], 0.25 * shape.coefficients[k])
        << "shape_displacement_steps " << steps;
    EXPECT_LT(MeanVertexDistance(r->mesh, s->truth_scan), 0.006)
        << "shape_displacement_steps " << steps << ": " << r->summary.message;
  }
}

TEST_F(FitTest, CacheHoldsTheFirstShapeComponentsEntryMajor) {
  absl::StatusOr<std::shared_ptr<const internal::FitModelCache>> cache =
      internal::GetFitModelCache(model());
  ASSERT_TRUE(cache.ok()) << cache.status();
  const int m = (*cache)->shape_basis_entry_major_components;
  const auto& basis = data_->shape_basis;
  ASSERT_EQ(m, std::min<int>(internal::kEntryMajorComponents, static_cast<int>(basis.rows())));
  ASSERT_GT(m, 0);
  ASSERT_EQ((*cache)->shape_basis_entry_major.size(), static_cast<size_t>(basis.cols()) * m);
  for (int c = 0; c < m; ++c) {
    for (Eigen::Index i = 0; i < basis.cols(); ++i) {
      ASSERT_EQ((*cache)->shape_basis_entry_major[i * m + c], basis(c, i)) << c << " " << i;
    }
  }
}

TEST_F(FitTest, RecoversShapeAndPoseFromACleanScan) {
  const testutil::ScanFixture s = Scan(3, 0.3, Synth(4000, 3));
  absl::StatusOr<FitResult> r = Fit(model(), s.scan.cloud, Options());
  ASSERT_TRUE(r.ok()) << r.status();
  const double m_abs = MeanVertexDistance(r->mesh, s.truth_scan);
  RecordProperty("m_abs_mm", std::to_string(1000 * m_abs));
  EXPECT_LT(m_abs, 0.006) << r->summary.message;
  EXPECT_EQ(r->summary.units_used, Units::kMetres);
  EXPECT_LT(r->summary.scan_to_model.median_mm, 3.0);
  EXPECT_GT(r->summary.model_to_scan.mean_mm, 0.0);
  ASSERT_EQ(r->shape.coefficients.size(), 4);
  for (int k = 0; k < 2; ++k) {  // the dominant components are recovered
    EXPECT_NEAR(r->shape.coefficients[k], s.shape.coefficients[k],
                0.15 * std::sqrt(data_->shape_variances[k]))
        << k;
  }
  // The root's rotation in the scan frame, and every joint's relative rotation, within a few
  // degrees (the toy's box limbs make twists weakly observable: allow more there).
  const Eigen::Matrix3d root_scan =
      r->summary.rotation.transpose() * AxisAngleToMatrix(r->pose.rotations[0]);
  EXPECT_LT(
      MatrixToAxisAngle(root_scan.transpose() * AxisAngleToMatrix(s.pose.rotations[0])).norm(),
      0.1);
  int off = 0;
  for (int b = 1; b < parts(); ++b) {
    const Eigen::Matrix3d d = AxisAngleToMatrix(r->pose.rotations[b]).transpose() *
                              AxisAngleToMatrix(s.pose.rotations[b]);
    off += MatrixToAxisAngle(d).norm() > 0.12;
  }
  EXPECT_LE(off, 2);
  EXPECT_EQ(r->neutral.rows(), model().num_vertices());
  EXPECT_EQ(r->registration.rows(), 0);
  EXPECT_GT(r->summary.seconds, 0);
  ASSERT_GE(r->summary.stages.size(), 3u);
  EXPECT_EQ(r->summary.stages[0].stage, "align");
}

// Limbs far from the rest pose (issue 4): one arm raised, the other lowered to the side, one leg
// swung forward. Articulated ICP from the rest pose matches those limbs to the wrong points; the
// fit reaches them by starting from the model's pose library. The library holds "training" poses
// that are each 15-20° away from the scan's in every moved limb, among others that are not
// close at all, so the fit has to pick the right start and then go the rest of the way.
struct PosedCase {
  std::shared_ptr<const BodyModel> model;  // the toy model with a pose library
  testutil::ScanFixture scan;
  Pose pose;
  std::vector<int> moved;  // the parts swung far from rest
};

PosedCase MakePosedCase(const ModelData& data, const BodyModel& toy) {
  PosedCase c;
  const ShapeParams shape = testutil::RandomShape(data, 4, 0, 21);
  c.pose = testutil::RandomPose(toy.num_parts(), 0.1, 0.05, 21);
  const PartTree& tree = toy.body().parts;
  const auto part = [&](const char* name) {
    const int b = tree.Find(name);
    EXPECT_GE(b, 0) << name;
    return b;
  };
  // Rest: T-pose, arms along ±x, legs along -y.
  c.pose.rotations[part("upperarm.L")] = Eigen::Vector3d(0, 0, 1.3);    // +x swung 75° up
  c.pose.rotations[part("upperarm.R")] = Eigen::Vector3d(0, 0.2, 1.4);  // -x swung 80° down
  c.pose.rotations[part("thigh.L")] = Eigen::Vector3d(-1.2, 0, 0);      // leg 70° forward
  c.moved = {part("upperarm.L"), part("upperarm.R"), part("thigh.L")};
  ScanSynthOptions synth;
  synth.num_points = 5000;
  synth.noise_sigma_m = 0.001;
  synth.seed = 21;
  synth.random_rotation = true;
  absl::StatusOr<testutil::ScanFixture> s = testutil::MakeScan(toy, shape, c.pose, synth);
  EXPECT_TRUE(s.ok()) << s.status();
  if (s.ok()) c.scan = *s;

  ModelData with_library = data;
  const auto library_pose = [&](double arm_l, double arm_r, double thigh_l, double thigh_r) {
    Pose p = Pose::Rest(toy.num_parts());
    p.rotations[part("upperarm.L")] = Eigen::Vector3d(0, 0, arm_l);
    p.rotations[part("upperarm.R")] = Eigen::Vector3d(0, 0, arm_r);
    p.rotations[part("thigh.L")] = Eigen::Vector3d(thigh_l, 0, 0);
    p.rotations[part("thigh.R")] = Eigen::Vector3d(thigh_r, 0, 0);
    return p;
  };
  const std::vector<Pose> library = {
      library_pose(1.0, 1.1, -0.9, 0),      // near the scan's pose: each limb 15-20° off
      library_pose(-1.0, -1.0, 0, 0),       // arms down
      library_pose(0, 0, 0, -1.2),          // the other leg forward
      library_pose(-1.2, 1.2, 0.8, -0.8)};  // arms and legs the other way
  with_library.pose_library.resize(static_cast<Eigen::Index>(library.size()), 3 * toy.num_parts());
  for (size_t k = 0; k < library.size(); ++k) {
    with_library.pose_library.row(static_cast<Eigen::Index>(k)) =
        library[k].ToVector().head(3 * toy.num_parts()).transpose();
  }
  absl::StatusOr<std::shared_ptr<const BodyModel>> m = BodyModel::Create(with_library);
  EXPECT_TRUE(m.ok()) << m.status();
  if (m.ok()) c.model = *m;
  return c;
}

// The fit starts from the nearest library pose, and every far limb ends up pointing the right
// way; from the rest pose alone it does not (about 0.43 m M_abs).
TEST_F(FitTest, StartsAPosedScanFromTheNearestLibraryPose) {
  const PosedCase c = MakePosedCase(*data_, model());
  ASSERT_NE(c.model, nullptr);
  absl::StatusOr<FitResult> r = Fit(*c.model, c.scan.scan.cloud, Options());
  ASSERT_TRUE(r.ok()) << r.status();
  const double m_abs = MeanVertexDistance(r->mesh, c.scan.truth_scan);
  RecordProperty("m_abs_mm", std::to_string(1000 * m_abs));
  EXPECT_EQ(r->summary.start_pose, 0);
  EXPECT_LT(m_abs, 0.015) << r->summary.message;  // 9.5 mm at the time of writing
  // Each moved limb's world direction is recovered (compared in the model frame).
  const PartTree& tree = model().body().parts;
  const std::vector<Eigen::Matrix3d> fit_world = WorldRotations(tree, r->pose);
  const std::vector<Eigen::Matrix3d> true_world = WorldRotations(tree, c.pose);
  const Eigen::Matrix3d scan_to_model = r->summary.rotation * c.scan.scan.rotation;
  for (const int b : c.moved) {
    const Eigen::Matrix3d d = fit_world[b].transpose() * scan_to_model * true_world[b];
    EXPECT_LT(MatrixToAxisAngle(d).norm(), 0.2) << tree.names[b];
  }

  FitOptions rest_only = Options();
  rest_only.pose_hypotheses = false;
  absl::StatusOr<FitResult> from_rest = Fit(*c.model, c.scan.scan.cloud, rest_only);
  ASSERT_TRUE(from_rest.ok()) << from_rest.status();
  EXPECT_EQ(from_rest->summary.start_pose, -1);
  EXPECT_GT(MeanVertexDistance(from_rest->mesh, c.scan.truth_scan), 5 * m_abs);
}

// The front/back check of a library start fits the start's pose turned 180° about the up axis as
// well (more start iterations) and keeps the better one: here the start facing the right way, so
// the result faces the scan's way with or without the check; a rest-pose start skips it and its
// result is unchanged.
TEST_F(FitTest, FrontBackCheckKeepsTheBetterFacingOfALibraryStart) {
  const PosedCase c = MakePosedCase(*data_, model());
  ASSERT_NE(c.model, nullptr);
  FitOptions without = Options();
  without.front_back_check = false;
  absl::StatusOr<FitResult> r = Fit(*c.model, c.scan.scan.cloud, Options());
  absl::StatusOr<FitResult> plain = Fit(*c.model, c.scan.scan.cloud, without);
  ASSERT_TRUE(r.ok()) << r.status();
  ASSERT_TRUE(plain.ok()) << plain.status();
  EXPECT_EQ(r->summary.start_pose, 0);
  ASSERT_FALSE(r->summary.stages.empty());
  ASSERT_FALSE(plain->summary.stages.empty());
  EXPECT_GT(r->summary.stages[0].iterations, plain->summary.stages[0].iterations);
  // Facing: the fitted placement agrees with the scan's true rotation (not turned 180°).
  const Eigen::Matrix3d d = r->summary.rotation * c.scan.scan.rotation;
  EXPECT_LT(MatrixToAxisAngle(d).norm(), 0.2);
  EXPECT_LT(MeanVertexDistance(r->mesh, c.scan.truth_scan), 0.015) << r->summary.message;

  const testutil::ScanFixture near_rest = Scan(3, 0.3, Synth(4000, 3));
  FitOptions rest_without = Options();
  rest_without.front_back_check = false;
  rest_without.pose_hypotheses = false;
  FitOptions rest_with = rest_without;
  rest_with.front_back_check = true;
  absl::StatusOr<FitResult> a = Fit(model(), near_rest.scan.cloud, rest_with);
  absl::StatusOr<FitResult> b = Fit(model(), near_rest.scan.cloud, rest_without);
  ASSERT_TRUE(a.ok()) << a.status();
  ASSERT_TRUE(b.ok()) << b.status();
  EXPECT_EQ(a->mesh, b->mesh);
}

// A library row whose mirror image the library lacks, though it lies within the library's
// spacing of a row (a nearly symmetric pose, as gym01 is), is flagged; so is no row whose mirror
// is a row or far from every row. A scan posed in that mirror image, fitted from the row, gets a
// mirror check: more start iterations, and the fit keeps the mirror image, whose legs match the
// scan's, and says so; without the check it starts and stays from the row itself.
TEST_F(FitTest, MirrorCheckTriesTheMissingMirrorImageOfANearlySymmetricLibraryPose) {
  const PartTree& tree = model().body().parts;
  const auto part = [&](const char* name) {
    const int b = tree.Find(name);
    EXPECT_GE(b, 0) << name;
    return b;
  };
  // One leg swung forward and the other back, 9° each: its mirror image swaps them, 17° off it
  // at each thigh, within the library's 20° spacing.
  Pose strided = Pose::Rest(parts());
  strided.rotations[part("thigh.L")] = Eigen::Vector3d(-0.15, 0, 0);
  strided.rotations[part("thigh.R")] = Eigen::Vector3d(0.15, 0, 0);
  strided.rotations[part("upperarm.L")] = Eigen::Vector3d(0, 0, 1.2);  // far from rest
  strided.rotations[part("upperarm.R")] = Eigen::Vector3d(0, 0, -1.2);
  Pose arm_up = Pose::Rest(parts());
  arm_up.rotations[part("upperarm.L")] = Eigen::Vector3d(0, 0, 1.2);  // its mirror is far
  const Pose mirror = MirrorPose(tree, strided);
  ASSERT_GT(internal::PoseDifference(tree, strided, mirror), 0.2);
  ASSERT_LT(internal::PoseDifference(tree, strided, mirror), internal::kLibraryMinDifferenceRad);
  const auto with_library = [&](const std::vector<Pose>& rows) {
    ModelData d = *data_;
    d.pose_library.resize(static_cast<Eigen::Index>(rows.size()), 3 * parts());
    for (size_t k = 0; k < rows.size(); ++k) {
      d.pose_library.row(static_cast<Eigen::Index>(k)) =
          rows[k].ToVector().head(3 * parts()).transpose();
    }
    absl::StatusOr<std::shared_ptr<const BodyModel>> m = BodyModel::Create(d);
    EXPECT_TRUE(m.ok()) << m.status();
    return m.ok() ? *m : nullptr;
  };
  const std::shared_ptr<const BodyModel> mixed = with_library({strided, arm_up});
  const std::shared_ptr<const BodyModel> complete = with_library({strided, mirror});
  const std::shared_ptr<const BodyModel> lacking = with_library({strided});
  ASSERT_NE(mixed, nullptr);
  ASSERT_NE(complete, nullptr);
  ASSERT_NE(lacking, nullptr);
  absl::StatusOr<std::shared_ptr<const internal::FitModelCache>> mixed_cache =
      internal::GetFitModelCache(*mixed);
  absl::StatusOr<std::shared_ptr<const internal::FitModelCache>> complete_cache =
      internal::GetFitModelCache(*complete);
  ASSERT_TRUE(mixed_cache.ok()) << mixed_cache.status();
  ASSERT_TRUE(complete_cache.ok()) << complete_cache.status();
  ASSERT_GE((*mixed_cache)->mirror_missing.size(), 2u);
  EXPECT_TRUE((*mixed_cache)->mirror_missing[0]);
  EXPECT_FALSE((*mixed_cache)->mirror_missing[1]);
  for (char missing : (*complete_cache)->mirror_missing) EXPECT_FALSE(missing);

  ScanSynthOptions synth;
  synth.num_points = 5000;
  synth.noise_sigma_m = 0.001;
  synth.seed = 23;
  synth.random_rotation = true;
  absl::StatusOr<testutil::ScanFixture> scan =
      testutil::MakeScan(*lacking, testutil::RandomShape(*data_, 4, 0, 23), mirror, synth);
  ASSERT_TRUE(scan.ok()) << scan.status();
  FitOptions without = Options();
  without.mirror_check = false;
  absl::StatusOr<FitResult> r = Fit(*lacking, scan->scan.cloud, Options());
  absl::StatusOr<FitResult> plain = Fit(*lacking, scan->scan.cloud, without);
  ASSERT_TRUE(r.ok()) << r.status();
  ASSERT_TRUE(plain.ok()) << plain.status();
  const double m_abs = MeanVertexDistance(r->mesh, scan->truth_scan);
  const double m_abs_without = MeanVertexDistance(plain->mesh, scan->truth_scan);
  RecordProperty("m_abs_mm", std::to_string(1000 * m_abs));
  RecordProperty("m_abs_without_mm", std::to_string(1000 * m_abs_without));
  EXPECT_LT(m_abs, m_abs_without);  // 1.25 against 1.69 mm at the time of writing
  EXPECT_EQ(r->summary.start_pose, 0);
  EXPECT_TRUE(r->summary.start_mirrored);
  EXPECT_EQ(plain->summary.start_pose, 0);
  EXPECT_FALSE(plain->summary.start_mirrored);
  ASSERT_FALSE(r->summary.stages.empty());
  ASSERT_FALSE(plain->summary.stages.empty());
  EXPECT_GT(r->summary.stages[0].iterations, plain->summary.stages[0].iterations);
  // The thighs of the fit turned with the mirror image: each within 5° of the scan's.
  const std::vector<Eigen::Matrix3d> fit_world = WorldRotations(tree, r->pose);
  const std::vector<Eigen::Matrix3d> true_world = WorldRotations(tree, mirror);
  const Eigen::Matrix3d scan_to_model = r->summary.rotation * scan->scan.rotation;
  for (const char* name : {"thigh.L", "thigh.R"}) {
    const int b = part(name);
    const Eigen::Matrix3d d = fit_world[b].transpose() * scan_to_model * true_world[b];
    EXPECT_LT(MatrixToAxisAngle(d).norm(), 5.0 * M_PI / 180) << name;
  }
}

// FitOptions::start for a posed case: the true placement and `pose`, the root centroid placed at
// the truth's (the shape is the mean until the fit finds it).
FitOptions::Start GivenStart(const PosedCase& c, const BodyModel& toy, Pose pose) {
  FitOptions::Start start;
  const SyntheticScan& scan = c.scan.scan;
  start.rotation = scan.rotation.transpose();
  start.translation = -start.rotation * scan.translation / scan.units_per_metre;
  pose.translation.setZero();
  absl::StatusOr<Vertices> mean = toy.Synthesize(ShapeParams{}, pose);
  EXPECT_TRUE(mean.ok()) << mean.status();
  if (mean.ok()) {
    pose.translation = (c.scan.truth.colwise().mean() - mean->colwise().mean()).transpose();
  }
  start.pose = pose;
  return start;
}

// The diagnostic start skips the orientation and start search: one start, the given one, and a
// fit from the true pose lands where the searched fit does or better.
TEST_F(FitTest, StartsFromAGivenPlacementAndPose) {
  const PosedCase c = MakePosedCase(*data_, model());
  ASSERT_NE(c.model, nullptr);
  FitOptions o = Options();
  o.start = GivenStart(c, model(), c.pose);
  absl::StatusOr<FitResult> r = Fit(*c.model, c.scan.scan.cloud, o);
  ASSERT_TRUE(r.ok()) << r.status();
  EXPECT_EQ(r->summary.start_hypotheses, 1);
  EXPECT_EQ(r->summary.start_pose, -1);
  EXPECT_EQ(r->summary.stages[0].stage, "align");
  EXPECT_EQ(r->summary.stages[0].iterations, 0);
  EXPECT_LT((r->summary.rotation - o.start->rotation).norm(), 1e-12);
  EXPECT_LT(MeanVertexDistance(r->mesh, c.scan.truth_scan), 0.015) << r->summary.message;

  FitOptions bad = Options();
  bad.start = o.start;
  bad.start->pose.rotations.pop_back();
  EXPECT_EQ(Fit(*c.model, c.scan.scan.cloud, bad).status().code(),
            absl::StatusCode::kInvalidArgument);
  bad.start = o.start;
  bad.start->rotation(0, 0) = 2;
  EXPECT_EQ(Fit(*c.model, c.scan.scan.cloud, bad).status().code(),
            absl::StatusCode::kInvalidArgument);
  bad.start = o.start;
  bad.start->pose.rotations[3].x() = std::numeric_limits<double>::quiet_NaN();
  EXPECT_EQ(Fit(*c.model, c.scan.scan.cloud, bad).status().code(),
            absl::StatusCode::kInvalidArgument);
}

// The limb rescue runs only when the coarse stage leaves scan points unexplained: a scan whose
// arms are swung 75-80° and a leg 70° forward, fitted from a start with those limbs at rest, has
// it run (and FitOptions::rescue_limbs turns it off); a near-rest scan skips it. On this toy the
// coarse stage brings the arms back by itself, so the rescue is only checked to run and to leave
// a whole result, not to win (the default model's posed scans are where it wins).
TEST_F(FitTest, RescuesLimbsOnlyWhenScanPointsAreLeftUnexplained) {
  const PosedCase c = MakePosedCase(*data_, model());
  ASSERT_NE(c.model, nullptr);
  Pose wrong = c.pose;
  for (int b : c.moved) wrong.rotations[b].setZero();
  FitOptions o = Options();
  o.start = GivenStart(c, model(), wrong);
  FitOptions without = o;
  without.rescue_limbs = false;
  absl::StatusOr<FitResult> r = Fit(*c.model, c.scan.scan.cloud, o);
  absl::StatusOr<FitResult> plain = Fit(*c.model, c.scan.scan.cloud, without);
  ASSERT_TRUE(r.ok()) << r.status();
  ASSERT_TRUE(plain.ok()) << plain.status();
  const auto stage = [](const FitResult& f, const std::string& name) {
    for (const StageTiming& st : f.summary.stages) {
      if (st.stage == name) return st.iterations;
    }
    return -1;
  };
  EXPECT_GT(stage(*r, "limbs"), 0);
  EXPECT_EQ(stage(*plain, "limbs"), 0);
  EXPECT_TRUE(r->mesh.allFinite());
  EXPECT_EQ(r->mesh.rows(), model().num_vertices());
  EXPECT_NE(r->summary.termination, FitSummary::Termination::kNotRun);
  // The thigh, 70° off, is not found by either (recorded, not asserted).
  RecordProperty("m_abs_mm", std::to_string(1000 * MeanVertexDistance(r->mesh, c.scan.truth_scan)));
  RecordProperty("m_abs_without_rescue_mm",
                 std::to_string(1000 * MeanVertexDistance(plain->mesh, c.scan.truth_scan)));

  const testutil::ScanFixture near_rest = Scan(3, 0.3, Synth(4000, 3));
  absl::StatusOr<FitResult> rest = Fit(model(), near_rest.scan.cloud, Options());
  ASSERT_TRUE(rest.ok()) << rest.status();
  EXPECT_EQ(stage(*rest, "limbs"), 0);
}

// A scanner's floor and wall (20% and 15% of the points, in millimetres, turned at random) are
// found and left out: the fit ends about where the same scan without them does. Fitted as body
// surface (remove_planes off) they pull the body off.
TEST_F(FitTest, FloorsAndWallsAreLeftOutOfTheFit) {
  ScanSynthOptions synth = Synth(4000, 2);
  synth.random_rotation = true;
  synth.units_per_metre = 1000;
  const testutil::ScanFixture clean = Scan(2, 0.2, synth);
  synth.floor_fraction = 0.2;
  synth.wall_fraction = 0.15;
  const testutil::ScanFixture s = Scan(2, 0.2, synth);
  const int clutter = s.scan.num_floor_points + s.scan.num_wall_points;
  ASSERT_EQ(clutter, 1400);

  absl::StatusOr<FitResult> without = Fit(model(), clean.scan.cloud, Options());
  ASSERT_TRUE(without.ok()) << without.status();
  EXPECT_EQ(without->summary.planes_removed, 0);
  EXPECT_EQ(without->summary.plane_points_removed, 0);
  absl::StatusOr<FitResult> with = Fit(model(), s.scan.cloud, Options());
  ASSERT_TRUE(with.ok()) << with.status();
  EXPECT_EQ(with->summary.planes_removed, 2);
  // The clutter and the soles (the floor lies at the feet's lowest point), no more.
  EXPECT_GE(with->summary.plane_points_removed, clutter - 10);
  EXPECT_LE(with->summary.plane_points_removed, clutter + 200);
  const double m_without = MeanVertexDistance(without->mesh, clean.truth_scan) / 1000;
  const double m_with = MeanVertexDistance(with->mesh, s.truth_scan) / 1000;
  EXPECT_LT(m_with, 0.004);
  EXPECT_LT(m_with, m_without + 0.001);

  FitOptions keep = Options();
  keep.remove_planes = false;
  absl::StatusOr<FitResult> kept = Fit(model(), s.scan.cloud, keep);
  ASSERT_TRUE(kept.ok()) << kept.status();
  EXPECT_EQ(kept->summary.planes_removed, 0);
  const double m_kept = MeanVertexDistance(kept->mesh, s.truth_scan) / 1000;
  RecordProperty("m_abs_mm", std::to_string(1000 * m_with));
  RecordProperty("m_abs_clean_mm", std::to_string(1000 * m_without));
  RecordProperty("m_abs_planes_kept_mm", std::to_string(1000 * m_kept));
}

// A scan that is almost all floor: once the floor is left out, too few points are left, and the
// error says so (naming the planes), rather than fitting a body to 30 points.
TEST_F(FitTest, AScanThatIsAllFloorIsAnError) {
  ScanSynthOptions synth = Synth(4000, 10);
  synth.floor_fraction = 1.0;  // 4,000 floor points after the 4,000 on the body
  const testutil::ScanFixture s = Scan(10, 0.1, synth);
  ASSERT_EQ(s.scan.num_floor_points, 4000);
  // 30 of the body's points (the surface samples come in random order) and the floor.
  PointCloud cloud;
  cloud.points.resize(30 + s.scan.num_floor_points, 3);
  cloud.points.topRows(30) = s.scan.cloud.points.topRows(30);
  cloud.points.bottomRows(s.scan.num_floor_points) =
      s.scan.cloud.points.bottomRows(s.scan.num_floor_points);
  absl::StatusOr<FitResult> r = Fit(model(), cloud, Options());
  ASSERT_FALSE(r.ok()) << r->summary.planes_removed << " " << r->summary.plane_points_removed;
  EXPECT_EQ(r.status().code(), absl::StatusCode::kInvalidArgument);
  EXPECT_NE(r.status().message().find("plane"), std::string::npos) << r.status();
  EXPECT_NE(r.status().message().find("only"), std::string::npos) << r.status();
  FitOptions keep = Options();
  keep.remove_planes = false;
  EXPECT_TRUE(Fit(model(), cloud, keep).ok());
}

// What the rescue counts as unexplained is scanned surface, not outliers: a near-rest scan with 5%
// uniform outliers (4.4% of its points farther than 5 cm from the body, which the rule before
// counted against 4%, running the rescue) does not have it run (0.14% of the scan unexplained
// surface); the same scan with a patch of 2% of its points beside the body (a stray hand, a wall),
// which no part of the model covers, does (2.0%). Both fits stay on the body.
TEST_F(FitTest, RescueRunsForUncoveredSurfaceNotForScatteredOutliers) {
  ScanSynthOptions synth = Synth(4000, 8);
  synth.outlier_fraction = 0.05;
  const testutil::ScanFixture s = Scan(8, 0.2, synth);
  const auto limbs = [](const FitResult& f) {
    for (const StageTiming& st : f.summary.stages) {
      if (st.stage == "limbs") return st.iterations;
    }
    return -1;
  };
  absl::StatusOr<FitResult> scattered = Fit(model(), s.scan.cloud, Options());
  ASSERT_TRUE(scattered.ok()) << scattered.status();
  EXPECT_EQ(limbs(*scattered), 0);
  EXPECT_LT(MeanVertexDistance(scattered->mesh, s.truth_scan), 0.008);

  const Vertices& body = s.truth_scan;
  const Eigen::RowVector3d lo = body.colwise().minCoeff(), hi = body.colwise().maxCoeff();
  const double height = hi.y() - lo.y();
  const int patch = 80;
  PointCloud with_patch = s.scan.cloud;
  with_patch.points.conservativeResize(with_patch.points.rows() + patch, 3);
  std::mt19937 rng(8);
  std::uniform_real_distribution<double> u(-0.03 * height, 0.03 * height);
  for (int i = 0; i < patch; ++i) {
    with_patch.points.row(with_patch.points.rows() - patch + i) = Eigen::RowVector3d(
        hi.x() + 0.15 * height, 0.5 * (lo.y() + hi.y()) + u(rng), 0.5 * (lo.z() + hi.z()) + u(rng));
  }
  FitOptions watched = Options();
  std::vector<std::string> stages;
  watched.snapshot = [&](const FitSnapshot& snap) { stages.push_back(snap.stage); };
  absl::StatusOr<FitResult> uncovered = Fit(model(), with_patch, watched);
  ASSERT_TRUE(uncovered.ok()) << uncovered.status();
  EXPECT_GT(limbs(*uncovered), 0);
  EXPECT_LT(MeanVertexDistance(uncovered->mesh, s.truth_scan), 0.008);
  // No library limb covers the patch: the transplant, first, moves no limb and has no refit (nor
  // snapshots); the part and chain searches run and refit, and no refit is kept.
  EXPECT_EQ(stages, (std::vector<std::string>{"align", "start", "coarse", "limb-search",
                                              "limb-refit", "chain-search", "chain-refit", "rescue",
                                              "wrists", "fine", "final"}));
}

// Coarse to fine in the shape components: the start trials and the coarse stage's first phase fit
// at most the first kCoarseShapeComponents, its second phase and the fine stage all that are asked
// for. A toy with one component more, made the toy's uniform scale (which every point observes; the
// first takes its random field), and a body that has it: the body when the first phase converged
// is bit for bit the same whether 20 or 21 components are asked for (and only a fit of 21 has a
// second phase), and the second phase of the fit of 21 finds the scale.
TEST(FitComponentsTest, TheCoarseStageFitsTheFirstComponentsThenAll) {
  constexpr int kComponents = kCoarseShapeComponents + 1;
  constexpr int k = kCoarseShapeComponents;
  testutil::ToyModelOptions t;
  t.num_shape_components = kComponents;
  t.num_asym_components = 0;
  t.seed = 17;
  const ModelData data = ToyWithScaleAt(t, k);
  absl::StatusOr<std::shared_ptr<const BodyModel>> m = BodyModel::Create(data);
  ASSERT_TRUE(m.ok()) << m.status();
  const BodyModel& model = **m;
  ShapeParams shape = testutil::RandomShape(data, kCoarseShapeComponents, 0, 5);
  shape.coefficients.conservativeResize(kComponents);
  shape.coefficients[k] = 2.0 * std::sqrt(data.shape_variances[k]);
  const Pose pose = testutil::RandomPose(model.num_parts(), 0.3, 0.05, 5);
  ScanSynthOptions synth;
  synth.num_points = 4000;
  synth.noise_sigma_m = 0.001;
  synth.seed = 5;
  absl::StatusOr<testutil::ScanFixture> scan = testutil::MakeScan(model, shape, pose, synth);
  ASSERT_TRUE(scan.ok()) << scan.status();

  struct Run {
    Vertices first_phase, coarse;
    FitResult result;
  };
  const auto fit = [&](int components) {
    Run run;
    FitOptions o;
    o.shape_components = components;
    o.snapshot = [&run](const FitSnapshot& s) {
      if (s.stage == "coarse-first") run.first_phase = s.mesh;
      if (s.stage == "coarse") run.coarse = s.mesh;
    };
    absl::StatusOr<FitResult> r = Fit(model, scan->scan.cloud, o);
    EXPECT_TRUE(r.ok()) << r.status();
    if (r.ok()) run.result = *std::move(r);
    return run;
  };
  const Run coarse_only = fit(kCoarseShapeComponents);
  const Run all = fit(kComponents);
  // Only the fit with more components than the first phase's has a second phase.
  EXPECT_EQ(coarse_only.first_phase.rows(), 0);
  ASSERT_EQ(coarse_only.coarse.rows(), model.num_vertices());
  ASSERT_EQ(all.first_phase.rows(), model.num_vertices());
  EXPECT_TRUE(coarse_only.coarse == all.first_phase);
  ASSERT_EQ(coarse_only.result.shape.coefficients.size(), kCoarseShapeComponents);
  ASSERT_EQ(all.result.shape.coefficients.size(), kComponents);
  EXPECT_NEAR(all.result.shape.coefficients[k], shape.coefficients[k],
              0.25 * shape.coefficients[k]);
  // The second phase finds it: 2.1 against 13.0 mm after the coarse stage, 2.1 against 12.5 at the
  // end.
  const double c_all = MeanVertexDistance(all.coarse, scan->truth_scan);
  const double c_coarse_only = MeanVertexDistance(coarse_only.coarse, scan->truth_scan);
  EXPECT_LT(c_all, 0.6 * c_coarse_only) << c_all << " against " << c_coarse_only;
  const double d_all = MeanVertexDistance(all.result.mesh, scan->truth_scan);
  const double d_coarse_only = MeanVertexDistance(coarse_only.result.mesh, scan->truth_scan);
  EXPECT_LT(d_all, 0.6 * d_coarse_only) << d_all << " against " << d_coarse_only;
}

TEST_F(FitTest, SnapshotsFollowTheStagesAndLeaveTheResultUnchanged) {
  const PosedCase c = MakePosedCase(*data_, model());
  ASSERT_NE(c.model, nullptr);
  Pose wrong = c.pose;
  for (int b : c.moved) wrong.rotations[b].setZero();
  FitOptions plain = Options();
  plain.start = GivenStart(c, model(), wrong);
  FitOptions watched = plain;
  std::vector<FitSnapshot> snaps;
  watched.snapshot = [&](const FitSnapshot& s) { snaps.push_back(s); };
  absl::StatusOr<FitResult> a = Fit(*c.model, c.scan.scan.cloud, plain);
  absl::StatusOr<FitResult> b = Fit(*c.model, c.scan.scan.cloud, watched);
  ASSERT_TRUE(a.ok()) << a.status();
  ASSERT_TRUE(b.ok()) << b.status();
  EXPECT_EQ(a->mesh, b->mesh);
  std::vector<std::string> stages;
  for (const FitSnapshot& s : snaps) {
    stages.push_back(s.stage);
    EXPECT_EQ(s.mesh.rows(), model().num_vertices()) << s.stage;
    EXPECT_TRUE(s.mesh.allFinite()) << s.stage;
  }
  // The rescue runs on this scan (RescuesLimbsOnlyWhenScanPointsAreLeftUnexplained), and its
  // first search, the transplant, is kept and leaves no surface uncovered: that ends the rescue
  // (RescueRunsForUncoveredSurfaceNotForScatteredOutliers has a round run all three searches).
  EXPECT_EQ(stages,
            (std::vector<std::string>{"align", "start", "coarse", "transplant-search",
                                      "transplant-refit", "rescue", "wrists", "fine", "final"}));
  // The final snapshot is the result, in the scan's frame.
  EXPECT_EQ(snaps.back().mesh, b->mesh);
}

// The mean distance of the vertices of parts `a` and `b` of `mesh` to those of `truth`.
double PartsError(const Vertices& mesh, const Vertices& truth, const std::vector<int>& vertex_part,
                  int a, int b) {
  double sum = 0;
  int n = 0;
  for (int v = 0; v < mesh.rows(); ++v) {
    if (vertex_part[v] != a && vertex_part[v] != b) continue;
    sum += (mesh.row(v) - truth.row(v)).norm();
    ++n;
  }
  return sum / std::max(1, n);
}

// The wrist search turns a forearm twisted about its own axis and a hand turned across it back onto
// the scan, which the articulated stages alone do not: a scan with the left forearm twisted 60° and
// the left hand bent 40°, fitted from its own pose with both at rest, ends with that arm's forearm
// and hand 3.4 mm off (9.8 mm without the search). The right arm, already in place, stays there,
// and a single view skips the search.
TEST_F(FitTest, WristSearchTurnsTheForearmAndHandOntoTheScan) {
  const PartTree& tree = model().body().parts;
  const int forearm = tree.Find("forearm.L"), hand = tree.Find("hand.L");
  ASSERT_GE(forearm, 0);
  ASSERT_GE(hand, 0);
  const ShapeParams shape = testutil::RandomShape(*data_, 4, 0, 31);
  Pose truth = testutil::RandomPose(parts(), 0.1, 0.05, 31);
  truth.rotations[forearm].setZero();
  truth.rotations[hand].setZero();
  Pose start_pose = truth;
  // Rest: T-pose, the left arm along +x.
  truth.rotations[forearm] = Eigen::Vector3d(60 * M_PI / 180, 0, 0);
  truth.rotations[hand] = Eigen::Vector3d(0, 0, 40 * M_PI / 180);
  ScanSynthOptions synth = Synth(6000, 31);
  synth.random_rotation = true;
  absl::StatusOr<testutil::ScanFixture> s = testutil::MakeScan(model(), shape, truth, synth);
  ASSERT_TRUE(s.ok()) << s.status();
  PosedCase c;
  c.scan = *s;
  FitOptions with = Options();
  with.start = GivenStart(c, model(), start_pose);
  FitOptions without = with;
  without.search_wrists = false;
  absl::StatusOr<FitResult> a = Fit(model(), s->scan.cloud, with);
  absl::StatusOr<FitResult> b = Fit(model(), s->scan.cloud, without);
  ASSERT_TRUE(a.ok()) << a.status();
  ASSERT_TRUE(b.ok()) << b.status();
  const auto stage = [](const FitResult& f) {
    for (const StageTiming& st : f.summary.stages) {
      if (st.stage == "wrists") return st.iterations;
    }
    return -1;
  };
  EXPECT_GT(stage(*a), 0);
  EXPECT_EQ(stage(*b), 0);
  // The arm's error: its forearm's and hand's vertices against the truth.
  absl::StatusOr<std::shared_ptr<const internal::FitModelCache>> cache =
      internal::GetFitModelCache(model());
  ASSERT_TRUE(cache.ok()) << cache.status();
  const std::vector<int>& vertex_part = (*cache)->layout.vertex_part;
  const auto arm_error = [&](const FitResult& f, int f_part, int h_part) {
    return PartsError(f.mesh, s->truth_scan, vertex_part, f_part, h_part);
  };
  const double with_mm = 1000 * arm_error(*a, forearm, hand);
  const double without_mm = 1000 * arm_error(*b, forearm, hand);
  RecordProperty("left_arm_end_mm", std::to_string(with_mm));
  RecordProperty("left_arm_end_without_search_mm", std::to_string(without_mm));
  EXPECT_LT(with_mm, 0.5 * without_mm);
  EXPECT_LT(MeanVertexDistance(a->mesh, s->truth_scan), MeanVertexDistance(b->mesh, s->truth_scan));
  const int forearm_r = tree.Find("forearm.R"), hand_r = tree.Find("hand.R");
  EXPECT_LT(1000 * arm_error(*a, forearm_r, hand_r), 1000 * arm_error(*b, forearm_r, hand_r) + 1.0);

  FitOptions partial = with;
  partial.partial = true;
  absl::StatusOr<FitResult> view = Fit(model(), s->scan.cloud, partial);
  ASSERT_TRUE(view.ok()) << view.status();
  EXPECT_EQ(stage(*view), 0);
}

// Acceptance test of issue 4 on the toy body: the same posed scan to 8 mm. It stopped at 8.9 mm
// while the fine stage fitted θ to V's edges alone; with point terms in that step it ends at 6.2.
TEST_F(FitTest, RecoversLimbsFarFromTheRestPose) {
  const PosedCase c = MakePosedCase(*data_, model());
  ASSERT_NE(c.model, nullptr);
  absl::StatusOr<FitResult> r = Fit(*c.model, c.scan.scan.cloud, Options());
  ASSERT_TRUE(r.ok()) << r.status();
  EXPECT_LT(MeanVertexDistance(r->mesh, c.scan.truth_scan), 0.008) << r->summary.message;
}

// Two fit results are the same to the last bit: the mesh, the parameters and the alignment.
void ExpectIdentical(const FitResult& a, const FitResult& b) {
  EXPECT_NE(a.summary.termination, FitSummary::Termination::kTimeLimit) << a.summary.message;
  EXPECT_TRUE(a.mesh == b.mesh);
  EXPECT_TRUE(a.neutral == b.neutral);
  EXPECT_TRUE(a.shape.coefficients == b.shape.coefficients);
  ASSERT_EQ(a.pose.rotations.size(), b.pose.rotations.size());
  for (size_t k = 0; k < a.pose.rotations.size(); ++k) {
    EXPECT_TRUE(a.pose.rotations[k] == b.pose.rotations[k]) << k;
  }
  EXPECT_TRUE(a.pose.translation == b.pose.translation);
  EXPECT_TRUE(a.summary.rotation == b.summary.rotation);
  EXPECT_EQ(a.summary.start_pose, b.summary.start_pose);
  EXPECT_EQ(a.summary.message, b.summary.message);
  EXPECT_EQ(a.summary.scan_to_model.mean_mm, b.summary.scan_to_model.mean_mm);
}

// What a fit builds from the model alone is built once and kept with the model: a second fit
// reuses it and gives the very same result as the first, which built it, and as a fit against an
// identical model whose cache is cold.
TEST_F(FitTest, ModelCacheIsBuiltOnceAndLeavesResultsUnchanged) {
  const PosedCase c = MakePosedCase(*data_, model());
  ASSERT_NE(c.model, nullptr);
  absl::StatusOr<std::shared_ptr<const internal::FitModelCache>> first =
      internal::GetFitModelCache(*c.model);
  ASSERT_TRUE(first.ok()) << first.status();
  absl::StatusOr<std::shared_ptr<const internal::FitModelCache>> again =
      internal::GetFitModelCache(*c.model);
  ASSERT_TRUE(again.ok()) << again.status();
  EXPECT_EQ(first->get(), again->get());
  // Four library poses and rest, each at the same surface samples; the rest reference is the
  // mean body, which is T(0, rest).
  const internal::FitModelCache& cache = **first;
  ASSERT_EQ(cache.library.size(), 4u);
  ASSERT_EQ(cache.align.posed.size(), 5u);
  for (const internal::AlignReference& r : cache.align.posed) EXPECT_EQ(r.points.rows(), 2000);
  absl::StatusOr<Vertices> mean = c.model->Synthesize(ShapeParams{}, Pose::Rest(parts()));
  ASSERT_TRUE(mean.ok()) << mean.status();
  EXPECT_LT(MeanVertexDistance(cache.mean_rest, *mean), 1e-9);
  EXPECT_GT(cache.mean_area_m2, 0);
  EXPECT_TRUE(WarmFitCache(*c.model).ok());
  EXPECT_EQ(internal::GetFitModelCache(*c.model)->get(), first->get());

  // Short fits: the alignment searches and the start trials, which use the cache most, run
  // whole; equality does not need converged fits.
  FitOptions o = Options();
  o.max_iterations = 3;
  o.time_limit_s = 3600;  // equal results need fits the clock never cuts (sanitizer builds)
  const testutil::ScanFixture s = Scan(30, 0.3, Synth(2000, 30));
  absl::StatusOr<FitResult> a = Fit(*c.model, s.scan.cloud, o);
  ASSERT_TRUE(a.ok()) << a.status();
  absl::StatusOr<FitResult> b = Fit(*c.model, s.scan.cloud, o);
  ASSERT_TRUE(b.ok()) << b.status();
  ExpectIdentical(*a, *b);
  // A model made from the same data starts with no cache: its first fit builds its own.
  ModelData copy = c.model->data();
  absl::StatusOr<std::shared_ptr<const BodyModel>> cold = BodyModel::Create(std::move(copy));
  ASSERT_TRUE(cold.ok()) << cold.status();
  absl::StatusOr<FitResult> d = Fit(**cold, s.scan.cloud, o);
  ASSERT_TRUE(d.ok()) << d.status();
  ExpectIdentical(*a, *d);
  EXPECT_NE(internal::GetFitModelCache(**cold)->get(), first->get());
}

// Fits on several threads against one model whose cache is still cold: one thread builds it, the
// others wait, and every result equals the result of the same fit run alone.
TEST_F(FitTest, ConcurrentFitsOnOneModelMatchSequentialFits) {
  const PosedCase c = MakePosedCase(*data_, model());
  ASSERT_NE(c.model, nullptr);
  ModelData copy = c.model->data();
  absl::StatusOr<std::shared_ptr<const BodyModel>> shared = BodyModel::Create(std::move(copy));
  ASSERT_TRUE(shared.ok()) << shared.status();
  const std::vector<testutil::ScanFixture> scans = {Scan(31, 0.3, Synth(2000, 31)),
                                                    Scan(32, 0.3, Synth(2000, 32))};
  FitOptions o = Options();
  o.max_iterations = 3;
  o.time_limit_s = 3600;  // equal results need fits the clock never cuts (sanitizer builds)
  std::vector<absl::StatusOr<FitResult>> concurrent(scans.size(), absl::UnknownError("not run"));
  {
    std::vector<std::thread> threads;
    for (size_t k = 0; k < scans.size(); ++k) {
      threads.emplace_back([&, k] { concurrent[k] = Fit(**shared, scans[k].scan.cloud, o); });
    }
    for (std::thread& t : threads) t.join();
  }
  for (size_t k = 0; k < scans.size(); ++k) {
    ASSERT_TRUE(concurrent[k].ok()) << k << ": " << concurrent[k].status();
    absl::StatusOr<FitResult> alone = Fit(*c.model, scans[k].scan.cloud, o);
    ASSERT_TRUE(alone.ok()) << alone.status();
    ExpectIdentical(*concurrent[k], *alone);
  }
}

// The library holds one subject's distinct training poses and their mirror images, nothing near
// the rest pose, nothing twice, and never a test pose.
TEST_F(FitTest, PoseLibraryKeepsDistinctTrainingPosesAndTheirMirrors) {
  const PartTree& tree = model().body().parts;
  const auto part = [&](const char* name) { return tree.Find(name); };
  const auto posed = [&](const char* name, const Eigen::Vector3d& w) {
    Pose p = Pose::Rest(parts());
    p.rotations[part(name)] = w;
    return p;
  };
  const ShapeParams mean;
  DatasetPoses poses;
  const auto add = [&](bool train, int subject, const Pose& p) {
    absl::StatusOr<Vertices> mesh = model().Synthesize(mean, p);
    ASSERT_TRUE(mesh.ok()) << mesh.status();
    PoseRecord r;
    r.subject = subject;
    r.kind = train ? "train" : "heldout_pose";
    r.truth = p;
    (train ? poses.train : poses.test).Append(*mesh);
    (train ? poses.train_records : poses.test_records).push_back(r);
  };
  const Pose arm_up = posed("upperarm.L", Eigen::Vector3d(0, 0, 1.2));
  const Pose arm_up_again = posed("upperarm.L", Eigen::Vector3d(0, 0, 1.1));  // 6° from arm_up
  const Pose leg_forward = posed("thigh.L", Eigen::Vector3d(-1.0, 0, 0));
  const Pose near_rest = posed("thigh.R", Eigen::Vector3d(-0.1, 0, 0));
  const Pose test_pose = posed("upperarm.R", Eigen::Vector3d(0, 1.3, 0));  // swung forward
  add(true, 1, Pose::Rest(parts()));
  add(true, 1, arm_up);
  add(true, 1, arm_up_again);
  add(true, 1, leg_forward);
  add(true, 1, near_rest);
  add(true, 2, test_pose);  // another subject's poses are not read
  add(false, 1, test_pose);
  const internal::PoseLibrary library = internal::BuildPoseLibrary(model().body(), poses);
  ModelData d = *data_;
  d.pose_library = library;
  const std::vector<Pose> kept = internal::LibraryPoses(d);
  // arm_up, its mirror (the right arm up), leg_forward and its mirror; each estimated per part by
  // Procrustes from its mesh, which the toy's blended deformation makes a few degrees off.
  ASSERT_EQ(kept.size(), 4u);
  const auto nearest = [&](const Pose& p) {
    double best = std::numeric_limits<double>::infinity();
    for (const Pose& k : kept) best = std::min(best, internal::PoseDifference(tree, p, k));
    return best;
  };
  EXPECT_LT(nearest(arm_up), 0.2);
  EXPECT_LT(nearest(MirrorPose(tree, arm_up)), 0.2);
  EXPECT_LT(nearest(leg_forward), 0.2);
  EXPECT_LT(nearest(MirrorPose(tree, leg_forward)), 0.2);
  EXPECT_GT(nearest(test_pose), 0.8);
  EXPECT_GT(nearest(Pose::Rest(parts())), internal::kLibraryMinDifferenceRad);

  // The same rows as the model fits their meshes: the meshes are the model's own, so the refit
  // finds their poses, closer than Procrustes, and a mirrored row takes its original's refit.
  int refitted = -1;
  d.pose_library_fitted = internal::RefitPoseLibrary(model().body(), poses, model(), 2, &refitted);
  ASSERT_EQ(d.pose_library_fitted.rows(), library.rows());
  EXPECT_EQ(refitted, library.rows());
  const std::vector<Pose> fitted = internal::LibraryPoses(d, /*fitted=*/true);
  ASSERT_EQ(fitted.size(), kept.size());
  const Pose truths[] = {arm_up, MirrorPose(tree, arm_up), leg_forward,
                         MirrorPose(tree, leg_forward)};
  for (size_t k = 0; k < kept.size(); ++k) {
    const Pose* truth = &truths[0];
    for (const Pose& t : truths) {
      if (internal::PoseDifference(tree, kept[k], t) <
          internal::PoseDifference(tree, kept[k], *truth))
        truth = &t;
    }
    const double procrustes_rad = internal::PoseDifference(tree, kept[k], *truth);
    const double fitted_rad = internal::PoseDifference(tree, fitted[k], *truth);
    EXPECT_LT(fitted_rad, procrustes_rad) << "row " << k;
    EXPECT_LT(fitted_rad, 0.05) << "row " << k;
  }
  EXPECT_LT(internal::PoseDifference(tree, fitted[1], MirrorPose(tree, fitted[0])), 1e-9);
}

TEST_F(FitTest, AlignsARotatedMillimetreScanAndReturnsTheMeshInItsFrame) {
  ScanSynthOptions synth = Synth(4000, 5);
  synth.random_rotation = true;
  synth.units_per_metre = 1000;
  synth.translation = Eigen::Vector3d(500, -200, 3000);
  const testutil::ScanFixture s = Scan(5, 0.2, synth);
  absl::StatusOr<FitResult> r = Fit(model(), s.scan.cloud, Options());
  ASSERT_TRUE(r.ok()) << r.status();
  EXPECT_EQ(r->summary.units_used, Units::kMillimetres);
  EXPECT_DOUBLE_EQ(r->summary.scale, 0.001);
  const double m_abs_mm = MeanVertexDistance(r->mesh, s.truth_scan);  // scan units: mm
  EXPECT_LT(m_abs_mm, 8.0) << r->summary.message;
  // The alignment maps the scan's up direction onto the model's.
  const Eigen::Vector3d up_scan = s.scan.rotation * Eigen::Vector3d::UnitY();
  EXPECT_GT((r->summary.rotation * up_scan).dot(Eigen::Vector3d::UnitY()), 0.9);
}

TEST_F(FitTest, FitsAScanInCentimetresWithAGivenUpAxis) {
  ScanSynthOptions synth = Synth(3000, 6);
  synth.rotation =
      Eigen::AngleAxisd(M_PI / 2, Eigen::Vector3d::UnitX()).toRotationMatrix();  // y -> z
  synth.units_per_metre = 100;
  const testutil::ScanFixture s = Scan(6, 0.2, synth);
  FitOptions o = Options();
  o.up_axis = UpAxis::kZ;
  o.units = Units::kCentimetres;
  absl::StatusOr<FitResult> r = Fit(model(), s.scan.cloud, o);
  ASSERT_TRUE(r.ok()) << r.status();
  EXPECT_EQ(r->summary.up_axis_used, UpAxis::kZ);
  EXPECT_LT(MeanVertexDistance(r->mesh, s.truth_scan), 0.8);  // cm
}

TEST_F(FitTest, FitsASingleViewPartialScan) {
  ScanSynthOptions synth = Synth(3000, 7);
  synth.partial = true;
  synth.view_direction = Eigen::Vector3d(0.3, 0, 1);
  const testutil::ScanFixture s = Scan(7, 0.2, synth);
  FitOptions o = Options();
  o.partial = true;
  absl::StatusOr<FitResult> r = Fit(model(), s.scan.cloud, o);
  ASSERT_TRUE(r.ok()) << r.status();
  // The back is unseen: its shape comes from the prior and the stitching alone.
  EXPECT_LT(MeanVertexDistance(r->mesh, s.truth_scan), 0.02) << r->summary.message;
  EXPECT_EQ(r->summary.model_to_scan.mean_mm, -1);
  EXPECT_GT(r->summary.scan_to_model.mean_mm, 0);
}

TEST_F(FitTest, IgnoresOutliers) {
  ScanSynthOptions synth = Synth(4000, 8);
  synth.outlier_fraction = 0.1;
  const testutil::ScanFixture s = Scan(8, 0.2, synth);
  absl::StatusOr<FitResult> r = Fit(model(), s.scan.cloud, Options());
  ASSERT_TRUE(r.ok()) << r.status();
  EXPECT_LT(MeanVertexDistance(r->mesh, s.truth_scan), 0.008) << r->summary.message;
  EXPECT_GT(r->summary.outlier_fraction, 0.02);
  EXPECT_LT(r->summary.outlier_fraction, 0.12);
}

TEST_F(FitTest, ReturnsTheRegistrationWhenAsked) {
  // (Seed 9 of this scan is the toy's known failure: its boxes are front-back symmetric but for
  // the feet, and the alignment picks the body facing backwards.)
  const testutil::ScanFixture s = Scan(12, 0.2, Synth(4000, 12));
  FitOptions o = Options();
  o.return_registration = true;
  absl::StatusOr<FitResult> r = Fit(model(), s.scan.cloud, o);
  ASSERT_TRUE(r.ok()) << r.status();
  ASSERT_EQ(r->registration.rows(), model().num_vertices());
  EXPECT_LT(MeanVertexDistance(r->registration, s.truth_scan), 0.006);
  // V follows the scan at least as closely as the model mesh does.
  EXPECT_LT(MeanVertexDistance(r->registration, s.truth_scan),
            MeanVertexDistance(r->mesh, s.truth_scan) + 0.0005);
  EXPECT_EQ(r->summary.stages.back().stage, "registration");
}

TEST_F(FitTest, SymmetricModeGivesASymmetricNeutralBodyAndFreeModeFollowsAsymmetry) {
  const testutil::ScanFixture s = Scan(10, 0.15, Synth(4000, 10), /*asym=*/2);
  FitOptions o = Options();
  absl::StatusOr<FitResult> sym = Fit(model(), s.scan.cloud, o);
  ASSERT_TRUE(sym.ok()) << sym.status();
  EXPECT_LT(SymmetryError(sym->neutral, model().body().vertex_mirror), 1e-4);
  EXPECT_EQ(sym->shape.asym_coefficients.size(), 0);
  o.symmetry = SymmetryMode::kFree;
  absl::StatusOr<FitResult> free = Fit(model(), s.scan.cloud, o);
  ASSERT_TRUE(free.ok()) << free.status();
  ASSERT_EQ(free->shape.asym_coefficients.size(), 2);
  EXPECT_NEAR(
      free->shape.asym_coefficients[0], s.shape.asym_coefficients[0],
      0.5 * std::abs(s.shape.asym_coefficients[0]) + 0.2 * std::sqrt(data_->asym_variances[0]));
}

TEST_F(FitTest, CancellationStopsWithinOneIteration) {
  const testutil::ScanFixture s = Scan(12, 0.2, Synth(3000, 12));
  FitOptions o = Options();
  std::atomic<int> iterations{0};
  std::atomic<bool> stop{false};
  int at_stop = -1;
  o.progress = [&](const FitProgress& p) {
    ++iterations;
    if (p.stage == "coarse" && p.iteration == 2) {
      stop = true;
      at_stop = iterations;
    }
  };
  o.should_stop = [&] { return stop.load(); };
  absl::StatusOr<FitResult> r = Fit(model(), s.scan.cloud, o);
  ASSERT_TRUE(r.ok()) << r.status();
  EXPECT_EQ(r->summary.termination, FitSummary::Termination::kCancelled);
  EXPECT_LE(iterations.load(), at_stop + 1);
  EXPECT_EQ(r->mesh.rows(), model().num_vertices());  // the best result so far
}

TEST_F(FitTest, CancelledBeforeStartingStillReturnsAResult) {
  const testutil::ScanFixture s = Scan(13, 0.2, Synth(2000, 13));
  FitOptions o = Options();
  o.should_stop = [] { return true; };
  absl::StatusOr<FitResult> r = Fit(model(), s.scan.cloud, o);
  ASSERT_TRUE(r.ok()) << r.status();
  EXPECT_EQ(r->summary.termination, FitSummary::Termination::kCancelled);
  EXPECT_EQ(r->mesh.rows(), model().num_vertices());
}

TEST_F(FitTest, TimeLimitAndIterationLimit) {
  const testutil::ScanFixture s = Scan(14, 0.2, Synth(3000, 14));
  FitOptions o = Options();
  o.time_limit_s = 0.02;
  absl::StatusOr<FitResult> r = Fit(model(), s.scan.cloud, o);
  ASSERT_TRUE(r.ok()) << r.status();
  EXPECT_EQ(r->summary.termination, FitSummary::Termination::kTimeLimit);
  EXPECT_LT(r->summary.seconds, 1.0);

  o = Options();
  o.max_iterations = 2;
  r = Fit(model(), s.scan.cloud, o);
  ASSERT_TRUE(r.ok()) << r.status();
  EXPECT_EQ(r->summary.termination, FitSummary::Termination::kIterationLimit);
  // The alignment's and the wrist search's counts are of candidates tried, not of iterations.
  int total = 0;
  for (const StageTiming& st : r->summary.stages) {
    if (st.stage != "align" && st.stage != "wrists") total += st.iterations;
  }
  EXPECT_EQ(total, 2);
}

TEST_F(FitTest, RejectsBadClouds) {
  const auto code = [&](const PointCloud& c, const FitOptions& o) {
    absl::StatusOr<FitResult> r = Fit(model(), c, o);
    return r.status().code();
  };
  const FitOptions o = Options();
  const auto invalid = absl::StatusCode::kInvalidArgument;
  PointCloud empty;
  EXPECT_EQ(code(empty, o), invalid);

  const testutil::ScanFixture s = Scan(15, 0.1, Synth(2000, 15));
  PointCloud tiny;
  tiny.points = s.scan.cloud.points.topRows(10);
  EXPECT_EQ(code(tiny, o), invalid);

  PointCloud nan = s.scan.cloud;
  nan.points(17, 1) = std::nan("");
  absl::Status st = Fit(model(), nan, o).status();
  EXPECT_EQ(st.code(), invalid);
  EXPECT_NE(st.message().find("17"), std::string::npos) << st;
  PointCloud inf = s.scan.cloud;
  inf.points(3, 0) = std::numeric_limits<double>::infinity();
  EXPECT_EQ(code(inf, o), invalid);

  PointCloud same;
  same.points = Vertices::Constant(500, 3, 0.7);
  st = Fit(model(), same, o).status();
  EXPECT_EQ(st.code(), invalid);
  EXPECT_NE(st.message().find("identical"), std::string::npos) << st;

  PointCloud line;
  line.points.resize(500, 3);
  for (int i = 0; i < 500; ++i) line.points.row(i) = Eigen::RowVector3d(0.1, 1, 2) * (i / 300.0);
  st = Fit(model(), line, o).status();
  EXPECT_EQ(st.code(), invalid);
  EXPECT_NE(st.message().find("collinear"), std::string::npos) << st;

  PointCloud plane = s.scan.cloud;
  plane.points.col(2).setConstant(0.3);
  EXPECT_EQ(code(plane, o), invalid);

  PointCloud small = s.scan.cloud;
  small.points *= 0.02 / 1.7;  // a 2 cm body
  EXPECT_EQ(code(small, o), invalid);
  PointCloud huge = s.scan.cloud;
  huge.points *= 200.0 / 1.7;  // 200 m in metres
  FitOptions metres = o;
  metres.units = Units::kMetres;
  st = Fit(model(), huge, metres).status();
  EXPECT_EQ(st.code(), invalid);
  EXPECT_NE(st.message().find("units"), std::string::npos) << st;
  huge.points *= 1000;  // 200 km: nothing makes it a body
  EXPECT_EQ(code(huge, o), invalid);

  PointCloud normals = s.scan.cloud;
  normals.normals = Vertices::Zero(5, 3);
  EXPECT_EQ(code(normals, o), invalid);

  FitOptions few = o;
  few.max_points = 100;
  EXPECT_EQ(code(s.scan.cloud, few), absl::StatusCode::kResourceExhausted);
}

TEST_F(FitTest, RejectsBadOptions) {
  const testutil::ScanFixture s = Scan(16, 0.1, Synth(1000, 16));
  const auto code = [&](const FitOptions& o) {
    return Fit(model(), s.scan.cloud, o).status().code();
  };
  FitOptions o = Options();
  o.shape_components = 99;
  EXPECT_EQ(code(o), absl::StatusCode::kInvalidArgument);
  o = Options();
  o.max_iterations = 0;
  EXPECT_EQ(code(o), absl::StatusCode::kInvalidArgument);
  o = Options();
  o.time_limit_s = -1;
  EXPECT_EQ(code(o), absl::StatusCode::kInvalidArgument);
  o = Options();
  o.robust_loss_scale_m = 0;
  EXPECT_EQ(code(o), absl::StatusCode::kInvalidArgument);
  o = Options();
  o.num_threads = 0;
  EXPECT_EQ(code(o), absl::StatusCode::kInvalidArgument);
  o = Options();
  o.shape_displacement_steps = 0;
  EXPECT_EQ(code(o), absl::StatusCode::kInvalidArgument);
  EXPECT_NE(o.Validate(model()).message().find("shape_displacement_steps"), std::string::npos);
  absl::Status named = [&] {
    FitOptions bad = Options();
    bad.time_limit_s = std::nan("");
    return bad.Validate(model());
  }();
  EXPECT_NE(named.message().find("time_limit_s"), std::string::npos);
}

TEST(FitOptionsTest, NamesAndParsersRoundTrip) {
  for (SymmetryMode m : {SymmetryMode::kSymmetric, SymmetryMode::kLearned, SymmetryMode::kFree}) {
    EXPECT_EQ(*ParseSymmetryMode(SymmetryModeName(m)), m);
  }
  for (Units u : {Units::kAuto, Units::kMetres, Units::kMillimetres, Units::kCentimetres}) {
    EXPECT_EQ(*ParseUnits(UnitsName(u)), u);
  }
  for (UpAxis a : {UpAxis::kAuto, UpAxis::kX, UpAxis::kY, UpAxis::kZ, UpAxis::kMinusX,
                   UpAxis::kMinusY, UpAxis::kMinusZ}) {
    EXPECT_EQ(*ParseUpAxis(UpAxisName(a)), a);
  }
  EXPECT_FALSE(ParseSymmetryMode("mirror").ok());
  EXPECT_FALSE(ParseUnits("inch").ok());
  EXPECT_FALSE(ParseUpAxis("w").ok());
  EXPECT_STREQ(TerminationName(FitSummary::Termination::kTimeLimit), "time_limit");
}

// --- Internal pieces.

// The toy model as the limb-search tests give it to the searches: the body in a start pose (its
// mesh, its part layout and the pivots on the mesh, the rest joints where a part has no pivot
// ring), a scan sampled from it in a target pose (4000 points, 2 mm noise) with its rows in a
// fixed shuffled order, and the search inputs over these. The inputs point into the scene, so it
// is neither copied nor moved.
struct LimbScene {
  LimbScene() = default;
  LimbScene(const LimbScene&) = delete;
  LimbScene& operator=(const LimbScene&) = delete;

  void MakeModel() {
    absl::StatusOr<std::shared_ptr<const BodyModel>> made =
        BodyModel::Create(testutil::MakeToyModelData(2, 5));
    ASSERT_TRUE(made.ok()) << made.status();
    model = *std::move(made);
  }
  // After MakeModel.
  void Place(const Pose& start_pose, const Pose& target_pose) {
    const BodyTemplate& body = model->body();
    absl::StatusOr<Vertices> start_mesh = model->Synthesize(ShapeParams{}, start_pose);
    absl::StatusOr<Vertices> target = model->Synthesize(ShapeParams{}, target_pose);
    ASSERT_TRUE(start_mesh.ok() && target.ok());
    start = *std::move(start_mesh);
    scan = testutil::SampleSurface(*target, body.faces, 4000, 0.002, 3);
    order.resize(scan.rows());
    std::iota(order.begin(), order.end(), 0);
    std::shuffle(order.begin(), order.end(), std::mt19937(4));
    layout = internal::MakePartLayout(body);
    pivots = internal::PartPivots(layout, start, body.joints);
    in.tree = &body.parts;
    in.vertex_part = &layout.vertex_part;
    in.mesh = &start;
    in.pivots = &pivots;
    in.scan = &scan;
    in.scan_order = &order;
  }

  std::shared_ptr<const BodyModel> model;
  Vertices start, scan;
  std::vector<int> order;
  internal::PartLayout layout;
  Vertices pivots;
  internal::LimbSearchInputs in;
};

TEST(LimbSearchTest, OrderFollowsEveryChainFromTheTorsoOutwards) {
  const PartTree tree = DefaultPartTree();
  std::vector<std::string> names;
  for (int b : internal::LimbSearchOrder(tree)) names.push_back(tree.names[b]);
  EXPECT_EQ(names,
            (std::vector<std::string>{"neck", "upperarm.L", "forearm.L", "upperarm.R", "forearm.R",
                                      "thigh.L", "shin.L", "thigh.R", "shin.R"}));
}

TEST(LimbSearchTest, SphereDirectionsAreUnitAndSpread) {
  const std::vector<Eigen::Vector3d> dirs = internal::SphereDirections(48);
  ASSERT_EQ(dirs.size(), 48u);
  Eigen::Vector3d sum = Eigen::Vector3d::Zero();
  for (const Eigen::Vector3d& d : dirs) {
    EXPECT_NEAR(d.norm(), 1.0, 1e-12);
    sum += d;
  }
  EXPECT_LT(sum.norm() / 48, 0.05);
  // Every direction of the sphere is within ~20° of a candidate.
  for (const Eigen::Vector3d& q : internal::SphereDirections(500)) {
    double best = -1;
    for (const Eigen::Vector3d& d : dirs) best = std::max(best, d.dot(q));
    EXPECT_GT(best, std::cos(22 * M_PI / 180));
  }
}

TEST(LimbSearchTest, SwingsARaisedArmAndABentLegIntoPlace) {
  LimbScene scene;
  ASSERT_NO_FATAL_FAILURE(scene.MakeModel());
  const BodyTemplate& body = scene.model->body();
  const int nb = body.num_parts();
  const int arm = 5, thigh = 11;  // upperarm.L, thigh.L
  ASSERT_EQ(body.parts.names[arm], "upperarm.L");
  ASSERT_EQ(body.parts.names[thigh], "thigh.L");
  Pose posed = Pose::Rest(nb);
  posed.rotations[arm] = Eigen::Vector3d(0, 0.3, 1.4);
  posed.rotations[thigh] = Eigen::Vector3d(-1.3, 0, 0.2);
  ASSERT_NO_FATAL_FAILURE(scene.Place(Pose::Rest(nb), posed));
  const Vertices& pivots = scene.pivots;
  const internal::LimbSearchResult found = internal::SearchLimbs(scene.in);
  EXPECT_GE(found.parts_moved, 2);
  EXPECT_GT(found.candidates, 9 * 48);
  const std::vector<Eigen::Matrix3d> truth = WorldRotations(body.parts, posed);
  for (const int b : {arm, arm + 1, thigh, thigh + 1}) {
    // Directions from the joint to the child's joint agree within the search's resolution.
    const int child = b + 1;
    const Eigen::Vector3d u = (pivots.row(child) - pivots.row(b)).transpose().normalized();
    const double cos_angle = (found.world_delta[b] * u).dot(truth[b] * u);
    EXPECT_GT(cos_angle, std::cos(15 * M_PI / 180)) << body.parts.names[b];
  }
  // Parts that were in place stay there.
  for (const char* name : {"upperarm.R", "thigh.R"}) {
    const int b = body.parts.Find(name);
    ASSERT_GE(b, 0) << name;
    EXPECT_LT(MatrixToAxisAngle(found.world_delta[b]).norm(), 0.15) << name;
  }
}

TEST(LimbSearchTest, ChainSearchLaysAFoldedArmOntoAStraightOne) {
  LimbScene scene;
  ASSERT_NO_FATAL_FAILURE(scene.MakeModel());
  const BodyTemplate& body = scene.model->body();
  const int nb = body.num_parts();
  const int arm = 5, forearm = 6, hand = 7;
  ASSERT_EQ(body.parts.names[forearm], "forearm.L");
  // The body starts with the forearm folded back onto the upper arm; the scan's arm is raised
  // and straight.
  Pose folded = Pose::Rest(nb);
  folded.rotations[forearm] = Eigen::Vector3d(0, 0, 2.6);
  Pose straight = Pose::Rest(nb);
  straight.rotations[arm] = Eigen::Vector3d(0, 0.3, 1.4);
  ASSERT_NO_FATAL_FAILURE(scene.Place(folded, straight));
  // The pivots of parts without a pivot ring at the folded pose's joints, as the fit takes them.
  const std::vector<Eigen::Isometry3d> motion = PartTransforms(body.parts, body.joints, folded);
  Vertices fallback(nb, 3);
  for (int b = 0; b < nb; ++b)
    fallback.row(b) = (motion[b] * body.joints.row(b).transpose()).transpose();
  scene.pivots = internal::PartPivots(scene.layout, scene.start, fallback);
  scene.in.chains = true;
  const internal::LimbSearchResult found = internal::SearchLimbs(scene.in);
  // Directions from each joint to the next, in the rest frame, carried by the world rotations.
  const Vertices rest_pivots = internal::PartPivots(
      scene.layout, *scene.model->Synthesize(ShapeParams{}, Pose::Rest(nb)), body.joints);
  const std::vector<Eigen::Matrix3d> start_world = WorldRotations(body.parts, folded);
  const std::vector<Eigen::Matrix3d> truth_world = WorldRotations(body.parts, straight);
  for (const auto& [b, child] : {std::pair{arm, forearm}, std::pair{forearm, hand}}) {
    const Eigen::Vector3d u =
        (rest_pivots.row(child) - rest_pivots.row(b)).transpose().normalized();
    const double cos_angle = (found.world_delta[b] * start_world[b] * u).dot(truth_world[b] * u);
    EXPECT_GT(cos_angle, std::cos(20 * M_PI / 180)) << body.parts.names[b];
  }
}

TEST(LimbSearchTest, TransplantTopsAreTheArmsAndLegs) {
  const PartTree tree = DefaultPartTree();
  std::vector<std::string> names;
  for (int b : internal::LimbChainTops(tree)) names.push_back(tree.names[b]);
  EXPECT_EQ(names, (std::vector<std::string>{"upperarm.L", "upperarm.R", "thigh.L", "thigh.R"}));
}

// The scan's left arm and left leg are both bent, each as in a different candidate pose (whose
// other limbs are wrong): each limb takes its own candidate's joint rotations, the limbs that are
// in place stay there. A free swing of the parts does not bend the limbs this way.
TEST(LimbSearchTest, TransplantGivesEachLimbTheCandidateThatFitsIt) {
  LimbScene scene;
  ASSERT_NO_FATAL_FAILURE(scene.MakeModel());
  const BodyTemplate& body = scene.model->body();
  const int nb = body.num_parts();
  const int arm = 5, forearm = 6, thigh = 11, shin = 12;
  ASSERT_EQ(body.parts.names[forearm], "forearm.L");
  ASSERT_EQ(body.parts.names[shin], "shin.L");
  Pose posed = Pose::Rest(nb);
  posed.rotations[arm] = Eigen::Vector3d(0, 0.3, 1.2);
  posed.rotations[forearm] = Eigen::Vector3d(0, -1.5, 0);
  posed.rotations[thigh] = Eigen::Vector3d(-1.4, 0, 0.1);
  posed.rotations[shin] = Eigen::Vector3d(1.5, 0, 0);
  // Candidates: the arm's candidate has the left leg and right arm wrong, the leg's the left arm
  // and right leg; a third is wrong everywhere.
  Pose arm_pose = Pose::Rest(nb), leg_pose = Pose::Rest(nb), wrong = Pose::Rest(nb);
  arm_pose.rotations[arm] = posed.rotations[arm];
  arm_pose.rotations[forearm] = posed.rotations[forearm];
  arm_pose.rotations[thigh] = Eigen::Vector3d(0.8, 0, 0);
  ASSERT_EQ(body.parts.names[8], "upperarm.R");
  ASSERT_EQ(body.parts.names[14], "thigh.R");
  arm_pose.rotations[8] = Eigen::Vector3d(0, 0, 1.0);  // upperarm.R
  leg_pose.rotations[thigh] = posed.rotations[thigh];
  leg_pose.rotations[shin] = posed.rotations[shin];
  leg_pose.rotations[arm] = Eigen::Vector3d(0, 0, -1.0);
  leg_pose.rotations[14] = Eigen::Vector3d(-1.0, 0, 0);  // thigh.R
  wrong.rotations[arm] = Eigen::Vector3d(0, 1.2, 0);
  wrong.rotations[thigh] = Eigen::Vector3d(0, 0, 0.9);
  std::vector<std::vector<Eigen::Matrix3d>> locals;
  for (const Pose* p : {&wrong, &arm_pose, &leg_pose}) {
    std::vector<Eigen::Matrix3d> local(nb);
    for (int b = 0; b < nb; ++b) local[b] = AxisAngleToMatrix(p->rotations[b]);
    locals.push_back(local);
  }
  ASSERT_NO_FATAL_FAILURE(scene.Place(Pose::Rest(nb), posed));
  const std::vector<Eigen::Matrix3d> world = WorldRotations(body.parts, Pose::Rest(nb));

  internal::LimbTransplantInputs t;
  t.search = &scene.in;
  t.world = &world;
  t.locals = &locals;
  const internal::LimbSearchResult found = internal::TransplantLimbs(t);
  EXPECT_EQ(found.parts_moved, 6);     // the left arm's and the left leg's three parts
  EXPECT_GT(found.candidates, 4 * 3);  // at least staying and the three candidates, per limb
  const std::vector<Eigen::Matrix3d> truth = WorldRotations(body.parts, posed);
  for (const int b : {arm, forearm, arm + 2, thigh, shin, thigh + 2}) {
    EXPECT_LT(MatrixToAxisAngle(truth[b].transpose() * found.world_delta[b]).norm(), 1e-9)
        << body.parts.names[b];
  }
  for (const char* name : {"upperarm.R", "hand.R", "thigh.R", "foot.R", "head", "chest"}) {
    const int b = body.parts.Find(name);
    ASSERT_GE(b, 0) << name;
    EXPECT_TRUE(found.world_delta[b].isIdentity(0)) << name;
  }

  // Scored against a scan in the rest pose, nothing moves.
  const Vertices rest_scan = testutil::SampleSurface(scene.start, body.faces, 4000, 0.002, 3);
  scene.in.scan = &rest_scan;
  EXPECT_EQ(internal::TransplantLimbs(t).parts_moved, 0);
}

TEST(FitMeshTest, ClosestPointOnTriangleRegions) {
  const Eigen::Vector3d a(0, 0, 0), b(1, 0, 0), c(0, 1, 0);
  Eigen::Vector3d bary;
  EXPECT_TRUE(internal::ClosestPointOnTriangle(Eigen::Vector3d(0.2, 0.3, 0.5), a, b, c, &bary)
                  .isApprox(Eigen::Vector3d(0.2, 0.3, 0)));
  EXPECT_TRUE(bary.isApprox(Eigen::Vector3d(0.5, 0.2, 0.3)));
  EXPECT_TRUE(
      internal::ClosestPointOnTriangle(Eigen::Vector3d(-1, -1, 0), a, b, c, &bary).isApprox(a));
  EXPECT_TRUE(internal::ClosestPointOnTriangle(Eigen::Vector3d(1, 1, 0), a, b, c, &bary)
                  .isApprox(Eigen::Vector3d(0.5, 0.5, 0)));
  EXPECT_TRUE(internal::ClosestPointOnTriangle(Eigen::Vector3d(0.5, -2, 1), a, b, c, &bary)
                  .isApprox(Eigen::Vector3d(0.5, 0, 0)));
}

TEST(CorrespondenceTest, NearestMatchesBruteForce) {
  std::mt19937 rng(4);
  std::uniform_real_distribution<double> u(-1, 1);
  Vertices pts(500, 3), q(200, 3);
  for (int i = 0; i < pts.rows(); ++i) pts.row(i) << u(rng), u(rng), u(rng);
  for (int i = 0; i < q.rows(); ++i) q.row(i) << u(rng), u(rng), u(rng);
  internal::PointIndex index;
  ASSERT_TRUE(index.Build(pts).ok());
  EXPECT_FALSE(internal::PointIndex().Build(Vertices(0, 3)).ok());
  std::vector<int> idx;
  std::vector<double> d2;
  index.Nearest(q, nullptr, 2, &idx, &d2);
  for (int i = 0; i < q.rows(); ++i) {
    Eigen::Index best = 0;
    const double bd = (pts.rowwise() - q.row(i)).rowwise().squaredNorm().minCoeff(&best);
    EXPECT_NEAR(d2[i], bd, 1e-9);
  }
}

// A moved index (the fit's scan in each start's placement, sharing the tree built in metres)
// answers as a tree built over the moved points: the same nearest rows and distances for Nearest,
// NearestFrom and KNearest, also moved twice, and after its base is built again over other points.
TEST(CorrespondenceTest, AMovedIndexAnswersAsOneBuiltOverTheMovedPoints) {
  std::mt19937 rng(8);
  std::uniform_real_distribution<double> u(-1, 1);
  Vertices pts(800, 3), q(300, 3);
  for (int i = 0; i < pts.rows(); ++i) pts.row(i) << u(rng), 2 * u(rng), 0.4 * u(rng);
  for (int i = 0; i < q.rows(); ++i) q.row(i) << 2 * u(rng), 2 * u(rng), 2 * u(rng);
  const Eigen::Matrix3d R1 =
      Eigen::AngleAxisd(0.7, Eigen::Vector3d(1, 2, -1).normalized()).matrix();
  const Eigen::Matrix3d R2 =
      Eigen::AngleAxisd(-2.1, Eigen::Vector3d(0, 1, 3).normalized()).matrix();
  const Eigen::Vector3d t1(0.3, -1.2, 0.5), t2(-0.4, 0.1, 2.0);
  // x -> R^T (x - t): once by (R1, t1), then by (R2, t2).
  const Vertices once = (pts.rowwise() - t1.transpose()) * R1;
  const Vertices twice = (once.rowwise() - t2.transpose()) * R2;
  internal::PointIndex base, direct_once, direct_twice;
  ASSERT_TRUE(base.Build(pts).ok());
  ASSERT_TRUE(direct_once.Build(once).ok());
  ASSERT_TRUE(direct_twice.Build(twice).ok());
  const std::unique_ptr<internal::PointIndex> moved = internal::PointIndex::Moved(base, R1, t1);
  const std::unique_ptr<internal::PointIndex> moved_twice =
      internal::PointIndex::Moved(*moved, R2, t2);
  // Building the base again over other points leaves the moved indices with the first tree.
  ASSERT_TRUE(base.Build(q).ok());
  const std::vector<int> which = {4, 0, 299, 17};
  std::vector<int> hints(which.size(), 11);
  for (const auto& [index, direct] :
       {std::pair{moved.get(), &direct_once}, std::pair{moved_twice.get(), &direct_twice}}) {
    EXPECT_EQ(index->size(), 800);
    std::vector<int> a, b;
    std::vector<double> da, db;
    index->Nearest(q, nullptr, 1, &a, &da);
    direct->Nearest(q, nullptr, 1, &b, &db);
    EXPECT_EQ(a, b);
    for (size_t i = 0; i < a.size(); ++i) EXPECT_NEAR(da[i], db[i], 1e-12) << i;
    index->NearestFrom(q, &which, hints, 1, &a, &da);
    direct->NearestFrom(q, &which, hints, 1, &b, &db);
    EXPECT_EQ(a, b);
    for (size_t i = 0; i < a.size(); ++i) EXPECT_NEAR(da[i], db[i], 1e-12) << i;
    index->KNearest(q, &which, 5, 1, &a, &da);
    direct->KNearest(q, &which, 5, 1, &b, &db);
    EXPECT_EQ(a, b);
    for (size_t i = 0; i < a.size(); ++i) EXPECT_NEAR(da[i], db[i], 1e-12) << i;
  }
}

// A search started from a guess finds what Nearest finds, whatever the guess (good, bad, none,
// out of range), on 1 and 2 threads. Approximate searches stay within their factor of the nearest
// distance; a search bounded by a distance finds the points within it and no others.
TEST(CorrespondenceTest, NearestFromAGuessFindsTheNearest) {
  std::mt19937 rng(6);
  std::uniform_real_distribution<double> u(-1, 1);
  Vertices pts(2000, 3), q(1200, 3);
  for (int i = 0; i < pts.rows(); ++i) pts.row(i) << u(rng), u(rng), 0.3 * u(rng);
  // Queries near the points and far off them (up to 3 units away).
  for (int i = 0; i < q.rows(); ++i) q.row(i) << 3 * u(rng), 3 * u(rng), 3 * u(rng);
  internal::PointIndex index;
  ASSERT_TRUE(index.Build(pts).ok());
  std::vector<int> exact;
  std::vector<double> exact_d2;
  index.Nearest(q, nullptr, 1, &exact, &exact_d2);
  std::vector<int> hints(q.rows());
  for (int i = 0; i < q.rows(); ++i) {
    switch (i % 5) {
      case 0:
        hints[i] = exact[i];
        break;  // the answer
      case 1:
        hints[i] = static_cast<int>(rng() % pts.rows());
        break;  // anywhere
      case 2:
        hints[i] = -1;
        break;  // none
      case 3:
        hints[i] = static_cast<int>(pts.rows()) + 5;
        break;  // not in the index
      default:
        hints[i] = (exact[i] + 1) % static_cast<int>(pts.rows());  // a neighbour's
    }
  }
  for (int threads : {1, 2}) {
    std::vector<int> idx;
    std::vector<double> d2;
    index.NearestFrom(q, nullptr, hints, threads, &idx, &d2);
    ASSERT_EQ(idx.size(), exact.size());
    for (int i = 0; i < q.rows(); ++i) {
      EXPECT_EQ(idx[i], exact[i]) << i;
      EXPECT_EQ(d2[i], exact_d2[i]) << i;
    }
  }
  // A subset of the rows, fewer hints than queries (the rest have none).
  const std::vector<int> which = {7, 3, 1100};
  std::vector<int> idx;
  std::vector<double> d2;
  index.NearestFrom(q, &which, {hints[7]}, 1, &idx, &d2);
  ASSERT_EQ(idx.size(), which.size());
  for (size_t i = 0; i < which.size(); ++i) EXPECT_EQ(idx[i], exact[which[i]]);

  int farther = 0;
  index.NearestFrom(q, nullptr, hints, 1, &idx, &d2, /*approximation=*/3);
  for (int i = 0; i < q.rows(); ++i) {
    ASSERT_GE(idx[i], 0);
    EXPECT_LE(d2[i], 4 * exact_d2[i] * (1 + 1e-5) + 1e-12) << i;
    EXPECT_NEAR(d2[i], (pts.row(idx[i]) - q.row(i)).squaredNorm(), 1e-12);
    farther += d2[i] > exact_d2[i];
  }
  EXPECT_GT(farther, 0);  // else the approximation was not used

  const double radius = 0.25;
  int within = 0;
  index.NearestFrom(q, nullptr, hints, 2, &idx, &d2, 0, radius);
  for (int i = 0; i < q.rows(); ++i) {
    if (exact_d2[i] <= radius * radius) {
      ++within;
      EXPECT_EQ(idx[i], exact[i]) << i;
      EXPECT_EQ(d2[i], exact_d2[i]) << i;
    } else if (exact_d2[i] > 1.01 * radius * radius) {
      EXPECT_EQ(idx[i], -1) << i;
      EXPECT_TRUE(std::isinf(d2[i])) << i;
    }
  }
  EXPECT_GT(within, 20);
  EXPECT_LT(within, q.rows() - 20);
}

TEST(VertexSolverTest, ReproducesAMeshFromItsEdgesAndAnAnchor) {
  const BodyTemplate body = testutil::MakeToyTemplate();
  Vertices mesh = body.vertices;
  for (int i = 0; i < mesh.rows(); ++i) mesh(i, 0) *= 1.0 + 0.1 * mesh(i, 1);  // any deformation
  internal::EdgeMatrix edges(body.num_faces(), 6);
  for (int f = 0; f < body.num_faces(); ++f) {
    edges.block<1, 3>(f, 0) = mesh.row(body.faces(f, 1)) - mesh.row(body.faces(f, 0));
    edges.block<1, 3>(f, 3) = mesh.row(body.faces(f, 2)) - mesh.row(body.faces(f, 0));
  }
  internal::VertexSolver solver(body.faces, body.num_vertices());
  internal::PointConstraint anchor;
  anchor.face = 0;
  anchor.bary = Eigen::Vector3d(0.2, 0.3, 0.5);
  anchor.target = anchor.bary[0] * mesh.row(body.faces(0, 0)).transpose() +
                  anchor.bary[1] * mesh.row(body.faces(0, 1)).transpose() +
                  anchor.bary[2] * mesh.row(body.faces(0, 2)).transpose();
  anchor.weight = 1.0;
  Vertices out;
  ASSERT_TRUE(solver.Solve(edges, {anchor}, body.vertices, 0.0, &out).ok());
  EXPECT_LT((out - mesh).cwiseAbs().maxCoeff(), 1e-8);
  // Strong point terms on every vertex pull V onto the targets.
  std::vector<internal::PointConstraint> pins;
  for (int i = 0; i < mesh.rows(); ++i) {
    internal::PointConstraint c;
    c.vertex = i;
    c.target = body.vertices.row(i).transpose();
    c.weight = 1e8;
    pins.push_back(c);
  }
  ASSERT_TRUE(solver.Solve(edges, pins, body.vertices, 0.0, &out).ok());
  EXPECT_LT((out - body.vertices).cwiseAbs().maxCoeff(), 1e-5);
}

TEST(ScanSynthTest, SamplesTheSurfaceWithNoiseOutliersAndPlacement) {
  const BodyTemplate body = testutil::MakeToyTemplate();
  ScanSynthOptions o;
  o.num_points = 2000;
  o.noise_sigma_m = 0;
  o.outlier_fraction = 0.05;
  o.units_per_metre = 1000;
  o.random_rotation = true;
  o.translation = Eigen::Vector3d(10, 20, 30);
  o.with_normals = true;
  absl::StatusOr<SyntheticScan> s = SynthesizeScan(body.vertices, body.faces, o);
  ASSERT_TRUE(s.ok()) << s.status();
  EXPECT_EQ(s->num_surface_points, 2000);
  EXPECT_EQ(s->num_outliers, 100);
  ASSERT_EQ(s->cloud.points.rows(), 2100);
  ASSERT_TRUE(s->cloud.has_normals());
  EXPECT_NEAR(s->rotation.determinant(), 1.0, 1e-9);
  // Undo the placement: noise-free samples lie on the template surface.
  internal::MeshTopology topo(body.faces, body.num_vertices());
  internal::Normals fn, vn;
  topo.Normals(body.vertices, &fn, &vn);
  internal::PointIndex index;
  ASSERT_TRUE(index.Build(body.vertices).ok());
  Vertices back = ((s->cloud.points.rowwise() - o.translation.transpose()) / 1000.0) * s->rotation;
  std::vector<int> idx;
  std::vector<double> d2;
  index.Nearest(back, nullptr, 1, &idx, &d2);
  for (int i = 0; i < 2000; ++i) {
    EXPECT_LT(topo.ClosestOnRing(body.vertices, fn, idx[i], back.row(i).transpose()).distance,
              1e-6);
  }
  // Same seed, same scan.
  absl::StatusOr<SyntheticScan> again = SynthesizeScan(body.vertices, body.faces, o);
  EXPECT_EQ(again->cloud.points, s->cloud.points);
}

TEST(ScanSynthTest, PartialScanSeesOnlyOneSide) {
  const BodyTemplate body = testutil::MakeToyTemplate();
  ScanSynthOptions o;
  o.num_points = 3000;
  o.noise_sigma_m = 0;
  o.partial = true;
  o.with_normals = true;
  o.view_direction = Eigen::Vector3d(0, 0, 1);
  absl::StatusOr<SyntheticScan> s = SynthesizeScan(body.vertices, body.faces, o);
  ASSERT_TRUE(s.ok()) << s.status();
  ASSERT_EQ(s->cloud.points.rows(), 3000);
  ASSERT_TRUE(s->cloud.has_normals());
  // Every sample faces the sensor, and (brute-force ray casting on a subset) nothing is in front.
  const Eigen::Vector3d d(0, 0, 1);
  int blocked = 0;
  for (int i = 0; i < 3000; ++i) {
    ASSERT_GT(s->cloud.normals.row(i).dot(d.transpose()), 0.0) << i;
    if (i >= 300) continue;
    const Eigen::Vector3d p = s->cloud.points.row(i).transpose() + 1e-3 * d;
    for (int f = 0; f < body.num_faces(); ++f) {
      // Möller-Trumbore: does the ray p + t d (t > 0) hit face f?
      const Eigen::Vector3d a = body.vertices.row(body.faces(f, 0)),
                            e1 = body.vertices.row(body.faces(f, 1)).transpose() - a,
                            e2 = body.vertices.row(body.faces(f, 2)).transpose() - a;
      const Eigen::Vector3d h = d.cross(e2);
      const double det = e1.dot(h);
      if (std::abs(det) < 1e-12) continue;
      const Eigen::Vector3d sv = p - a;
      const double u = sv.dot(h) / det;
      const Eigen::Vector3d q = sv.cross(e1);
      const double v = d.dot(q) / det;
      const double t = e2.dot(q) / det;
      if (u >= 0 && v >= 0 && u + v <= 1 && t > 0.02) {
        ++blocked;
        break;
      }
    }
  }
  EXPECT_LE(blocked, 3);  // the depth grid may misjudge a few points right at occluding edges
  ScanSynthOptions bad = o;
  bad.view_direction.setZero();
  EXPECT_FALSE(SynthesizeScan(body.vertices, body.faces, bad).ok());
  bad = o;
  bad.num_points = 0;
  EXPECT_FALSE(SynthesizeScan(body.vertices, body.faces, bad).ok());
}

TEST(FitAlignTest, UnitsFromExtent) {
  Vertices body(4, 3);
  body << 0, 0, 0, 0.3, 1.7, 0.2, -0.3, 0.9, -0.1, 0.1, 0.4, 0.05;
  Units used;
  EXPECT_DOUBLE_EQ(*internal::ResolveUnits(body, Units::kAuto, &used), 1.0);
  EXPECT_EQ(used, Units::kMetres);
  EXPECT_DOUBLE_EQ(*internal::ResolveUnits(Vertices(body * 1000), Units::kAuto, &used), 0.001);
  EXPECT_EQ(used, Units::kMillimetres);
  EXPECT_DOUBLE_EQ(*internal::ResolveUnits(Vertices(body * 100), Units::kAuto, &used), 0.01);
  EXPECT_FALSE(internal::ResolveUnits(Vertices(body * 0.01), Units::kAuto, &used).ok());
  EXPECT_FALSE(internal::ResolveUnits(body, Units::kMillimetres, &used).ok());
}

// From the true pose the fine stage must not walk the parts far from where the coarse stage left
// them. With θ fitted to V's edges alone it did (on this toy: coarse 1.7 mm, final 8.7); with the
// point terms on the model mesh in its θ step it ended at 5.9, and with β fitted to those point
// terms instead of V's edges (full scans) at 3.8. Still worse than the coarse stage, so the bound
// sits between the two.
TEST_F(FitTest, FineStageKeepsAPoseStartedAtTheTruth) {
  const PosedCase c = MakePosedCase(*data_, model());
  ASSERT_NE(c.model, nullptr);
  FitOptions o = Options();
  o.start = GivenStart(c, model(), c.pose);
  double coarse = -1;
  o.snapshot = [&](const FitSnapshot& s) {
    if (s.stage == "coarse") coarse = MeanVertexDistance(s.mesh, c.scan.truth_scan);
  };
  absl::StatusOr<FitResult> r = Fit(*c.model, c.scan.scan.cloud, o);
  ASSERT_TRUE(r.ok()) << r.status();
  ASSERT_GT(coarse, 0);
  ASSERT_GT(r->summary.stages.size(), 4u);
  EXPECT_EQ(r->summary.stages[4].stage, "fine");
  EXPECT_GT(r->summary.stages[4].iterations, 0);
  const double final_error = MeanVertexDistance(r->mesh, c.scan.truth_scan);
  RecordProperty("coarse_mm", std::to_string(1000 * coarse));
  RecordProperty("final_mm", std::to_string(1000 * final_error));
  EXPECT_LT(coarse, 0.003);
  EXPECT_LT(final_error, 0.005) << "coarse " << 1000 * coarse << " mm, final " << 1000 * final_error
                                << " mm";
}

// Iterations of the summary's stage `name`; -1 when the fit has no such stage.
int StageIterations(const FitResult& f, const std::string& name) {
  for (const StageTiming& st : f.summary.stages) {
    if (st.stage == name) return st.iterations;
  }
  return -1;
}

// The coarse stage runs until it converges, within the whole iteration budget (it used to stop at
// 3/5 of it, still gaining on bodies far from the mean); the fine stage gets what is left. Its
// loss scale reaches the option's only after 9 iterations, so with a budget of 8 it cannot
// converge and takes all of it; with the default budget a near-rest fit converges early and the
// fine stage runs.
TEST_F(FitTest, CoarseStageUsesTheBudgetUntilItConverges) {
  const PosedCase c = MakePosedCase(*data_, model());
  ASSERT_NE(c.model, nullptr);
  FitOptions o = Options();
  o.start = GivenStart(c, model(), c.pose);
  o.rescue_limbs = false;
  o.max_iterations = 8;
  absl::StatusOr<FitResult> r = Fit(*c.model, c.scan.scan.cloud, o);
  ASSERT_TRUE(r.ok()) << r.status();
  EXPECT_EQ(StageIterations(*r, "coarse"), 8);
  EXPECT_EQ(StageIterations(*r, "fine"), 0);
  EXPECT_EQ(r->summary.termination, FitSummary::Termination::kIterationLimit);
  EXPECT_TRUE(r->mesh.allFinite());

  o.max_iterations = FitOptions().max_iterations;
  absl::StatusOr<FitResult> full = Fit(*c.model, c.scan.scan.cloud, o);
  ASSERT_TRUE(full.ok()) << full.status();
  EXPECT_LT(StageIterations(*full, "coarse"), o.max_iterations);
  EXPECT_GT(StageIterations(*full, "fine"), 0);
}

// The final pose refit to the registration V runs after a fine stage on a full scan, not on a
// single view (whose V is the prior on the unseen side), and keeps the body on the scan. (Rest
// scans, which skip it too, are told by the pose library, which the toy model has not.)
TEST_F(FitTest, RefitsThePoseToTheRegistrationOnPosedFullScansOnly) {
  const PosedCase c = MakePosedCase(*data_, model());
  ASSERT_NE(c.model, nullptr);
  FitOptions o = Options();
  o.start = GivenStart(c, model(), c.pose);
  o.rescue_limbs = false;
  // A given start skips the rest-coverage test, so this full scan counts as posed. The body after
  // the fine stage, to compare the refit's result with.
  Vertices after_fine;
  o.snapshot = [&after_fine](const FitSnapshot& s) {
    if (s.stage == "fine") after_fine = s.mesh;
  };
  absl::StatusOr<FitResult> r = Fit(*c.model, c.scan.scan.cloud, o);
  ASSERT_TRUE(r.ok()) << r.status();
  ASSERT_GT(StageIterations(*r, "fine"), 0);
  EXPECT_EQ(StageIterations(*r, "refit"), 1);
  EXPECT_TRUE(r->mesh.allFinite());
  ASSERT_EQ(after_fine.rows(), r->mesh.rows());
  const double fine_m = MeanVertexDistance(after_fine, c.scan.truth_scan);
  const double refit_m = MeanVertexDistance(r->mesh, c.scan.truth_scan);
  std::printf("after the fine stage %.2f mm, after the refit %.2f mm\n", 1000 * fine_m,
              1000 * refit_m);
  EXPECT_NE(r->mesh, after_fine);  // the refit moved the body
  EXPECT_LT(refit_m, fine_m + 0.0005);
  EXPECT_LT(refit_m, 0.005);  // 2.45 mm here, 3.77 after the fine stage

  FitOptions single = o;
  single.partial = true;
  absl::StatusOr<FitResult> p = Fit(*c.model, c.scan.scan.cloud, single);
  ASSERT_TRUE(p.ok()) << p.status();
  EXPECT_EQ(StageIterations(*p, "refit"), -1);
}

// A full scan that the rest-coverage test finds posed gets a rescue round even when the coarse
// stage leaves none of its surface uncovered, and that round is the transplant search alone. The
// posed case's scan with its left forearm folded back along the upper arm: the fold's points lie
// along the upper arm, so the coarse stage, from library row 0 (whose forearm is straight), covers
// every scan point while the fitted forearm and hand stick out where the scan has none. A library
// row with the fold (the rest of its body at rest) gives the transplant that forearm, and its
// refit is kept; without the rescue the forearm stays out, 170° off. A rest scan of the same
// model, found to be one, gets no rescue round.
TEST_F(FitTest, CoveredPosedScanGetsTheTransplantRoundAlone) {
  const PartTree& tree = model().body().parts;
  const int arm = tree.Find("upperarm.L"), forearm = tree.Find("forearm.L");
  const int hand = tree.Find("hand.L");
  ASSERT_GE(arm, 0);
  ASSERT_GE(forearm, 0);
  ASSERT_GE(hand, 0);
  const PosedCase c = MakePosedCase(*data_, model());
  ASSERT_NE(c.model, nullptr);
  Pose truth = c.pose;
  truth.rotations[forearm] = Eigen::Vector3d(0, 2.9, 0);  // 166° about the elbow
  ScanSynthOptions synth = Synth(5000, 21);
  synth.random_rotation = true;
  absl::StatusOr<testutil::ScanFixture> s =
      testutil::MakeScan(model(), testutil::RandomShape(*data_, 4, 0, 21), truth, synth);
  ASSERT_TRUE(s.ok()) << s.status();
  ModelData data = c.model->data();
  Pose folded = Pose::Rest(parts());
  folded.rotations[arm] = truth.rotations[arm];
  folded.rotations[forearm] = truth.rotations[forearm];
  const Eigen::Index rows = data.pose_library.rows();
  data.pose_library.conservativeResize(rows + 1, Eigen::NoChange);
  data.pose_library.row(rows) = folded.ToVector().head(3 * parts()).transpose();
  absl::StatusOr<std::shared_ptr<const BodyModel>> m = BodyModel::Create(std::move(data));
  ASSERT_TRUE(m.ok()) << m.status();
  absl::StatusOr<std::shared_ptr<const internal::FitModelCache>> cache =
      internal::GetFitModelCache(**m);
  ASSERT_TRUE(cache.ok()) << cache.status();
  const std::vector<int>& vertex_part = (*cache)->layout.vertex_part;

  FitOptions o = Options();
  std::vector<std::string> stages;
  Vertices coarse;
  o.snapshot = [&](const FitSnapshot& snap) {
    stages.push_back(snap.stage);
    if (snap.stage == "coarse") coarse = snap.mesh;
  };
  absl::StatusOr<FitResult> r = Fit(**m, s->scan.cloud, o);
  ASSERT_TRUE(r.ok()) << r.status();
  EXPECT_EQ(stages,
            (std::vector<std::string>{"align", "start", "coarse", "transplant-search",
                                      "transplant-refit", "rescue", "wrists", "fine", "final"}));
  EXPECT_EQ(r->summary.start_pose, 0);
  EXPECT_EQ(StageIterations(*r, "limbs"), 6);  // one refit (kRescueIterations)
  EXPECT_EQ(StageIterations(*r, "refit"), 1);  // rest scans have none: found posed
  // Covered: fewer than 0.3% (kRescueUnexplained) of the scan points are farther than 5 cm from
  // every vertex of the coarse stage's mesh, so fewer still from its surface.
  ASSERT_EQ(coarse.rows(), model().num_vertices());
  internal::PointIndex vertices;
  ASSERT_TRUE(vertices.Build(coarse).ok());
  std::vector<int> nearest;
  std::vector<double> d2;
  vertices.Nearest(s->scan.cloud.points, nullptr, 1, &nearest, &d2);
  const auto far = std::count_if(d2.begin(), d2.end(), [](double d) { return d > 0.05 * 0.05; });
  EXPECT_LT(static_cast<double>(far) / d2.size(), 0.003) << far << " of " << d2.size();
  // Yet the forearm and hand were wrong after the coarse stage and end on the truth.
  const double coarse_arm = PartsError(coarse, s->truth_scan, vertex_part, forearm, hand);
  const double final_arm = PartsError(r->mesh, s->truth_scan, vertex_part, forearm, hand);
  RecordProperty("coarse_forearm_hand_mm", std::to_string(1000 * coarse_arm));
  RecordProperty("final_forearm_hand_mm", std::to_string(1000 * final_arm));
  EXPECT_GT(coarse_arm, 0.1);
  EXPECT_LT(final_arm, 0.01);
  const std::vector<Eigen::Matrix3d> fit_world = WorldRotations(tree, r->pose);
  const std::vector<Eigen::Matrix3d> true_world = WorldRotations(tree, truth);
  const Eigen::Matrix3d scan_to_model = r->summary.rotation * s->scan.rotation;
  EXPECT_LT(MatrixToAxisAngle(fit_world[forearm].transpose() * scan_to_model * true_world[forearm])
                .norm(),
            5 * M_PI / 180);
  const double m_abs = MeanVertexDistance(r->mesh, s->truth_scan);
  RecordProperty("m_abs_mm", std::to_string(1000 * m_abs));
  EXPECT_LT(m_abs, 0.004) << r->summary.message;  // 2.3 mm at the time of writing

  FitOptions without = Options();
  without.rescue_limbs = false;
  absl::StatusOr<FitResult> plain = Fit(**m, s->scan.cloud, without);
  ASSERT_TRUE(plain.ok()) << plain.status();
  EXPECT_GT(PartsError(plain->mesh, s->truth_scan, vertex_part, forearm, hand), 0.1);
  EXPECT_GT(MeanVertexDistance(plain->mesh, s->truth_scan), 3 * m_abs);  // 22 mm

  const testutil::ScanFixture near_rest = Scan(3, 0.3, Synth(4000, 3));
  stages.clear();
  absl::StatusOr<FitResult> rest = Fit(**m, near_rest.scan.cloud, o);
  ASSERT_TRUE(rest.ok()) << rest.status();
  EXPECT_EQ(stages, (std::vector<std::string>{"align", "start", "coarse", "rescue", "wrists",
                                              "fine", "final"}));
  EXPECT_EQ(StageIterations(*rest, "limbs"), 0);
  EXPECT_EQ(StageIterations(*rest, "refit"), -1);  // found to be a rest scan
  EXPECT_LT(MeanVertexDistance(rest->mesh, near_rest.truth_scan), 0.006);
}

// A fine stage that leaves the fit's score more than kFineUndoScoreRatio times what it was is
// undone: the body goes back to where the stage found it, V with it, and the refit does not run.
// The posed case from its true pose with a robust loss scale of 0.4 mm, under the scan's 1 mm
// noise: in its 12 iterations the fine stage walks the body off the scan (score 1.73x, M_abs 1.4
// -> 14 mm; 7 mm at the end were the stage kept and the refit run). At the default scale the same
// fit keeps the stage.
TEST_F(FitTest, FineStageThatWorsensTheScoreIsUndone) {
  const PosedCase c = MakePosedCase(*data_, model());
  ASSERT_NE(c.model, nullptr);
  FitOptions o = Options();
  o.start = GivenStart(c, model(), c.pose);  // no rest-coverage test: the full scan counts as posed
  o.return_registration = true;
  Vertices wrists, fine;
  o.snapshot = [&](const FitSnapshot& s) {
    if (s.stage == "wrists") wrists = s.mesh;
    if (s.stage == "fine") fine = s.mesh;
  };
  FitOptions tight = o;
  tight.robust_loss_scale_m = 0.0004;
  absl::StatusOr<FitResult> r = Fit(*c.model, c.scan.scan.cloud, tight);
  ASSERT_TRUE(r.ok()) << r.status();
  EXPECT_EQ(StageIterations(*r, "fine"), 12);  // the iterations still count
  EXPECT_EQ(StageIterations(*r, "refit"), -1);
  EXPECT_EQ(StageIterations(*r, "registration"), 1);
  ASSERT_EQ(wrists.rows(), model().num_vertices());
  EXPECT_TRUE(fine == wrists);     // the body before the stage, to the bit
  EXPECT_TRUE(r->mesh == wrists);  // and nothing moved it after
  const double m_abs = MeanVertexDistance(r->mesh, c.scan.truth_scan);
  RecordProperty("m_abs_mm", std::to_string(1000 * m_abs));
  EXPECT_LT(m_abs, 0.002);  // 1.4 mm
  // The registration is V stepped once from the restored body, not from the stage's V (2.2 mm
  // from the mesh that way).
  ASSERT_EQ(r->registration.rows(), model().num_vertices());
  EXPECT_LT(MeanVertexDistance(r->registration, r->mesh), 0.0005);  // 0.08 mm

  absl::StatusOr<FitResult> kept = Fit(*c.model, c.scan.scan.cloud, o);
  ASSERT_TRUE(kept.ok()) << kept.status();
  EXPECT_GT(StageIterations(*kept, "fine"), 0);
  EXPECT_EQ(StageIterations(*kept, "refit"), 1);
  EXPECT_FALSE(fine == wrists);
}

// The k nearest points come nearest first and agree with a brute-force search; past the indexed
// points' count the entries stay empty (index -1, infinite distance).
TEST(CorrespondenceTest, KNearestMatchesBruteForce) {
  std::mt19937 rng(5);
  std::uniform_real_distribution<double> u(-1, 1);
  Vertices pts(300, 3), q(50, 3);
  for (int i = 0; i < pts.rows(); ++i) pts.row(i) << u(rng), u(rng), u(rng);
  for (int i = 0; i < q.rows(); ++i) q.row(i) << u(rng), u(rng), u(rng);
  internal::PointIndex index;
  ASSERT_TRUE(index.Build(pts).ok());
  const std::vector<int> which = {3, 0, 17, 49};
  constexpr int k = 5;
  std::vector<int> idx;
  std::vector<double> d2;
  index.KNearest(q, &which, k, 2, &idx, &d2);
  ASSERT_EQ(idx.size(), which.size() * k);
  ASSERT_EQ(d2.size(), which.size() * k);
  for (size_t i = 0; i < which.size(); ++i) {
    std::vector<double> all(pts.rows());
    for (int p = 0; p < pts.rows(); ++p) all[p] = (pts.row(p) - q.row(which[i])).squaredNorm();
    std::sort(all.begin(), all.end());
    for (int j = 0; j < k; ++j) {
      ASSERT_GE(idx[k * i + j], 0);
      EXPECT_NEAR(d2[k * i + j], (pts.row(idx[k * i + j]) - q.row(which[i])).squaredNorm(), 1e-12);
      EXPECT_NEAR(d2[k * i + j], all[j], 1e-6) << i << " " << j;
    }
  }
  internal::PointIndex small;
  ASSERT_TRUE(small.Build(pts.topRows(3)).ok());
  small.KNearest(q, nullptr, k, 1, &idx, &d2);
  ASSERT_EQ(idx.size(), static_cast<size_t>(q.rows()) * k);
  for (int i = 0; i < q.rows(); ++i) {
    for (int j = 0; j < 3; ++j) EXPECT_GE(idx[k * i + j], 0);
    for (int j = 3; j < k; ++j) {
      EXPECT_EQ(idx[k * i + j], -1);
      EXPECT_TRUE(std::isinf(d2[k * i + j]));
    }
  }
}

// A body much smaller than the mean (a fifth smaller), started from its true pose, in a scan with
// uniform outliers in its bounding box: the mean body's limbs reach beyond the scan's, and the
// nearest scan points of their vertices are outliers, not the scan's surface. Matched to those,
// the limbs stayed too long (the posed bench's #125 from its true pose: feet 10-16 cm below the
// scan's). The model-to-scan terms use the nearest scan point with others around it, so the
// outliers cost little against the same scan without them (here 5.7 mm against 6.0; 61 mm when
// the vertices were matched to the outliers).
TEST_F(FitTest, OutliersBeyondTheScanDoNotHoldASmallBodysLimbs) {
  ShapeParams shape;
  shape.coefficients = Eigen::VectorXd::Zero(4);
  shape.coefficients[0] = -5 * std::sqrt(data_->shape_variances[0]);  // 4% per deviation
  const Pose pose = testutil::RandomPose(parts(), 0.1, 0.05, 5);
  const auto fit_error = [&](double outliers) {
    ScanSynthOptions synth = Synth(6000, 5);
    synth.outlier_fraction = outliers;
    synth.random_rotation = true;
    absl::StatusOr<testutil::ScanFixture> s = testutil::MakeScan(model(), shape, pose, synth);
    EXPECT_TRUE(s.ok()) << s.status();
    if (!s.ok()) return -1.0;
    PosedCase c;
    c.scan = *s;
    FitOptions o = Options();
    o.start = GivenStart(c, model(), pose);
    absl::StatusOr<FitResult> r = Fit(model(), s->scan.cloud, o);
    EXPECT_TRUE(r.ok()) << r.status();
    return r.ok() ? MeanVertexDistance(r->mesh, s->truth_scan) : -1.0;
  };
  const double clean = fit_error(0.0);
  const double with_outliers = fit_error(0.15);
  RecordProperty("clean_mm", std::to_string(1000 * clean));
  RecordProperty("outliers_mm", std::to_string(1000 * with_outliers));
  ASSERT_GT(clean, 0);
  EXPECT_LT(clean, 0.008);
  EXPECT_LT(with_outliers, 1.5 * clean)
      << "clean " << 1000 * clean << " mm, with outliers " << 1000 * with_outliers << " mm";
}

}  // namespace
}  // namespace symscape
