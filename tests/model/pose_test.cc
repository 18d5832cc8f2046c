#include "symscape/pose.h"

#include <cmath>
#include <limits>
#include <random>
#include <string>

#include "gmock/gmock.h"
#include "gtest/gtest.h"
#include "testutil/toy_body.h"

namespace symscape {
namespace {

using ::testing::HasSubstr;

constexpr double kPi = 3.14159265358979323846;

Eigen::Vector3d RandomUnit(std::mt19937& rng) {
  std::normal_distribution<double> normal;
  return Eigen::Vector3d(normal(rng), normal(rng), normal(rng)).normalized();
}

TEST(AxisAngleTest, ZeroIsIdentityExactly) {
  EXPECT_EQ(AxisAngleToMatrix(Eigen::Vector3d::Zero()), Eigen::Matrix3d::Identity());
  EXPECT_EQ(MatrixToAxisAngle(Eigen::Matrix3d::Identity()), Eigen::Vector3d::Zero());
}

TEST(AxisAngleTest, MatchesEigenAngleAxis) {
  std::mt19937 rng(3);
  for (int n = 0; n < 200; ++n) {
    const Eigen::Vector3d axis = RandomUnit(rng);
    const double angle = std::uniform_real_distribution<double>(0.0, kPi)(rng);
    const Eigen::Matrix3d expected = Eigen::AngleAxisd(angle, axis).toRotationMatrix();
    EXPECT_LT((AxisAngleToMatrix(angle * axis) - expected).norm(), 1e-14);
  }
}

TEST(AxisAngleTest, RoundTripsAcrossTheRangeIncludingNearZeroAndPi) {
  std::mt19937 rng(5);
  const double angles[] = {0.0,  1e-300, 1e-12,      1e-8,           1e-6,       1e-5,
                           1e-3, 0.1,    1.0,        kPi / 2 - 1e-9, kPi / 2,    kPi / 2 + 1e-9,
                           2.0,  3.0,    kPi - 1e-3, kPi - 1e-6,     kPi - 1e-9, kPi - 1e-12};
  for (double angle : angles) {
    for (int n = 0; n < 20; ++n) {
      const Eigen::Vector3d w = angle * RandomUnit(rng);
      const Eigen::Matrix3d R = AxisAngleToMatrix(w);
      EXPECT_LT((R * R.transpose() - Eigen::Matrix3d::Identity()).norm(), 1e-14);
      EXPECT_NEAR(R.determinant(), 1.0, 1e-14);
      const Eigen::Vector3d back = MatrixToAxisAngle(R);
      // Relative accuracy near zero, absolute elsewhere (including just below π, where the
      // vector is still unique).
      const double tol = angle < 1e-3 ? 1e-10 * angle : 1e-13;
      EXPECT_LE((back - w).norm(), tol)
          << "angle " << angle << " w " << w.transpose() << " back " << back.transpose();
      EXPECT_LT((AxisAngleToMatrix(back) - R).norm(), 1e-13) << "angle " << angle;
    }
  }
}

TEST(AxisAngleTest, ExactlyPiGivesAValidAxis) {
  for (const Eigen::Vector3d& axis :
       {Eigen::Vector3d(1, 0, 0), Eigen::Vector3d(0, 1, 0), Eigen::Vector3d(0, 0, 1),
        Eigen::Vector3d(1, 2, -2).normalized()}) {
    const Eigen::Matrix3d R = Eigen::AngleAxisd(kPi, axis).toRotationMatrix();
    const Eigen::Vector3d w = MatrixToAxisAngle(R);
    EXPECT_NEAR(w.norm(), kPi, 1e-12);
    EXPECT_NEAR(std::abs(w.normalized().dot(axis)), 1.0, 1e-12);
    EXPECT_LT((AxisAngleToMatrix(w) - R).norm(), 1e-12);
  }
}

TEST(AxisAngleTest, AnglesAbovePiWrapToTheShortRotation) {
  const Eigen::Vector3d axis = Eigen::Vector3d(0, 0, 1);
  const Eigen::Vector3d w = MatrixToAxisAngle(AxisAngleToMatrix(1.5 * kPi * axis));
  EXPECT_LT((w - (-0.5 * kPi) * axis).norm(), 1e-12);
}

TEST(AxisAngleTest, MirroredInputGivesExactlyMirroredMatrix) {
  std::mt19937 rng(7);
  const Eigen::Matrix3d A = MirrorMatrix();
  for (int n = 0; n < 50; ++n) {
    const Eigen::Vector3d w = 2.5 * RandomUnit(rng);
    const Eigen::Matrix3d R = AxisAngleToMatrix(w);
    const Eigen::Matrix3d Rm = AxisAngleToMatrix(Eigen::Vector3d(w.x(), -w.y(), -w.z()));
    EXPECT_EQ(Rm, A * R * A);
  }
}

TEST(PoseTest, VectorRoundTrip) {
  const Pose pose = testutil::RandomPose(17, 1.0, 0.5, 11);
  const Eigen::VectorXd v = pose.ToVector();
  ASSERT_EQ(v.size(), 54);
  EXPECT_EQ(v.segment<3>(3 * 4), pose.rotations[4]);
  EXPECT_EQ(v.tail<3>(), pose.translation);
  const absl::StatusOr<Pose> back = Pose::FromVector(v, 17);
  ASSERT_TRUE(back.ok()) << back.status();
  EXPECT_EQ(back->ToVector(), v);
}

TEST(PoseTest, FromVectorRejectsBadInput) {
  const Eigen::VectorXd v = Pose::Rest(17).ToVector();
  {
    const auto r = Pose::FromVector(v.head(50), 17);
    EXPECT_EQ(r.status().code(), absl::StatusCode::kInvalidArgument);
    EXPECT_THAT(std::string(r.status().message()), HasSubstr("expected 3 * 17 + 3 = 54"));
  }
  {
    Eigen::VectorXd bad = v;
    bad[13] = std::numeric_limits<double>::quiet_NaN();
    const auto r = Pose::FromVector(bad, 17);
    EXPECT_EQ(r.status().code(), absl::StatusCode::kInvalidArgument);
    EXPECT_THAT(std::string(r.status().message()), HasSubstr("pose[13] (rotation of part 4, y)"));
  }
  {
    Eigen::VectorXd bad = v;
    bad[52] = std::numeric_limits<double>::infinity();
    const auto r = Pose::FromVector(bad, 17);
    EXPECT_THAT(std::string(r.status().message()), HasSubstr("translation y"));
  }
  EXPECT_EQ(Pose::FromVector(v, 0).status().code(), absl::StatusCode::kInvalidArgument);
}

TEST(PoseTest, RestPoseIsIdentity) {
  const PartTree tree = DefaultPartTree();
  const BodyTemplate toy = testutil::MakeToyTemplate();
  const Pose rest = Pose::Rest(tree.size());
  for (const Eigen::Matrix3d& R : WorldRotations(tree, rest)) {
    EXPECT_EQ(R, Eigen::Matrix3d::Identity());
  }
  for (const Eigen::Isometry3d& M : PartTransforms(tree, toy.joints, rest)) {
    EXPECT_LT((M.matrix() - Eigen::Matrix4d::Identity()).norm(), 1e-15);
  }
}

TEST(PoseTest, WorldRotationsComposeDownTheTree) {
  const PartTree tree = DefaultPartTree();
  const Pose pose = testutil::RandomPose(tree.size(), 1.2, 0.0, 13);
  const auto world = WorldRotations(tree, pose);
  EXPECT_LT((world[0] - AxisAngleToMatrix(pose.rotations[0])).norm(), 1e-15);
  // hand.L = pelvis · abdomen · chest · upperarm.L · forearm.L · hand.L
  Eigen::Matrix3d expected = Eigen::Matrix3d::Identity();
  for (int b : {0, 1, 2, 5, 6, 7}) expected = expected * AxisAngleToMatrix(pose.rotations[b]);
  EXPECT_LT((world[7] - expected).norm(), 1e-14);
}

TEST(PoseTest, ForwardKinematicsPreservesBoneLengthsAndKeepsJointsConnected) {
  const PartTree tree = DefaultPartTree();
  const BodyTemplate toy = testutil::MakeToyTemplate();
  for (uint32_t seed = 0; seed < 5; ++seed) {
    const Pose pose = testutil::RandomPose(tree.size(), 2.0, 1.0, seed);
    const auto M = PartTransforms(tree, toy.joints, pose);
    const auto world = WorldRotations(tree, pose);
    for (int b = 0; b < tree.size(); ++b) {
      EXPECT_LT((M[b].linear() - world[b]).norm(), 1e-14);
      const Eigen::Vector3d jb = toy.joints.row(b).transpose();
      const Eigen::Vector3d posed = M[b] * jb;
      if (b == 0) {
        // The root pivot only moves by the translation.
        EXPECT_LT((posed - (jb + pose.translation)).norm(), 1e-14);
        continue;
      }
      const int p = tree.parent[b];
      // The joint is where child and parent meet: both transforms move it to the same place.
      EXPECT_LT((M[p] * jb - posed).norm(), 1e-14) << b;
      const Eigen::Vector3d jp = toy.joints.row(p).transpose();
      EXPECT_NEAR((posed - M[p] * jp).norm(), (jb - jp).norm(), 1e-14) << b;
    }
  }
}

TEST(PoseTest, PartTransformsFollowTheDocumentedComposition) {
  const PartTree tree = DefaultPartTree();
  const BodyTemplate toy = testutil::MakeToyTemplate();
  const Pose pose = testutil::RandomPose(tree.size(), 1.0, 0.3, 17);
  const auto M = PartTransforms(tree, toy.joints, pose);
  std::vector<Eigen::Affine3d> expected(tree.size());
  for (int b = 0; b < tree.size(); ++b) {
    const Eigen::Vector3d j = toy.joints.row(b).transpose();
    Eigen::Affine3d local = Eigen::Translation3d(j) *
                            Eigen::Affine3d(Eigen::Matrix3d(AxisAngleToMatrix(pose.rotations[b]))) *
                            Eigen::Translation3d(-j);
    expected[b] = tree.parent[b] < 0 ? local : expected[tree.parent[b]] * local;
  }
  for (int b = 0; b < tree.size(); ++b) {
    const Eigen::Affine3d full = Eigen::Translation3d(pose.translation) * expected[b];
    EXPECT_LT((M[b].matrix() - full.matrix()).norm(), 1e-14) << b;
  }
}

TEST(PoseTest, MirrorPoseMirrorsTheSkeleton) {
  const PartTree tree = DefaultPartTree();
  const BodyTemplate toy = testutil::MakeToyTemplate();
  const Eigen::Matrix3d A = MirrorMatrix();
  const Pose pose = testutil::RandomPose(tree.size(), 1.5, 0.4, 21);
  const Pose mirrored = MirrorPose(tree, pose);
  EXPECT_EQ(mirrored.translation.x(), -pose.translation.x());
  EXPECT_EQ(mirrored.translation.y(), pose.translation.y());
  EXPECT_EQ(mirrored.rotations[8],
            Eigen::Vector3d(pose.rotations[5].x(), -pose.rotations[5].y(), -pose.rotations[5].z()));
  const auto M = PartTransforms(tree, toy.joints, pose);
  const auto Mm = PartTransforms(tree, toy.joints, mirrored);
  for (int b = 0; b < tree.size(); ++b) {
    const int m = tree.mirror[b];
    // The mirrored part's transform is A M_b A: it maps mirrored points to mirrored points.
    EXPECT_LT((Mm[m].linear() - A * M[b].linear() * A).norm(), 1e-14);
    EXPECT_LT((Mm[m].translation() - A * M[b].translation()).norm(), 1e-14);
  }
  // Mirroring twice is the identity.
  const Pose twice = MirrorPose(tree, mirrored);
  EXPECT_EQ(twice.ToVector(), pose.ToVector());
}

}  // namespace
}  // namespace symscape
