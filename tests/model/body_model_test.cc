#include "symscape/body_model.h"

#include <algorithm>
#include <chrono>
#include <cmath>
#include <cstdio>
#include <cstring>
#include <ctime>
#include <functional>
#include <limits>
#include <memory>
#include <numeric>
#include <random>
#include <string>
#include <utility>
#include <vector>

#include <Eigen/SparseCholesky>

#include "gmock/gmock.h"
#include "gtest/gtest.h"
#include "internal/stitching.h"
#include "testutil/toy_body.h"

namespace symscape {
namespace {

using ::testing::HasSubstr;
using FaceEdges = Eigen::Matrix<double, Eigen::Dynamic, 6, Eigen::RowMajor>;
using FaceMatrices = Eigen::Matrix<double, Eigen::Dynamic, 9, Eigen::RowMajor>;

constexpr double kNaN = std::numeric_limits<double>::quiet_NaN();

std::shared_ptr<const BodyModel> MustCreate(ModelData data) {
  absl::StatusOr<std::shared_ptr<const BodyModel>> model = BodyModel::Create(std::move(data));
  EXPECT_TRUE(model.ok()) << model.status();
  return model.ok() ? *model : nullptr;
}

double MaxDistance(const Vertices& a, const Vertices& b) {
  return (a - b).rowwise().norm().maxCoeff();
}

FaceEdges EdgesOf(const Vertices& v, const Faces& faces) {
  FaceEdges e(faces.rows(), 6);
  for (int f = 0; f < faces.rows(); ++f) {
    e.block<1, 3>(f, 0) = v.row(faces(f, 1)) - v.row(faces(f, 0));
    e.block<1, 3>(f, 3) = v.row(faces(f, 2)) - v.row(faces(f, 0));
  }
  return e;
}

Vertices FromFloat(const std::vector<float>& xyz) {
  Vertices v(xyz.size() / 3, 3);
  for (int i = 0; i < v.rows(); ++i) {
    for (int c = 0; c < 3; ++c) v(i, c) = xyz[3 * i + c];
  }
  return v;
}

// One toy model per variant, shared by the tests of this file (built once).
class ToyModelTest : public ::testing::Test {
 protected:
  static void SetUpTestSuite() {
    testutil::ToyModelOptions o;
    o.num_shape_components = 6;
    o.num_asym_components = 3;
    o.pose_coeff_scale = 0.02;
    o.seed = 7;
    symmetric_ = new std::shared_ptr<const BodyModel>(MustCreate(testutil::MakeToyModelData(o)));
    o.variant = Variant::kVertex;
    vertex_ = new std::shared_ptr<const BodyModel>(MustCreate(testutil::MakeToyModelData(o)));
  }
  static void TearDownTestSuite() {
    delete symmetric_;
    delete vertex_;
  }
  static const BodyModel& symmetric() { return **symmetric_; }
  static const BodyModel& vertex() { return **vertex_; }

  static std::shared_ptr<const BodyModel>* symmetric_;
  static std::shared_ptr<const BodyModel>* vertex_;
};
std::shared_ptr<const BodyModel>* ToyModelTest::symmetric_ = nullptr;
std::shared_ptr<const BodyModel>* ToyModelTest::vertex_ = nullptr;

TEST(VariantTest, NamesRoundTrip) {
  for (Variant v : {Variant::kSymmetric, Variant::kBlend, Variant::kScape, Variant::kVertex}) {
    const absl::StatusOr<Variant> parsed = ParseVariant(VariantName(v));
    ASSERT_TRUE(parsed.ok());
    EXPECT_EQ(*parsed, v);
  }
  EXPECT_EQ(ParseVariant("smpl").status().code(), absl::StatusCode::kInvalidArgument);
}

TEST(BodyModelTest, ToyModelsOfEveryVariantAreValid) {
  for (Variant v : {Variant::kSymmetric, Variant::kBlend, Variant::kScape, Variant::kVertex}) {
    testutil::ToyModelOptions o;
    o.variant = v;
    o.num_asym_components = 2;
    const auto model = MustCreate(testutil::MakeToyModelData(o));
    ASSERT_NE(model, nullptr) << VariantName(v);
    EXPECT_EQ(model->num_shape_components(), 4);
    EXPECT_EQ(model->num_asym_components(), v == Variant::kSymmetric ? 2 : 0);
    EXPECT_EQ(model->num_parts(), 17);
  }
}

TEST(BodyModelTest, IdentityModelReproducesTheTemplateAtZeroParameters) {
  ModelData data = testutil::MakeToyModelData(0, 1);
  // S⁰ = I, no shape basis, Q⁰ = I and no pose coefficients.
  for (int f = 0; f < data.pose_coeffs.rows(); ++f) {
    data.pose_coeffs.row(f).setZero();
    data.pose_coeffs(f, 0) = data.pose_coeffs(f, 4) = data.pose_coeffs(f, 8) = 1.0f;
  }
  const Vertices expected = data.body.vertices;
  const auto model = MustCreate(std::move(data));
  ASSERT_NE(model, nullptr);
  const absl::StatusOr<Vertices> v =
      model->Synthesize(ShapeParams{}, Pose::Rest(model->num_parts()));
  ASSERT_TRUE(v.ok()) << v.status();
  EXPECT_LT(MaxDistance(*v, expected), 1e-10);
}

TEST_F(ToyModelTest, ZeroParametersReproduceTheTemplate) {
  // Pose coefficients are multiplied by pose features that vanish at rest, and zero β leaves
  // S = S⁰ = I, so the toy model with bases still reproduces its template.
  ShapeParams zero;
  zero.coefficients = Eigen::VectorXd::Zero(6);
  zero.asym_coefficients = Eigen::VectorXd::Zero(3);
  const absl::StatusOr<Vertices> v = symmetric().Synthesize(zero, Pose::Rest(17));
  ASSERT_TRUE(v.ok()) << v.status();
  EXPECT_LT(MaxDistance(*v, symmetric().body().vertices), 1e-10);
  const absl::StatusOr<Vertices> w = vertex().Synthesize(zero, Pose::Rest(17));
  ASSERT_FALSE(w.ok()) << "kVertex has no antisymmetric space";
  zero.asym_coefficients.resize(0);
  const absl::StatusOr<Vertices> u = vertex().Synthesize(zero, Pose::Rest(17));
  ASSERT_TRUE(u.ok()) << u.status();
  EXPECT_LT(MaxDistance(*u, vertex().body().vertices), 1e-12);
}

TEST_F(ToyModelTest, StitchingKnownEdgesReproducesTheMesh) {
  // Any mesh with the template's topology is the exact minimiser for its own edges.
  const BodyTemplate& body = symmetric().body();
  Vertices warped = body.vertices;
  for (int i = 0; i < warped.rows(); ++i) {
    const double x = warped(i, 0), y = warped(i, 1), z = warped(i, 2);
    warped(i, 0) = 1.1 * x + 0.05 * std::sin(4 * y) + 0.3;
    warped(i, 1) = 0.9 * y + 0.1 * x * x - 2.0;
    warped(i, 2) = z + 0.04 * std::cos(6 * x) + 0.2 * y;
  }
  Eigen::Vector3d centroid = Eigen::Vector3d::Zero();
  int n = 0;
  std::vector<char> root(body.num_vertices(), 0);
  for (int f = 0; f < body.num_faces(); ++f) {
    if (body.face_part[f] == 0) {
      for (int k = 0; k < 3; ++k) root[body.faces(f, k)] = 1;
    }
  }
  for (int i = 0; i < body.num_vertices(); ++i) {
    if (root[i]) {
      centroid += warped.row(i).transpose();
      ++n;
    }
  }
  centroid /= n;
  const Vertices stitched = symmetric().Stitch(EdgesOf(warped, body.faces), centroid);
  EXPECT_LT(MaxDistance(stitched, warped), 1e-10);
  // Wrong edge count: an empty result, not a crash.
  EXPECT_EQ(symmetric().Stitch(FaceEdges(3, 6), centroid).rows(), 0);
}

TEST(BodyModelTest, WithModelRunsOnTheDataAndGivesItBackMoved) {
  testutil::ToyModelOptions o;
  o.num_shape_components = 3;
  const ModelData original = testutil::MakeToyModelData(o);
  ModelData data = original;
  const float* buffer = data.shape_basis.data();
  int vertices = 0;
  absl::StatusOr<ModelData> back = BodyModel::WithModel(std::move(data), [&](const BodyModel& m) {
    vertices = m.num_vertices();
    EXPECT_EQ(m.data().shape_basis.data(), buffer) << "the model holds the caller's buffers";
  });
  ASSERT_TRUE(back.ok()) << back.status();
  EXPECT_EQ(vertices, original.body.num_vertices());
  EXPECT_EQ(back->shape_basis.data(), buffer) << "moved back, not copied";
  EXPECT_EQ(back->shape_basis, original.shape_basis);
  EXPECT_EQ(back->body.faces, original.body.faces);
  EXPECT_EQ(back->pose_coeffs, original.pose_coeffs);
  EXPECT_TRUE(BodyModel::Create(*back).ok()) << "the data still makes a valid model";
  // Invalid data: Create's error, and `use` is not run.
  ModelData bad = original;
  bad.body.faces(0, 0) = -1;
  bool ran = false;
  const absl::StatusOr<ModelData> failed =
      BodyModel::WithModel(std::move(bad), [&](const BodyModel&) { ran = true; });
  EXPECT_EQ(failed.status().code(), absl::StatusCode::kInvalidArgument);
  EXPECT_FALSE(ran);
}

TEST_F(ToyModelTest, StitchingManySetsAtOnceMatchesOneAtATime) {
  // StitchDisplacements solves all sets in one pass over the factor; each set must come out as
  // Stitch() of its own edges with the root centroid at the origin, to the last bit.
  const int nf = symmetric().num_faces();
  constexpr int kSets = 5;
  std::mt19937 rng(11);
  std::normal_distribution<double> normal;
  std::vector<FaceEdges> sets(kSets, FaceEdges(nf, 6));
  for (FaceEdges& e : sets) {
    for (int64_t i = 0; i < e.size(); ++i) e.data()[i] = normal(rng);
  }
  const std::vector<Vertices> together =
      symmetric().StitchDisplacements(kSets, [&](int f, double* e) {
        for (int i = 0; i < kSets; ++i)
          std::copy(sets[i].row(f).data(), sets[i].row(f).data() + 6, e + 6 * i);
      });
  ASSERT_EQ(together.size(), static_cast<size_t>(kSets));
  for (int i = 0; i < kSets; ++i) {
    const Vertices alone = symmetric().Stitch(sets[i], Eigen::Vector3d::Zero());
    ASSERT_EQ(together[i].rows(), alone.rows());
    EXPECT_EQ(MaxDistance(together[i], alone), 0.0) << "set " << i;
    // Sets are not mixed up: each differs from its neighbour.
    if (i > 0) {
      EXPECT_GT(MaxDistance(together[i], together[i - 1]), 1e-3);
    }
  }
  EXPECT_TRUE(symmetric().StitchDisplacements(0, [](int, double*) {}).empty());
}

TEST_F(ToyModelTest, StitchEdgeGradientsAreTheTransposeOfTheDisplacements) {
  // For every edge set e and forces F: Σ_v F_v · D(e)_v = Σ_f g_f · e_f, D(e) = Stitch(e, 0).
  const int nv = symmetric().num_vertices(), nf = symmetric().num_faces();
  std::mt19937 rng(17);
  std::normal_distribution<double> normal;
  Vertices forces(nv, 3);
  for (int64_t i = 0; i < forces.size(); ++i) forces.data()[i] = normal(rng);
  const FaceEdges g = symmetric().StitchEdgeGradients(forces);
  ASSERT_EQ(g.rows(), nf);
  for (int trial = 0; trial < 3; ++trial) {
    FaceEdges e(nf, 6);
    for (int64_t i = 0; i < e.size(); ++i) e.data()[i] = normal(rng);
    const Vertices d = symmetric().Stitch(e, Eigen::Vector3d::Zero());
    const double lhs = (forces.array() * d.array()).sum();
    const double rhs = (g.array() * e.array()).sum();
    EXPECT_NEAR(lhs, rhs, 1e-9 * std::max(1.0, std::abs(lhs))) << "set " << trial;
    EXPECT_GT(std::abs(lhs), 1e-3);  // not a vacuous zero
  }
  // The same force on every vertex of the root part, and none elsewhere, pulls on a centroid that
  // Place() holds at the origin: no edge change moves it.
  Vertices on_root = Vertices::Zero(nv, 3);
  const BodyTemplate& body = symmetric().body();
  int root_count = 0;
  for (int f = 0; f < nf; ++f) {
    if (body.face_part[f] != 0) continue;  // the root part's vertices: those of its faces
    for (int k = 0; k < 3; ++k) on_root.row(body.faces(f, k)) = Eigen::RowVector3d(1, -2, 0.5);
  }
  for (int v = 0; v < nv; ++v) root_count += on_root(v, 0) != 0;
  ASSERT_GT(root_count, 0);
  EXPECT_LT(symmetric().StitchEdgeGradients(on_root).cwiseAbs().maxCoeff(), 1e-9);
  // The wrong row count gives nothing, not a read past the end.
  EXPECT_EQ(symmetric().StitchEdgeGradients(Vertices::Ones(nv - 1, 3)).rows(), 0);
}

TEST_F(ToyModelTest, StitcherMatchesADirectSparseSolve) {
  const BodyTemplate& body = symmetric().body();
  const int nv = body.num_vertices(), nf = body.num_faces();
  const absl::StatusOr<internal::Stitcher> stitcher = internal::Stitcher::Create(body.faces, nv);
  ASSERT_TRUE(stitcher.ok()) << stitcher.status();
  std::mt19937 rng(5);
  std::normal_distribution<double> normal;
  FaceEdges edges(nf, 6);
  for (int64_t i = 0; i < edges.size(); ++i) edges.data()[i] = normal(rng);
  std::vector<double> xyz(3 * nv);
  std::vector<double> scratch;
  stitcher->Solve(edges.data(), xyz.data(), &scratch);
  // Reference: the least-squares problem assembled independently, vertex 0 fixed at 0.
  std::vector<Eigen::Triplet<double>> t;
  Eigen::MatrixXd rhs = Eigen::MatrixXd::Zero(nv - 1, 3);
  for (int f = 0; f < nf; ++f) {
    const int a = body.faces(f, 0);
    for (int k = 1; k < 3; ++k) {
      const int b = body.faces(f, k);
      const Eigen::RowVector3d e = edges.block<1, 3>(f, 3 * (k - 1));
      // Unknowns are vertices 1..nv-1.
      if (a > 0) t.emplace_back(a - 1, a - 1, 1.0);
      if (b > 0) t.emplace_back(b - 1, b - 1, 1.0);
      if (a > 0 && b > 0) {
        t.emplace_back(a - 1, b - 1, -1.0);
        t.emplace_back(b - 1, a - 1, -1.0);
      }
      if (b > 0) rhs.row(b - 1) += e;
      if (a > 0) rhs.row(a - 1) -= e;
    }
  }
  Eigen::SparseMatrix<double> L(nv - 1, nv - 1);
  L.setFromTriplets(t.begin(), t.end());
  Eigen::SimplicialLLT<Eigen::SparseMatrix<double>> llt(L);
  ASSERT_EQ(llt.info(), Eigen::Success);
  const Eigen::MatrixXd x = llt.solve(rhs);
  EXPECT_NEAR(xyz[0], 0.0, 1e-12);
  double max_diff = 0;
  for (int i = 1; i < nv; ++i) {
    for (int c = 0; c < 3; ++c)
      max_diff = std::max(max_diff, std::abs(xyz[3 * i + c] - x(i - 1, c)));
  }
  EXPECT_LT(max_diff, 1e-8);
}

TEST_F(ToyModelTest, MirroredPoseGivesTheMirroredMesh) {
  const BodyTemplate& body = symmetric().body();
  for (uint32_t seed : {1u, 2u, 3u}) {
    const ShapeParams shape = testutil::RandomShape(symmetric().data(), 6, 0, seed);
    const Pose pose = testutil::RandomPose(17, 0.8, 0.2, seed);
    const absl::StatusOr<Vertices> v = symmetric().Synthesize(shape, pose);
    const absl::StatusOr<Vertices> m = symmetric().Synthesize(shape, MirrorPose(body.parts, pose));
    ASSERT_TRUE(v.ok() && m.ok());
    EXPECT_LT(MaxDistance(MirrorMesh(*v, body.vertex_mirror), *m), 1e-9);
    // And the pose really deforms the body.
    EXPECT_GT(MaxDistance(*v, body.vertices), 0.1);
  }
}

TEST_F(ToyModelTest, MirroredAsymmetryAndPoseGiveTheMirroredMesh) {
  // Antisymmetric components flip sign under the mirror: (β, γ, θ) ↦ (β, −γ, θ_sym).
  const BodyTemplate& body = symmetric().body();
  ShapeParams shape = testutil::RandomShape(symmetric().data(), 6, 3, 9);
  shape.asym_coefficients *= 5.0;
  const Pose pose = testutil::RandomPose(17, 0.6, 0.1, 9);
  const absl::StatusOr<Vertices> v = symmetric().Synthesize(shape, pose);
  ASSERT_TRUE(v.ok());
  ShapeParams flipped = shape;
  flipped.asym_coefficients = -shape.asym_coefficients;
  const absl::StatusOr<Vertices> m = symmetric().Synthesize(flipped, MirrorPose(body.parts, pose));
  ASSERT_TRUE(m.ok());
  EXPECT_LT(MaxDistance(MirrorMesh(*v, body.vertex_mirror), *m), 1e-9);
  // At rest the asymmetric body is asymmetric, the symmetric one is not.
  const Vertices asym_rest = *symmetric().Synthesize(shape, Pose::Rest(17));
  shape.asym_coefficients.resize(0);
  const Vertices sym_rest = *symmetric().Synthesize(shape, Pose::Rest(17));
  EXPECT_LT(SymmetryError(sym_rest, body.vertex_mirror), 1e-12);
  EXPECT_GT(SymmetryError(asym_rest, body.vertex_mirror), 1e-4);
}

TEST_F(ToyModelTest, ShapeComponentsChangeTheBody) {
  // The first component is a uniform scale: +1 σ makes the body about 4% bigger about the root.
  const double sd = std::sqrt(symmetric().data().shape_variances[0]);
  ShapeParams shape;
  shape.coefficients = Eigen::VectorXd::Zero(1);
  shape.coefficients[0] = sd;
  const Vertices v = *symmetric().Synthesize(shape, Pose::Rest(17));
  const Vertices& t = symmetric().body().vertices;
  const double height = v.col(1).maxCoeff() - v.col(1).minCoeff();
  const double rest_height = t.col(1).maxCoeff() - t.col(1).minCoeff();
  EXPECT_NEAR(height / rest_height, 1.04, 1e-4);
}

TEST_F(ToyModelTest, RootOnlyPoseMovesTheBodyRigidly) {
  Pose pose = Pose::Rest(17);
  pose.rotations[0] = Eigen::Vector3d(0.3, -1.2, 0.5);
  pose.translation = Eigen::Vector3d(0.5, -0.2, 1.0);
  const BodyTemplate& body = symmetric().body();
  const Eigen::Isometry3d M0 = PartTransforms(body.parts, body.joints, pose)[0];
  const Vertices expected =
      (body.vertices * M0.linear().transpose()).rowwise() + M0.translation().transpose();
  const absl::StatusOr<Vertices> v = symmetric().Synthesize(ShapeParams{}, pose);
  ASSERT_TRUE(v.ok());
  EXPECT_LT(MaxDistance(*v, expected), 1e-10);
  EXPECT_LT((symmetric().RootCentroid(pose) - M0 * symmetric().RootCentroid(Pose::Rest(17))).norm(),
            1e-12);
  // The skinning path agrees.
  const absl::StatusOr<SkinningRig> rig = symmetric().MakeRig(ShapeParams{});
  ASSERT_TRUE(rig.ok());
  std::vector<float> out(3 * body.num_vertices());
  symmetric().Skin(*rig, pose, out.data());
  EXPECT_LT(MaxDistance(FromFloat(out), expected), 1e-5);
}

// A new root rotation turns every part by the same G and leaves the joints' rotations, which alone
// drive the pose deformations: the synthesised body, posed, shaped and deformed, turns by G about
// its root centroid, which goes where the new pose places it (the fit's rigid steps move the body
// so instead of synthesising it again).
TEST_F(ToyModelTest, ANewRootRotationTurnsAPosedBodyAboutItsRootCentroid) {
  ShapeParams shape;
  shape.coefficients = Eigen::VectorXd::Zero(3);
  shape.coefficients << 0.5, -0.3, 0.2;
  for (int i = 0; i < 3; ++i) {
    shape.coefficients[i] *= std::sqrt(symmetric().data().shape_variances[i]);
  }
  Pose pose = Pose::Rest(17);
  for (int b = 1; b < 17; ++b) pose.rotations[b] = Eigen::Vector3d(0.05 * b, -0.3, 0.02 * (b % 5));
  pose.rotations[0] = Eigen::Vector3d(0.2, 0.1, -0.4);
  pose.translation = Eigen::Vector3d(0.1, 0.9, -0.3);
  Pose turned = pose;
  turned.rotations[0] = Eigen::Vector3d(-0.7, 1.1, 0.3);
  turned.translation = Eigen::Vector3d(-0.4, 1.2, 0.6);
  const Vertices before = *symmetric().Synthesize(shape, pose);
  const Vertices after = *symmetric().Synthesize(shape, turned);
  const Eigen::Matrix3d G =
      AxisAngleToMatrix(turned.rotations[0]) * AxisAngleToMatrix(pose.rotations[0]).transpose();
  const Eigen::RowVector3d from = symmetric().RootCentroid(pose).transpose();
  const Eigen::RowVector3d to = symmetric().RootCentroid(turned).transpose();
  const Vertices expected = ((before.rowwise() - from) * G.transpose()).rowwise() + to;
  EXPECT_LT(MaxDistance(after, expected), 1e-10);
  // Not trivially: the joints' rotations and the shape moved the body off the rigidly turned
  // template, and the turn is large.
  Pose root_only = Pose::Rest(17);
  root_only.rotations[0] = turned.rotations[0];
  root_only.translation = turned.translation;
  const Vertices rigid_template = *symmetric().Synthesize(ShapeParams{}, root_only);
  EXPECT_GT(MaxDistance(after, rigid_template), 0.02);
  EXPECT_GT(MaxDistance(after, before), 0.3);
}

TEST_F(ToyModelTest, BendingTheLeftElbowMovesOnlyTheLeftForearmAndHand) {
  const BodyTemplate& body = symmetric().body();
  Pose pose = Pose::Rest(17);
  pose.rotations[6] = Eigen::Vector3d(0, 0, 1.2);  // forearm.L about z: the hand goes up
  const Vertices v = *symmetric().Synthesize(ShapeParams{}, pose);
  const Vertices d = v - body.vertices;
  double max_right = 0, max_left_hand = 0;
  for (int i = 0; i < body.num_vertices(); ++i) {
    const double moved = d.row(i).norm();
    if (body.vertices(i, 0) < -0.1) max_right = std::max(max_right, moved);
    if (body.vertices(i, 0) > 0.75) max_left_hand = std::max(max_left_hand, moved);
  }
  EXPECT_LT(max_right, 0.01);
  EXPECT_GT(max_left_hand, 0.2);
  // The hand goes up (+y) for a positive rotation about z at the left elbow.
  const Vertices joints = symmetric().RegressJoints(v);
  EXPECT_GT(joints(7, 1), body.joints(7, 1) + 0.1);
}

TEST_F(ToyModelTest, FacePoseDeformationsAndShapes) {
  const BodyTemplate& body = symmetric().body();
  const ModelData& data = symmetric().data();
  FaceMatrices Q, R;
  symmetric().FacePoseDeformations(Pose::Rest(17), &Q, &R);
  ASSERT_EQ(Q.rows(), body.num_faces());
  Eigen::Matrix<double, 1, 9> identity;
  identity << 1, 0, 0, 0, 1, 0, 0, 0, 1;
  for (int f = 0; f < body.num_faces(); ++f) {
    ASSERT_LT((Q.row(f) - identity).norm(), 1e-7) << f;
    ASSERT_LT((R.row(f) - identity).norm(), 1e-12) << f;
  }
  // A face rigidly in one part rotates with that part's world rotation.
  const Pose pose = testutil::RandomPose(17, 1.0, 0.0, 4);
  symmetric().FacePoseDeformations(pose, &Q, &R);
  const auto world = WorldRotations(body.parts, pose);
  int checked = 0;
  for (int f = 0; f < body.num_faces(); ++f) {
    if (data.blend_parts(f, 1) >= 0) continue;
    const Eigen::Matrix<double, 3, 3, Eigen::RowMajor> r =
        Eigen::Map<const Eigen::Matrix<double, 3, 3, Eigen::RowMajor>>(R.row(f).data());
    EXPECT_LT((r - world[data.blend_parts(f, 0)]).norm(), 1e-12);
    ++checked;
  }
  EXPECT_GT(checked, body.num_faces() / 3);
  // Q changes with the pose (random pose coefficients), but stays near identity.
  EXPECT_GT((Q.rowwise() - identity).rowwise().norm().maxCoeff(), 1e-3);
  EXPECT_LT((Q.rowwise() - identity).rowwise().norm().maxCoeff(), 0.5);
  // An invalid pose leaves empty outputs.
  symmetric().FacePoseDeformations(Pose::Rest(3), &Q, &R);
  EXPECT_EQ(Q.rows(), 0);
  EXPECT_EQ(R.rows(), 0);

  ShapeParams shape;
  shape.coefficients = Eigen::Vector2d(3.0, -2.0);
  const absl::StatusOr<FaceMatrices> S = symmetric().FaceShapes(shape);
  ASSERT_TRUE(S.ok());
  for (int f : {0, 100, 2001}) {
    for (int e = 0; e < 9; ++e) {
      const double expected = data.shape_mean(f, e) + 3.0 * data.shape_basis(0, 9 * f + e) -
                              2.0 * data.shape_basis(1, 9 * f + e);
      EXPECT_NEAR((*S)(f, e), expected, 1e-6);
    }
  }
  EXPECT_EQ(vertex().FaceShapes(ShapeParams{}).status().code(),
            absl::StatusCode::kFailedPrecondition);
}

// Q_f by mirror pairs (one face's coefficients serve both faces) is bit for bit Q_f face by face
// (the per-face list path), in FacePoseDeformations and in Synthesize; a model whose mirror
// coefficients are not exact mirror images is evaluated face by face.
TEST(BodyModelPoseMirrorTest, PairedPoseDeformationsKeepTheBitsOfFaceByFace) {
  testutil::ToyModelOptions o;
  o.num_shape_components = 4;
  o.num_asym_components = 2;
  o.pose_coeff_scale = 0.05;
  o.seed = 11;
  const ModelData data = testutil::MakeToyModelData(o);
  const auto exact = MustCreate(data);
  ASSERT_TRUE(exact->pose_mirror_exact());
  const int nf = exact->num_faces();
  // A mirror face g with pose terms in slot 0 and an unused last slot.
  int g = -1;
  for (int f = 0; f < nf && g < 0; ++f) {
    const int m = data.body.face_mirror[f];
    if (m > f && data.face_joints(m, 0) >= 0 && data.face_joints(m, kJointsPerFace - 1) < 0) g = m;
  }
  ASSERT_GE(g, 0);
  // Broken in a used slot: Q_g changes. Broken in the unused slot: no Q changes, but the model is
  // no longer mirror-exact, so it is evaluated face by face.
  ModelData broken_data = data, unpaired_data = data;
  broken_data.pose_coeffs(g, 9 + 4) += 0.25f;
  unpaired_data.pose_coeffs(g, 9 + 9 * kFeaturesPerJoint * (kJointsPerFace - 1) + 4) += 0.25f;
  const auto broken = MustCreate(broken_data);
  const auto unpaired = MustCreate(unpaired_data);
  EXPECT_FALSE(broken->pose_mirror_exact());
  EXPECT_FALSE(unpaired->pose_mirror_exact());

  std::vector<int> every(nf);
  std::iota(every.begin(), every.end(), 0);
  const auto same_bits = [](const FaceMatrices& a, const FaceMatrices& b) {
    return a.rows() == b.rows() &&
           std::memcmp(a.data(), b.data(), sizeof(double) * static_cast<size_t>(a.size())) == 0;
  };
  ShapeParams shape;
  shape.coefficients = Eigen::Vector4d(1.0, -0.5, 0.25, 2.0);
  shape.asym_coefficients = Eigen::Vector2d(0.5, -1.0);
  for (const uint32_t seed : {3u, 4u, 5u}) {
    const Pose pose = testutil::RandomPose(exact->num_parts(), 0.8, 0.05, seed);
    FaceMatrices Q[3], R[3];
    const BodyModel* models[3] = {exact.get(), broken.get(), unpaired.get()};
    for (int k = 0; k < 3; ++k) {
      models[k]->FacePoseDeformations(pose, &Q[k], &R[k]);
      FaceMatrices Qf = FaceMatrices::Zero(nf, 9), Rf = FaceMatrices::Zero(nf, 9);
      models[k]->FacePoseDeformations(pose, every, &Qf, &Rf);
      EXPECT_TRUE(same_bits(Q[k], Qf)) << "model " << k << ", seed " << seed;
      EXPECT_TRUE(same_bits(R[k], Rf)) << "model " << k << ", seed " << seed;
    }
    // The pose terms are in play, and the broken face follows its own coefficients.
    EXPECT_GT((Q[0].rowwise() - Q[0].row(0)).rowwise().norm().maxCoeff(), 1e-3);
    EXPECT_GT((Q[1].row(g) - Q[0].row(g)).norm(), 1e-4) << seed;
    EXPECT_TRUE(same_bits(Q[0], Q[2])) << seed;
    // Synthesis by pairs and face by face: the same vertices, bit for bit.
    const absl::StatusOr<Vertices> paired = exact->Synthesize(shape, pose);
    const absl::StatusOr<Vertices> by_face = unpaired->Synthesize(shape, pose);
    ASSERT_TRUE(paired.ok() && by_face.ok());
    EXPECT_EQ(std::memcmp(paired->data(), by_face->data(), sizeof(double) * paired->size()), 0);
  }
}

// Deforming only the faces that depend on the turned parts gives what deforming every face gives,
// and the faces left out are exactly the ones the turn does not change (the wrist search's
// candidates turn the forearms and hands this way).
TEST_F(ToyModelTest, FacePoseDeformationsOfTheFacesDependingOnTurnedParts) {
  const BodyModel& m = symmetric();
  const PartTree& tree = m.body().parts;
  const int forearm = tree.Find("forearm.L"), hand = tree.Find("hand.L");
  ASSERT_GE(forearm, 0);
  ASSERT_GE(hand, 0);
  const Pose before = testutil::RandomPose(m.num_parts(), 0.5, 0.0, 9);
  Pose after = before;
  after.rotations[forearm] += Eigen::Vector3d(0.4, -0.1, 0.2);
  after.rotations[hand] += Eigen::Vector3d(-0.3, 0.5, 0.1);
  FaceMatrices Q0, R0, Q1, R1;
  m.FacePoseDeformations(before, &Q0, &R0);
  m.FacePoseDeformations(after, &Q1, &R1);
  const std::vector<int> faces = m.FacesDependingOn({forearm, hand});
  ASSERT_FALSE(faces.empty());
  EXPECT_LT(faces.size(), static_cast<size_t>(m.num_faces() / 4));
  EXPECT_TRUE(std::is_sorted(faces.begin(), faces.end()));
  std::vector<char> listed(m.num_faces(), 0);
  for (const int f : faces) listed[f] = 1;
  int changed = 0;
  for (int f = 0; f < m.num_faces(); ++f) {
    const bool differs = Q0.row(f) != Q1.row(f) || R0.row(f) != R1.row(f);
    changed += differs;
    if (!listed[f]) {
      EXPECT_FALSE(differs) << "face " << f << " changed but is not listed";
    }
  }
  EXPECT_GT(changed, 0);
  FaceMatrices Q = Q0, R = R0;
  m.FacePoseDeformations(after, faces, &Q, &R);
  EXPECT_TRUE(Q == Q1);
  EXPECT_TRUE(R == R1);
  EXPECT_TRUE(m.FacesDependingOn({}).empty());

  // Bad input leaves both matrices as they were.
  FaceMatrices Qb = Q0, Rb = R0;
  m.FacePoseDeformations(Pose::Rest(3), faces, &Qb, &Rb);
  EXPECT_TRUE(Qb == Q0 && Rb == R0);
  m.FacePoseDeformations(after, {0, m.num_faces()}, &Qb, &Rb);
  EXPECT_TRUE(Qb == Q0 && Rb == R0);
  FaceMatrices short_q(3, 9), short_r(3, 9);
  short_q.setZero();
  short_r.setZero();
  m.FacePoseDeformations(after, {0}, &short_q, &short_r);
  EXPECT_TRUE(short_q.isZero() && short_r.isZero());
}

TEST(BodyModelTest, MirrorTiedAndUntiedShapeSpacesAgree) {
  // An exactly mirror-tied shape space is applied through its compact half; breaking the tie by
  // one float ulp in one entry takes the general path. Both must give the same face shapes.
  testutil::ToyModelOptions o;
  o.num_shape_components = 5;
  o.num_asym_components = 2;
  ModelData tied = testutil::MakeToyModelData(o);
  ModelData untied = tied;
  untied.shape_basis(4, 9 * 17 + 1) = std::nextafter(untied.shape_basis(4, 9 * 17 + 1), 1.0f);
  const auto a = MustCreate(std::move(tied));
  const auto b = MustCreate(std::move(untied));
  ASSERT_TRUE(a && b);
  ShapeParams shape = testutil::RandomShape(a->data(), 4, 2, 3);
  const FaceMatrices sa = *a->FaceShapes(shape);
  const FaceMatrices sb = *b->FaceShapes(shape);
  EXPECT_LT((sa - sb).cwiseAbs().maxCoeff(), 1e-6);
  const Pose pose = testutil::RandomPose(17, 0.5, 0.0, 3);
  EXPECT_LT(MaxDistance(*a->Synthesize(shape, pose), *b->Synthesize(shape, pose)), 1e-6);
}

TEST_F(ToyModelTest, ValidateParamsNamesTheBadField) {
  const BodyModel& m = symmetric();
  const Pose rest = Pose::Rest(17);
  auto expect = [&](const ShapeParams& s, const Pose& p, const std::string& needle) {
    const absl::Status st = m.ValidateParams(s, p);
    EXPECT_EQ(st.code(), absl::StatusCode::kInvalidArgument) << needle;
    EXPECT_THAT(std::string(st.message()), HasSubstr(needle));
    EXPECT_EQ(m.Synthesize(s, p).status(), st);
  };
  EXPECT_TRUE(m.ValidateParams(ShapeParams{}, rest).ok());
  ShapeParams s;
  s.coefficients = Eigen::VectorXd::Zero(7);
  expect(s, rest, "shape.coefficients: 7 given, but the model has 6");
  s.coefficients = Eigen::VectorXd::Zero(6);
  s.coefficients[2] = kNaN;
  expect(s, rest, "shape.coefficients[2] is not finite");
  s.coefficients = Eigen::VectorXd::Zero(6);
  s.asym_coefficients = Eigen::VectorXd::Zero(4);
  expect(s, rest, "shape.asym_coefficients: 4 given, but the model has 3");
  s.asym_coefficients = Eigen::VectorXd::Constant(1, std::numeric_limits<double>::infinity());
  expect(s, rest, "shape.asym_coefficients[0] is not finite");
  expect(ShapeParams{}, Pose::Rest(16), "pose.rotations: expected 17 (one per part), got 16");
  Pose p = rest;
  p.rotations[9].y() = kNaN;
  expect(ShapeParams{}, p, "pose.rotations[9] is not finite");
  p = rest;
  p.translation.z() = kNaN;
  expect(ShapeParams{}, p, "pose.translation is not finite");
  s = ShapeParams{};
  s.coefficients = Eigen::VectorXd::Zero(8);
  EXPECT_EQ(m.MakeRig(s).status().code(), absl::StatusCode::kInvalidArgument);
  EXPECT_EQ(m.FaceShapes(s).status().code(), absl::StatusCode::kInvalidArgument);
}

TEST_F(ToyModelTest, SkinningAtRestGivesTheRestMesh) {
  for (const BodyModel* m : {&symmetric(), &vertex()}) {
    const ShapeParams shape = testutil::RandomShape(m->data(), 6, 0, 3);
    const absl::StatusOr<SkinningRig> rig = m->MakeRig(shape);
    ASSERT_TRUE(rig.ok()) << rig.status();
    const Vertices rest = *m->Synthesize(shape, Pose::Rest(17));
    EXPECT_LT(MaxDistance(rig->rest.cast<double>(), rest), 1e-6);
    EXPECT_LT(MaxDistance(rig->joints, m->RegressJoints(rest)), 1e-12);
    std::vector<float> out(3 * m->num_vertices(), -1.0f);
    m->Skin(*rig, Pose::Rest(17), out.data());
    EXPECT_LT(MaxDistance(FromFloat(out), rest), 1e-6);
    // A wrong pose size writes nothing.
    std::vector<float> untouched(3 * m->num_vertices(), -7.0f);
    m->Skin(*rig, Pose::Rest(5), untouched.data());
    EXPECT_EQ(untouched[0], -7.0f);
  }
}

TEST_F(ToyModelTest, RegressingTheTemplateGivesItsJoints) {
  const BodyTemplate& body = symmetric().body();
  EXPECT_LT(MaxDistance(symmetric().RegressJoints(body.vertices), body.joints), 1e-6);
  EXPECT_EQ(symmetric().RegressJoints(Vertices(5, 3)).rows(), 0);
}

TEST_F(ToyModelTest, SkinningMirroredPoseGivesTheMirroredMesh) {
  const BodyTemplate& body = symmetric().body();
  for (const BodyModel* m : {&symmetric(), &vertex()}) {
    const ShapeParams shape = testutil::RandomShape(m->data(), 6, 0, 11);
    const absl::StatusOr<SkinningRig> rig = m->MakeRig(shape);
    ASSERT_TRUE(rig.ok());
    const Pose pose = testutil::RandomPose(17, 1.0, 0.3, 12);
    std::vector<float> a(3 * m->num_vertices()), b(3 * m->num_vertices());
    m->Skin(*rig, pose, a.data());
    m->Skin(*rig, MirrorPose(body.parts, pose), b.data());
    EXPECT_LT(MaxDistance(MirrorMesh(FromFloat(a), body.vertex_mirror), FromFloat(b)), 1e-5);
  }
}

TEST_F(ToyModelTest, SkinningFollowsTheSynthesisedPoseApproximately) {
  // LBS and the stitched BlendSCAPE surface are different models, but they agree on where the
  // parts go: the mean vertex distance stays at the centimetre level for moderate poses.
  const ShapeParams shape = testutil::RandomShape(symmetric().data(), 6, 0, 2);
  const absl::StatusOr<SkinningRig> rig = symmetric().MakeRig(shape);
  ASSERT_TRUE(rig.ok());
  const Pose pose = testutil::RandomPose(17, 0.4, 0.1, 5);
  std::vector<float> out(3 * symmetric().num_vertices());
  symmetric().Skin(*rig, pose, out.data());
  const Vertices synthesized = *symmetric().Synthesize(shape, pose);
  const double mean = (FromFloat(out) - synthesized).rowwise().norm().mean();
  EXPECT_LT(mean, 0.02);
}

TEST_F(ToyModelTest, VertexModelMirrorsAndPoses) {
  const BodyTemplate& body = vertex().body();
  const ShapeParams shape = testutil::RandomShape(vertex().data(), 6, 0, 4);
  const Pose pose = testutil::RandomPose(17, 0.8, 0.2, 4);
  const Vertices v = *vertex().Synthesize(shape, pose);
  const Vertices m = *vertex().Synthesize(shape, MirrorPose(body.parts, pose));
  // Float precision: the correctives of mirrored joints are summed in a different order.
  EXPECT_LT(MaxDistance(MirrorMesh(v, body.vertex_mirror), m), 1e-6);
  // Pose correctives make the synthesis differ slightly from plain skinning.
  const SkinningRig rig = *vertex().MakeRig(shape);
  std::vector<float> out(3 * vertex().num_vertices());
  vertex().Skin(rig, pose, out.data());
  const double diff = MaxDistance(FromFloat(out), v);
  EXPECT_GT(diff, 1e-4);
  EXPECT_LT(diff, 0.1);
}

// --- Create() rejects inconsistent data, naming the field.

class CreateRejectsTest : public ::testing::Test {
 protected:
  static void SetUpTestSuite() {
    testutil::ToyModelOptions o;
    o.num_shape_components = 2;
    o.num_asym_components = 1;
    base_ = new ModelData(testutil::MakeToyModelData(o));
    o.variant = Variant::kVertex;
    vertex_base_ = new ModelData(testutil::MakeToyModelData(o));
  }
  static void TearDownTestSuite() {
    delete base_;
    delete vertex_base_;
  }
  void Expect(const std::function<void(ModelData&)>& corrupt, const std::string& needle,
              bool vertex_model = false) {
    ModelData d = vertex_model ? *vertex_base_ : *base_;
    corrupt(d);
    const auto r = BodyModel::Create(std::move(d));
    ASSERT_FALSE(r.ok()) << needle;
    EXPECT_EQ(r.status().code(), absl::StatusCode::kInvalidArgument);
    EXPECT_THAT(std::string(r.status().message()), HasSubstr(needle));
  }
  static ModelData* base_;
  static ModelData* vertex_base_;
};
ModelData* CreateRejectsTest::base_ = nullptr;
ModelData* CreateRejectsTest::vertex_base_ = nullptr;

TEST_F(CreateRejectsTest, TemplateProblems) {
  Expect([](ModelData& d) { d.body.vertices(0, 0) += 0.01; }, "body.vertex_mirror[");
  Expect([](ModelData& d) { d.body.parts.parent[2] = 4; }, "body.parts.parent[2] = 4");
  Expect([](ModelData& d) { d.variant = static_cast<Variant>(9); }, "variant: unknown value 9");
  Expect(
      [](ModelData& d) {
        // An extra vertex on the midline, in no face: the template is still symmetric, but the
        // stitching system would be singular.
        const int n = d.body.num_vertices();
        d.body.vertices.conservativeResize(n + 1, 3);
        d.body.vertices.row(n) << 0.0, 3.0, 0.0;
        d.body.vertex_mirror.push_back(n);
        d.body.skin_weights.push_back({{0, 1.0}});
      },
      "2 connected components");
}

TEST_F(CreateRejectsTest, BlendWeights) {
  Expect([](ModelData& d) { d.blend_parts.conservativeResize(10, kMaxBlendParts); },
         "blend_parts: expected");
  Expect([](ModelData& d) { d.blend_parts(5, 0) = 17; }, "blend_parts(5, 0) = 17 is out of range");
  Expect([](ModelData& d) { d.blend_weights(5, 0) += 0.1f; }, "blend_weights(5): weights sum to");
  Expect([](ModelData& d) { d.blend_weights(5, 0) = -1; }, "must be finite and >= 0");
  Expect(
      [](ModelData& d) {
        int f = 0;
        while (d.blend_parts(f, 1) < 0) ++f;
        d.blend_parts(f, 1) = d.blend_parts(f, 0);
      },
      "appears twice");
  Expect(
      [](ModelData& d) {
        int f = 0;
        while (d.blend_parts(f, 3) >= 0) ++f;
        d.blend_weights(f, 3) = 0.5f;
      },
      "an unused slot");
  Expect(
      [](ModelData& d) {
        d.variant = Variant::kScape;
        d.asym_basis.resize(0, 0);
        d.asym_variances.resize(0);
      },
      "one-hot");
}

TEST_F(CreateRejectsTest, PoseAndShapeCoefficients) {
  Expect([](ModelData& d) { d.face_joints(3, 0) = 0; }, "face_joints(3, 0) = 0: the root part");
  Expect([](ModelData& d) { d.face_joints(3, 1) = 30; }, "face_joints(3, 1) = 30 is out of range");
  Expect([](ModelData& d) { d.pose_coeffs.conservativeResize(7, kQCoeffsPerFace); },
         "pose_coeffs: expected");
  Expect([](ModelData& d) { d.pose_coeffs(4, 20) = std::nanf(""); },
         "pose_coeffs(4, 20) is not finite");
  Expect([](ModelData& d) { d.shape_mean.conservativeResize(3, 9); }, "shape_mean: expected");
  Expect([](ModelData& d) { d.shape_basis.conservativeResize(2, 30); }, "shape_basis: expected");
  Expect([](ModelData& d) { d.shape_basis(1, 7) = std::nanf(""); },
         "shape_basis(1, 7) is not finite");
  Expect([](ModelData& d) { d.shape_variances.conservativeResize(1); },
         "shape_variances: expected 2 entries");
  Expect([](ModelData& d) { d.shape_variances[1] = -1; }, "shape_variances(1) = -1");
  Expect([](ModelData& d) { d.asym_variances.resize(0); }, "asym_variances: expected 1");
  Expect([](ModelData& d) { d.variant = Variant::kBlend; }, "asym_basis: only kSymmetric models");
}

TEST_F(CreateRejectsTest, JointRegressor) {
  Expect([](ModelData& d) { d.joint_regressor[3].part = -1; },
         "joint_regressor[3].part = -1 is out of range");
  Expect([](ModelData& d) { d.joint_regressor[3].vertex = 1 << 30; }, "joint_regressor[3].vertex");
  Expect([](ModelData& d) { d.joint_regressor[3].weight *= 2; }, "joint_regressor: the weights of");
  Expect(
      [](ModelData& d) {
        std::vector<ModelData::RegressorEntry> kept;
        for (const auto& e : d.joint_regressor) {
          if (e.part != 9) kept.push_back(e);
        }
        d.joint_regressor = kept;
      },
      "joint_regressor: part 9 (forearm.R) has no entries");
}

TEST_F(CreateRejectsTest, VertexModelFields) {
  Expect([](ModelData& d) { d.vertex_basis.conservativeResize(2, 12); }, "vertex_basis: expected",
         true);
  Expect([](ModelData& d) { d.vertex_mean_offset.conservativeResize(1, 3); },
         "vertex_mean_offset: expected", true);
  Expect(
      [](ModelData& d) { d.vertex_pose_basis.conservativeResize(9, d.vertex_pose_basis.cols()); },
      "vertex_pose_basis: expected 0 or 9 * (17 - 1) = 144", true);
  Expect([](ModelData& d) { d.shape_basis.resize(1, 9 * d.body.num_faces()); },
         "shape_basis: a kVertex model", true);
  Expect([](ModelData& d) { d.shape_variances.conservativeResize(5); }, "shape_variances", true);
}

// --- Timings (run with --gtest_also_run_disabled_tests): a toy at realistic size. Reports the
// median thread CPU time (the machine may be shared) and the median wall time.

double ThreadCpuMs() {
  timespec t;
  clock_gettime(CLOCK_THREAD_CPUTIME_ID, &t);
  return 1e3 * static_cast<double>(t.tv_sec) + 1e-6 * static_cast<double>(t.tv_nsec);
}

std::string Timing(const std::function<void()>& fn, int reps, int inner = 1) {
  std::vector<double> cpu, wall;
  for (int r = 0; r < reps; ++r) {
    const double c0 = ThreadCpuMs();
    const auto w0 = std::chrono::steady_clock::now();
    for (int i = 0; i < inner; ++i) fn();
    wall.push_back(
        std::chrono::duration<double, std::milli>(std::chrono::steady_clock::now() - w0).count() /
        inner);
    cpu.push_back((ThreadCpuMs() - c0) / inner);
  }
  std::sort(cpu.begin(), cpu.end());
  std::sort(wall.begin(), wall.end());
  char buf[96];
  std::snprintf(buf, sizeof(buf), "%.3f ms CPU, %.3f ms wall", cpu[cpu.size() / 2],
                wall[wall.size() / 2]);
  return buf;
}

TEST(BodyModelBenchmark, DISABLED_SynthesisAndSkinningTimings) {
  testutil::ToyModelOptions o;
  o.resolution = 2;  // 16,314 vertices, 32,624 faces
  o.num_shape_components = 0;
  ModelData data = testutil::MakeToyModelData(o);
  const int nf = data.body.num_faces();
  // Timing only needs the sizes: 300 components of small random numbers, mirror-tied like a
  // trained symmetric model (S_{σf} = A S_f A).
  std::mt19937 rng(1);
  std::uniform_real_distribution<float> u(-1e-3f, 1e-3f);
  const float sign[9] = {1, -1, -1, -1, 1, 1, -1, 1, 1};
  data.shape_basis.resize(300, 9 * nf);
  for (int r = 0; r < 300; ++r) {
    for (int f = 0; f < nf; ++f) {
      const int g = data.body.face_mirror[f];
      if (g < f) continue;
      for (int e = 0; e < 9; ++e) {
        data.shape_basis(r, 9 * f + e) = u(rng);
        data.shape_basis(r, 9 * g + e) = sign[e] * data.shape_basis(r, 9 * f + e);
      }
    }
  }
  data.shape_variances = Eigen::VectorXf::Ones(300);
  ModelData untied = data;
  untied.shape_basis(0, 1) += 1e-4f;
  const double c0 = ThreadCpuMs();
  const auto model = MustCreate(std::move(data));
  const double create_ms = ThreadCpuMs() - c0;
  const auto untied_model = MustCreate(std::move(untied));
  ASSERT_NE(model, nullptr);
  const Pose pose = testutil::RandomPose(17, 0.5, 0.1, 1);
  for (int k : {0, 10, 300}) {
    ShapeParams shape;
    shape.coefficients = Eigen::VectorXd::Constant(k, 0.5);
    std::printf("Synthesize, %d components, %d faces: %s\n", k, nf,
                Timing([&] { (void)model->Synthesize(shape, pose); }, 15).c_str());
  }
  ShapeParams shape300;
  shape300.coefficients = Eigen::VectorXd::Constant(300, 0.5);
  std::printf("Synthesize, 300 components, shape space not mirror-tied: %s\n",
              Timing([&] { (void)untied_model->Synthesize(shape300, pose); }, 9).c_str());
  FaceEdges edges(nf, 6);
  edges.setRandom();
  std::printf("Stitch: %s\n",
              Timing([&] { (void)model->Stitch(edges, Eigen::Vector3d::Zero()); }, 15).c_str());
  ShapeParams shape;
  shape.coefficients = Eigen::VectorXd::Constant(10, 0.5);
  const SkinningRig rig = *model->MakeRig(shape);
  std::vector<float> out(3 * model->num_vertices());
  std::printf("Skin, %d vertices: %s\n", model->num_vertices(),
              Timing([&] { model->Skin(rig, pose, out.data()); }, 21, 100).c_str());
  std::printf("Create (validate + factor): %.1f ms CPU\n", create_ms);
}

}  // namespace
}  // namespace symscape
