#include "symscape/body_template.h"

#include <cmath>
#include <string>
#include <utility>

#include "gmock/gmock.h"
#include "gtest/gtest.h"
#include "testutil/toy_body.h"

namespace symscape {
namespace {

using ::testing::HasSubstr;

// Expects an InvalidArgument whose message contains `needle`.
void ExpectInvalid(const absl::Status& status, const std::string& needle) {
  EXPECT_EQ(status.code(), absl::StatusCode::kInvalidArgument) << status;
  EXPECT_THAT(std::string(status.message()), HasSubstr(needle));
}

class ToyTemplateTest : public ::testing::Test {
 protected:
  static void SetUpTestSuite() { toy_ = new BodyTemplate(testutil::MakeToyTemplate()); }
  static void TearDownTestSuite() {
    delete toy_;
    toy_ = nullptr;
  }
  static const BodyTemplate& toy() { return *toy_; }
  static BodyTemplate* toy_;
};
BodyTemplate* ToyTemplateTest::toy_ = nullptr;

TEST(PartTreeTest, DefaultTreeHasTheDocumentedParts) {
  const PartTree tree = DefaultPartTree();
  ASSERT_EQ(tree.size(), 17);
  EXPECT_TRUE(tree.Validate().ok()) << tree.Validate();
  EXPECT_EQ(tree.names[0], "pelvis");
  EXPECT_EQ(tree.names[5], "upperarm.L");
  EXPECT_EQ(tree.names[16], "foot.R");
  EXPECT_EQ(tree.parent[0], -1);
  EXPECT_EQ(tree.names[tree.parent[6]], "upperarm.L");
  EXPECT_EQ(tree.names[tree.parent[8]], "chest");
  EXPECT_EQ(tree.names[tree.parent[14]], "pelvis");
  EXPECT_EQ(tree.names[tree.mirror[7]], "hand.R");
  EXPECT_EQ(tree.mirror[3], 3);
  for (int b = 0; b < tree.size(); ++b) {
    const std::string& n = tree.names[b];
    if (n.size() > 2 && n.substr(n.size() - 2) == ".L") {
      EXPECT_EQ(tree.names[tree.mirror[b]], n.substr(0, n.size() - 2) + ".R");
    }
  }
}

TEST(PartTreeTest, ChildrenInIndexOrder) {
  const PartTree tree = DefaultPartTree();
  EXPECT_EQ(tree.Children(0), (std::vector<int>{1, 11, 14}));
  EXPECT_EQ(tree.Children(2), (std::vector<int>{3, 5, 8}));
  EXPECT_TRUE(tree.Children(7).empty());
  EXPECT_TRUE(tree.Children(99).empty());
}

TEST(PartTreeTest, FindNamesEachPartAndNothingElse) {
  const PartTree tree = DefaultPartTree();
  for (int b = 0; b < tree.size(); ++b) EXPECT_EQ(tree.Find(tree.names[b]), b) << tree.names[b];
  EXPECT_EQ(tree.Find("tail"), -1);
  EXPECT_EQ(tree.Find(""), -1);
}

TEST(PartTreeTest, ValidateRejectsBrokenTrees) {
  {
    PartTree t = DefaultPartTree();
    t.parent.pop_back();
    ExpectInvalid(t.Validate(), "parent: expected 17");
  }
  {
    PartTree t = DefaultPartTree();
    t.parent[3] = 5;
    ExpectInvalid(t.Validate(), "parent[3] = 5");
  }
  {
    PartTree t = DefaultPartTree();
    t.parent[0] = 0;
    ExpectInvalid(t.Validate(), "parent[0]");
  }
  {
    PartTree t = DefaultPartTree();
    t.mirror[5] = 9;
    ExpectInvalid(t.Validate(), "involution");
  }
  {
    PartTree t = DefaultPartTree();
    t.mirror[5] = 40;
    ExpectInvalid(t.Validate(), "mirror[5] = 40 is out of range");
  }
  {
    PartTree t = DefaultPartTree();
    t.names[4] = "neck";
    ExpectInvalid(t.Validate(), "appears twice");
  }
  {
    // Swapping the mirrors of the hands and forearms keeps an involution but breaks the tree.
    PartTree t = DefaultPartTree();
    t.mirror[6] = 10;
    t.mirror[10] = 6;
    t.mirror[7] = 9;
    t.mirror[9] = 7;
    ExpectInvalid(t.Validate(), "the parent of part");
  }
}

TEST_F(ToyTemplateTest, IsAValidSymmetricBody) {
  EXPECT_TRUE(toy().Validate().ok()) << toy().Validate();
  EXPECT_TRUE(toy().Validate(0.0).ok()) << "the toy must be exactly symmetric";
  EXPECT_GE(toy().num_vertices(), 1500);
  EXPECT_LE(toy().num_vertices(), 4200);
  EXPECT_EQ(toy().num_parts(), 17);
  EXPECT_EQ(toy().parts.names, DefaultPartTree().names);
  EXPECT_EQ(SymmetryError(toy().vertices, toy().vertex_mirror), 0.0);
}

TEST_F(ToyTemplateTest, IsClosedManifoldGenusZero) {
  EXPECT_TRUE(testutil::CheckClosedManifold(toy().faces, toy().num_vertices()).ok())
      << testutil::CheckClosedManifold(toy().faces, toy().num_vertices());
  // Euler characteristic of a sphere: V − E + F = 2 with E = 3F/2.
  EXPECT_EQ(2 * toy().num_vertices() - toy().num_faces(), 4);
}

TEST_F(ToyTemplateTest, HasBodyProportionsAndOrientation) {
  const Eigen::Vector3d lo = toy().vertices.colwise().minCoeff();
  const Eigen::Vector3d hi = toy().vertices.colwise().maxCoeff();
  EXPECT_NEAR(lo.y(), 0.0, 1e-12);  // feet on the floor
  EXPECT_NEAR(hi.y(), 1.70, 1e-9);
  EXPECT_NEAR(hi.x(), -lo.x(), 1e-12);
  EXPECT_GT(hi.z(), -lo.z());  // the feet point forward (+z)
  // Outward orientation: the signed volume is positive and matches the voxel count.
  double volume = 0;
  for (int f = 0; f < toy().num_faces(); ++f) {
    const Eigen::Vector3d a = toy().vertices.row(toy().faces(f, 0));
    const Eigen::Vector3d b = toy().vertices.row(toy().faces(f, 1));
    const Eigen::Vector3d c = toy().vertices.row(toy().faces(f, 2));
    volume += a.dot(b.cross(c)) / 6.0;
  }
  EXPECT_GT(volume, 0.04);
  EXPECT_LT(volume, 0.12);
  // The left hand is at +x.
  const Eigen::Vector3d hand_l = toy().joints.row(7);
  EXPECT_GT(hand_l.x(), 0.5);
}

TEST_F(ToyTemplateTest, JointsAreOrderedAlongTheLimbs) {
  const Vertices& j = toy().joints;
  EXPECT_GT(j(4, 1), j(3, 1));    // head above neck
  EXPECT_GT(j(3, 1), j(2, 1));    // neck above chest joint
  EXPECT_GT(j(6, 0), j(5, 0));    // elbow outside shoulder
  EXPECT_GT(j(7, 0), j(6, 0));    // wrist outside elbow
  EXPECT_LT(j(12, 1), j(11, 1));  // knee below hip
  EXPECT_LT(j(13, 1), j(12, 1));  // ankle below knee
  for (int b = 0; b < 17; ++b) {
    const int m = toy().parts.mirror[b];
    EXPECT_EQ(j(m, 0), -j(b, 0));
    EXPECT_EQ(j(m, 1), j(b, 1));
  }
}

TEST_F(ToyTemplateTest, SkinWeightsBlendNearJointsOnly) {
  const BodyTemplate& t = toy();
  int blended = 0;
  for (int i = 0; i < t.num_vertices(); ++i) {
    const auto& w = t.skin_weights[i];
    ASSERT_FALSE(w.empty());
    ASSERT_LE(w.size(), 3u);
    if (w.size() == 1) continue;
    ++blended;
    // A blended vertex is near some joint (the torso joints span the whole torso width).
    double nearest = 1e9;
    for (int b = 0; b < t.num_parts(); ++b) {
      nearest = std::min(nearest, (t.vertices.row(i) - t.joints.row(b)).norm());
    }
    EXPECT_LT(nearest, 0.25) << "vertex " << i;
  }
  EXPECT_GT(blended, t.num_vertices() / 10);
  EXPECT_LT(blended, t.num_vertices() / 2);
  // Far along the forearm the weight is rigid.
  int forearm_vertex = -1;
  for (int i = 0; i < t.num_vertices(); ++i) {
    if (std::abs(t.vertices(i, 0) - 0.6) < 1e-9 && t.vertices(i, 1) > 1.3) forearm_vertex = i;
  }
  ASSERT_GE(forearm_vertex, 0);
  ASSERT_EQ(t.skin_weights[forearm_vertex].size(), 1u);
  EXPECT_EQ(t.skin_weights[forearm_vertex][0].part, 6);
}

TEST_F(ToyTemplateTest, FacePartsFollowTheBoxes) {
  const BodyTemplate& t = toy();
  for (int f = 0; f < t.num_faces(); ++f) {
    const Eigen::Vector3d c = (t.vertices.row(t.faces(f, 0)) + t.vertices.row(t.faces(f, 1)) +
                               t.vertices.row(t.faces(f, 2))) /
                              3.0;
    if (c.y() < 0.07) {
      EXPECT_TRUE(t.face_part[f] == 13 || t.face_part[f] == 16) << f;
    }
    if (c.y() > 1.5) {
      EXPECT_EQ(t.face_part[f], 4) << f;
    }
  }
}

TEST_F(ToyTemplateTest, ResolutionTwoIsAlsoValid) {
  const BodyTemplate fine = testutil::MakeToyTemplate(2);
  EXPECT_TRUE(fine.Validate(0.0).ok()) << fine.Validate(0.0);
  EXPECT_GT(fine.num_vertices(), 3 * toy().num_vertices());
  EXPECT_TRUE(testutil::CheckClosedManifold(fine.faces, fine.num_vertices()).ok());
}

TEST_F(ToyTemplateTest, ValidateRejectsCorruptedTemplates) {
  {
    BodyTemplate t = toy();
    t.vertices(10, 0) += 1e-3;
    ExpectInvalid(t.Validate(), "vertex_mirror[");
    EXPECT_TRUE(t.Validate(1e-2).ok()) << "within a looser tolerance";
  }
  {
    BodyTemplate t = toy();
    t.vertices(3, 1) = std::nan("");
    ExpectInvalid(t.Validate(), "vertices(3) is not finite");
  }
  {
    BodyTemplate t = toy();
    t.vertex_mirror.pop_back();
    ExpectInvalid(t.Validate(), "vertex_mirror: expected");
  }
  {
    BodyTemplate t = toy();
    const int a = t.vertex_mirror[0];
    t.vertex_mirror[0] = t.vertex_mirror[5];
    t.vertex_mirror[5] = a;
    ExpectInvalid(t.Validate(), "vertex_mirror[");
  }
  {
    BodyTemplate t = toy();
    t.faces(7, 2) = t.num_vertices();
    ExpectInvalid(t.Validate(), "faces(7, 2)");
  }
  {
    BodyTemplate t = toy();
    t.faces(7, 2) = t.faces(7, 0);
    ExpectInvalid(t.Validate(), "repeats a vertex");
  }
  {
    // Un-flipped winding on the mirror face.
    BodyTemplate t = toy();
    const int g = t.face_mirror[0];
    std::swap(t.faces(g, 1), t.faces(g, 2));
    ExpectInvalid(t.Validate(), "winding flipped");
  }
  {
    BodyTemplate t = toy();
    t.face_mirror[0] = 0;
    ExpectInvalid(t.Validate(), "face_mirror[0]");
  }
  {
    BodyTemplate t = toy();
    int f = 0;
    while (t.face_part[f] != 11) ++f;
    t.face_part[f] = 14;
    ExpectInvalid(t.Validate(), "face_part[");
  }
  {
    BodyTemplate t = toy();
    t.face_part[3] = 17;
    ExpectInvalid(t.Validate(), "face_part[3] = 17 is out of range");
  }
  {
    BodyTemplate t = toy();
    t.joints(6, 1) += 0.01;
    ExpectInvalid(t.Validate(), "joints(");
  }
  {
    BodyTemplate t = toy();
    t.joints.conservativeResize(16, 3);
    ExpectInvalid(t.Validate(), "joints: expected 17 rows");
  }
  {
    BodyTemplate t = toy();
    t.skin_weights[4][0].weight += 0.1;
    ExpectInvalid(t.Validate(), "skin_weights[4]: weights sum to");
  }
  {
    BodyTemplate t = toy();
    t.skin_weights[4] = {{0, 1.5}, {1, -0.5}};
    ExpectInvalid(t.Validate(), "must be finite and >= 0");
  }
  {
    BodyTemplate t = toy();
    t.skin_weights[4] = {{0, 0.5}, {0, 0.5}};
    ExpectInvalid(t.Validate(), "appears twice");
  }
  {
    BodyTemplate t = toy();
    t.skin_weights[4].clear();
    ExpectInvalid(t.Validate(), "skin_weights[4] is empty");
  }
  {
    // A blended vertex off the midline whose weights no longer mirror.
    BodyTemplate t = toy();
    int i = 0;
    while (t.skin_weights[i].size() != 2 || t.vertices(i, 0) == 0) ++i;
    t.skin_weights[i][0].weight += 1e-6;
    t.skin_weights[i][1].weight -= 1e-6;
    ExpectInvalid(t.Validate(), "do not mirror");
  }
  {
    BodyTemplate t = toy();
    t.parts.mirror[5] = 5;
    ExpectInvalid(t.Validate(), "parts.mirror");
  }
}

TEST_F(ToyTemplateTest, MirrorMeshAndSymmetryError) {
  const BodyTemplate& t = toy();
  EXPECT_EQ(MirrorMesh(t.vertices, t.vertex_mirror), t.vertices);
  Vertices moved = t.vertices;
  moved.col(0).array() += 0.01;  // shift 1 cm to the left: every vertex is 2 cm from its mirror
  EXPECT_NEAR(SymmetryError(moved, t.vertex_mirror), 0.02, 1e-12);
  const Vertices mirrored = MirrorMesh(moved, t.vertex_mirror);
  EXPECT_NEAR((mirrored - t.vertices).col(0).maxCoeff(), -0.01, 1e-12);
  EXPECT_NEAR(MirrorMesh(mirrored, t.vertex_mirror).cwiseAbs().maxCoeff(),
              moved.cwiseAbs().maxCoeff(), 0);
  // A map that does not fit gives an empty mesh / NaN rather than reading out of bounds.
  EXPECT_EQ(MirrorMesh(t.vertices, {0, 1}).rows(), 0);
  EXPECT_TRUE(std::isnan(SymmetryError(t.vertices, {0, 1})));
}

}  // namespace
}  // namespace symscape
