// The fit's start search: the arms-out start that joins the pose library (fit_pose_library.h,
// fit_model_cache.h), the orientation search (fit_align.h) and when the start trials stop
// (fit_trials.h).
#include <cmath>
#include <limits>
#include <memory>
#include <optional>
#include <string>
#include <vector>

#include <Eigen/Geometry>

#include "gtest/gtest.h"
#include "internal/correspondence.h"
#include "internal/fit_align.h"
#include "internal/fit_model_cache.h"
#include "internal/fit_pose_library.h"
#include "internal/fit_trials.h"
#include "symscape/body_model.h"
#include "symscape/body_template.h"
#include "symscape/pose.h"
#include "testutil/toy_body.h"

namespace symscape {
namespace {

int Part(const PartTree& tree, const std::string& name) {
  const int b = tree.Find(name);
  if (b >= 0) return b;
  ADD_FAILURE() << "no part " << name;
  return 0;
}

// The fit cache of a model made from `data` (the cache holds all it needs of the model); a model
// or a cache that cannot be built fails the test.
void BuildCache(const ModelData& data, std::shared_ptr<const internal::FitModelCache>* cache) {
  absl::StatusOr<std::shared_ptr<const BodyModel>> m = BodyModel::Create(data);
  ASSERT_TRUE(m.ok()) << m.status();
  absl::StatusOr<std::shared_ptr<const internal::FitModelCache>> c =
      internal::BuildFitModelCache(**m);
  ASSERT_TRUE(c.ok()) << c.status();
  *cache = *std::move(c);
}

// A scan made of one posed reference's points turned 0.7 rad about y and moved, its index, and
// the orientation search's inputs over it and the references it came from.
struct TurnedScan {
  Vertices points;
  internal::PointIndex index;
  internal::AlignInputs in;
};

// Fills `scan` from posed reference `k` of `cache`; an index that cannot be built fails the test.
void MakeTurnedScan(const internal::FitModelCache& cache, int k, TurnedScan* scan) {
  const Eigen::Matrix3d turn = Eigen::AngleAxisd(0.7, Eigen::Vector3d::UnitY()).toRotationMatrix();
  scan->points =
      (cache.align.posed[k].points * turn.transpose()).rowwise() + Eigen::RowVector3d(0.3, 0, -0.2);
  ASSERT_TRUE(scan->index.Build(scan->points).ok());
  scan->in.scan = &scan->points;
  scan->in.scan_index = &scan->index;
  scan->in.references = &cache.align;
}

// Joints of the default tree for a body standing with its arms hanging 50° below horizontal and
// bent a little forward at the elbows, mirror-symmetric about x = 0 (y up, facing +z).
Vertices ArmsDownJoints(const PartTree& tree) {
  Vertices j = Vertices::Zero(tree.size(), 3);
  const auto set = [&](const std::string& name, double x, double y, double z) {
    j.row(Part(tree, name)) << x, y, z;
  };
  set("pelvis", 0, 1.0, 0);
  set("abdomen", 0, 1.1, 0);
  set("chest", 0, 1.25, 0);
  set("neck", 0, 1.5, 0);
  set("head", 0, 1.6, 0);
  for (const auto& [side, s] : {std::pair<std::string, double>{"L", 1.0}, {"R", -1.0}}) {
    const double down = 50 * M_PI / 180;
    set("upperarm." + side, s * 0.2, 1.45, 0);
    set("forearm." + side, s * (0.2 + 0.28 * std::cos(down)), 1.45 - 0.28 * std::sin(down), 0);
    set("hand." + side, s * (0.2 + 0.52 * std::cos(down)), 1.45 - 0.52 * std::sin(down), 0.06);
    set("thigh." + side, s * 0.1, 0.95, 0);
    set("shin." + side, s * 0.1, 0.5, 0);
    set("foot." + side, s * 0.1, 0.08, 0);
  }
  return j;
}

TEST(FitSearchTest, ArmsOutPoseRaisesBothArmsToHorizontalAndStraightensThem) {
  const PartTree tree = DefaultPartTree();
  const Vertices joints = ArmsDownJoints(tree);
  const std::optional<Pose> p = internal::ArmsOutPose(tree, joints);
  ASSERT_TRUE(p.has_value());
  // Where the pose puts the joints: elbow and wrist at the shoulder's height, straight out
  // sideways at their rest distances from the shoulder.
  const std::vector<Eigen::Isometry3d> motion = PartTransforms(tree, joints, *p);
  for (const auto& [side, s] : {std::pair<std::string, double>{"L", 1.0}, {"R", -1.0}}) {
    const int upper = Part(tree, "upperarm." + side), fore = Part(tree, "forearm." + side),
              hand = Part(tree, "hand." + side);
    const Eigen::Vector3d shoulder = motion[upper] * joints.row(upper).transpose();
    const Eigen::Vector3d elbow = motion[fore] * joints.row(fore).transpose();
    const Eigen::Vector3d wrist = motion[hand] * joints.row(hand).transpose();
    const double upper_len = (joints.row(fore) - joints.row(upper)).norm();
    const double fore_len = (joints.row(hand) - joints.row(fore)).norm();
    EXPECT_NEAR((elbow - shoulder).x(), s * upper_len, 1e-9) << side;
    EXPECT_NEAR((wrist - elbow).x(), s * fore_len, 1e-9) << side;
    EXPECT_NEAR(elbow.y(), shoulder.y(), 1e-9) << side;
    EXPECT_NEAR(wrist.y(), shoulder.y(), 1e-9) << side;
    EXPECT_NEAR(wrist.z(), shoulder.z(), 1e-9) << side;
  }
  // Nothing but the arms moves, and the pose is its own mirror image.
  for (const char* name : {"pelvis", "abdomen", "chest", "neck", "head", "thigh.L", "shin.R",
                           "foot.L", "hand.L", "hand.R"}) {
    EXPECT_LT(p->rotations[Part(tree, name)].norm(), 1e-12) << name;
  }
  EXPECT_LT(internal::PoseDifference(tree, *p, MirrorPose(tree, *p)), 1e-9);
  EXPECT_GT(internal::PoseDifference(tree, *p, Pose::Rest(tree.size())), 40 * M_PI / 180);
}

TEST(FitSearchTest, ArmsOutPoseNeedsArms) {
  PartTree tree = DefaultPartTree();
  const Vertices joints = ArmsDownJoints(tree);
  EXPECT_FALSE(internal::ArmsOutPose(tree, joints.topRows(3)).has_value());  // joints per part
  Vertices folded = joints;  // a forearm of no length
  folded.row(Part(tree, "hand.L")) = folded.row(Part(tree, "forearm.L"));
  EXPECT_FALSE(internal::ArmsOutPose(tree, folded).has_value());
  tree.names[Part(tree, "forearm.R")] = "lowerarm.R";
  EXPECT_FALSE(internal::ArmsOutPose(tree, joints).has_value());
}

// The toy body is modelled in a T-pose: its rest pose is the arms-out pose, so the cache adds no
// row to the model's library (and none to a model without one).
TEST(FitSearchTest, CacheAddsNoArmsOutRowNearTheRestPose) {
  ModelData data = testutil::MakeToyModelData(4, 3);
  const int nb = data.body.num_parts();
  {
    std::shared_ptr<const internal::FitModelCache> c;
    ASSERT_NO_FATAL_FAILURE(BuildCache(data, &c));
    EXPECT_TRUE(c->library.empty());
  }
  Pose bent = Pose::Rest(nb);
  bent.rotations[Part(data.body.parts, "thigh.L")] = Eigen::Vector3d(1.0, 0, 0);
  data.pose_library = bent.ToVector().head(3 * nb).transpose();
  std::shared_ptr<const internal::FitModelCache> c;
  ASSERT_NO_FATAL_FAILURE(BuildCache(data, &c));
  ASSERT_EQ(c->library.size(), 1u);
  // One posed reference per library row, then the rest pose.
  EXPECT_EQ(c->align.posed.size(), 2u);
}

// The toy body with its arms lowered 50° (template vertices and joints skinned into that pose):
// its cache adds the arms-out pose after the model's library row, and the pose raises the arms by
// about those 50°.
TEST(FitSearchTest, CacheAddsTheArmsOutPoseForABodyWithItsArmsDown) {
  ModelData data = testutil::MakeToyModelData(4, 3);
  BodyTemplate& body = data.body;
  const PartTree& tree = body.parts;
  const int nb = body.num_parts();
  const double down = 50 * M_PI / 180;
  Pose lowered = Pose::Rest(nb);
  lowered.rotations[Part(tree, "upperarm.L")] = Eigen::Vector3d(0, 0, -down);
  lowered.rotations[Part(tree, "upperarm.R")] = Eigen::Vector3d(0, 0, down);
  const std::vector<Eigen::Isometry3d> motion = PartTransforms(tree, body.joints, lowered);
  for (int v = 0; v < body.num_vertices(); ++v) {
    Eigen::Vector3d y = Eigen::Vector3d::Zero();
    double w = 0;
    for (const SkinInfluence& inf : body.skin_weights[v]) {
      y += inf.weight * (motion[inf.part] * body.vertices.row(v).transpose());
      w += inf.weight;
    }
    body.vertices.row(v) = (y / w).transpose();
  }
  Vertices joints = body.joints;
  for (int b = 0; b < nb; ++b)
    joints.row(b) = (motion[b] * body.joints.row(b).transpose()).transpose();
  body.joints = joints;
  Pose bent = Pose::Rest(nb);
  bent.rotations[Part(tree, "thigh.L")] = Eigen::Vector3d(1.0, 0, 0);
  data.pose_library = bent.ToVector().head(3 * nb).transpose();
  // The row as the model fits it: the fit starts from it; the arms-out start has no other form.
  Pose fitted = bent;
  fitted.rotations[Part(tree, "thigh.L")] = Eigen::Vector3d(0.9, 0, 0.1);
  data.pose_library_fitted = fitted.ToVector().head(3 * nb).transpose();
  std::shared_ptr<const internal::FitModelCache> c;
  ASSERT_NO_FATAL_FAILURE(BuildCache(data, &c));
  ASSERT_EQ(c->library.size(), 2u);
  EXPECT_LT(internal::PoseDifference(tree, c->library[0], bent), 1e-12);
  ASSERT_EQ(c->start_library.size(), c->library.size());
  EXPECT_LT(internal::PoseDifference(tree, c->start_library[0], fitted), 1e-12);
  EXPECT_LT(internal::PoseDifference(tree, c->start_library[1], c->library[1]), 1e-12);
  EXPECT_EQ(c->align.posed.size(), 3u);  // both rows, then the rest pose
  const Pose& out = c->library[1];
  const std::vector<Eigen::Matrix3d> world = WorldRotations(tree, out);
  for (const auto& [side, s] : {std::pair<std::string, double>{"L", 1.0}, {"R", -1.0}}) {
    for (const char* part : {"upperarm.", "forearm."}) {
      // The arm's rest direction (down and out) turned back to ±x, within the pivots' placement.
      const Eigen::Vector3d arm_down(s * std::cos(down), -std::sin(down), 0);
      const Eigen::Vector3d raised = world[Part(tree, part + side)] * arm_down;
      EXPECT_GT(raised.dot(Eigen::Vector3d(s, 0, 0)), std::cos(8 * M_PI / 180)) << part << side;
    }
  }
  EXPECT_LT(internal::PoseDifference(tree, out, MirrorPose(tree, out)), 1e-6);
}

// The wider library search leaves out the references a first search had: the closest reference
// by the descriptor is the only one a one-reference search returns, and never one that skips it.
TEST(FitSearchTest, PosedAlignmentSkipsTheClosestReferences) {
  ModelData data = testutil::MakeToyModelData(4, 3);
  const int nb = data.body.num_parts();
  std::vector<Pose> library(3, Pose::Rest(nb));
  library[0].rotations[Part(data.body.parts, "thigh.L")] = Eigen::Vector3d(1.2, 0, 0);
  library[1].rotations[Part(data.body.parts, "upperarm.R")] = Eigen::Vector3d(0, 0, 1.2);
  library[2].rotations[Part(data.body.parts, "shin.R")] = Eigen::Vector3d(-1.4, 0, 0);
  data.pose_library.resize(3, 3 * nb);
  for (int k = 0; k < 3; ++k)
    data.pose_library.row(k) = library[k].ToVector().head(3 * nb).transpose();
  std::shared_ptr<const internal::FitModelCache> c;
  ASSERT_NO_FATAL_FAILURE(BuildCache(data, &c));
  const int num_refs = static_cast<int>(c->align.posed.size());
  ASSERT_EQ(num_refs, 4);  // three library poses and the rest pose
  // The scan: the second library pose's reference, turned and moved.
  TurnedScan scan;
  ASSERT_NO_FATAL_FAILURE(MakeTurnedScan(*c, 1, &scan));
  const internal::AlignInputs& in = scan.in;
  absl::StatusOr<internal::AlignmentSearch> first = internal::FindPosedAlignment(in, 1, 4);
  ASSERT_TRUE(first.ok()) << first.status();
  ASSERT_FALSE(first->finalists.empty());
  const int closest = first->finalists.front().reference;
  for (const internal::Alignment& a : first->finalists) EXPECT_EQ(a.reference, closest);
  EXPECT_EQ(closest, 1);  // the scan's own pose
  absl::StatusOr<internal::AlignmentSearch> rest = internal::FindPosedAlignment(in, num_refs, 4, 1);
  ASSERT_TRUE(rest.ok()) << rest.status();
  EXPECT_FALSE(rest->finalists.empty());
  for (const internal::Alignment& a : rest->finalists) EXPECT_NE(a.reference, closest);
  absl::StatusOr<internal::AlignmentSearch> none =
      internal::FindPosedAlignment(in, num_refs, 4, num_refs);
  ASSERT_TRUE(none.ok()) << none.status();
  EXPECT_TRUE(none->finalists.empty());
}

// The rest pose explains a rest scan and not a posed one: a scan of the rest reference leaves
// almost nothing unexplained, one of a library pose with a thigh raised 69° leaves the leg's points
// off the rest body and the rest body's leg off the scan. A search restricted to one reference
// returns only that reference.
TEST(FitSearchTest, RestCoverageTellsARestScanFromAPosedOne) {
  ModelData data = testutil::MakeToyModelData(4, 3);
  const int nb = data.body.num_parts();
  Pose bent = Pose::Rest(nb);
  bent.rotations[Part(data.body.parts, "thigh.L")] = Eigen::Vector3d(1.2, 0, 0);
  data.pose_library = bent.ToVector().head(3 * nb).transpose();
  std::shared_ptr<const internal::FitModelCache> c;
  ASSERT_NO_FATAL_FAILURE(BuildCache(data, &c));
  ASSERT_EQ(c->align.posed.size(), 2u);  // the bent pose, then rest
  double sums[2] = {0, 0};
  for (int k = 0; k < 2; ++k) {
    TurnedScan scan;
    ASSERT_NO_FATAL_FAILURE(MakeTurnedScan(*c, k, &scan));
    const internal::AlignInputs& in = scan.in;
    absl::StatusOr<internal::AlignmentSearch> rest = internal::FindAlignment(in);
    ASSERT_TRUE(rest.ok()) << rest.status();
    absl::StatusOr<internal::RestCoverage> coverage =
        internal::MeasureRestCoverage(in, rest->finalists);
    ASSERT_TRUE(coverage.ok()) << coverage.status();
    EXPECT_GT(coverage->iterations, 0);
    sums[k] = coverage->scan_far + coverage->body_far;
    absl::StatusOr<internal::AlignmentSearch> only =
        internal::FindPosedAlignment(in, 1, 4, 0, /*only_reference=*/1);
    ASSERT_TRUE(only.ok()) << only.status();
    ASSERT_FALSE(only->finalists.empty());
    for (const internal::Alignment& a : only->finalists) EXPECT_EQ(a.reference, 1);
    EXPECT_FALSE(internal::FindPosedAlignment(in, 1, 4, 0, /*only_reference=*/2).ok());
    EXPECT_FALSE(internal::MeasureRestCoverage(in, {}).ok());
  }
  EXPECT_LT(sums[1], 0.02);
  EXPECT_GT(sums[0], 0.2);
}

// Start trials stop after 10 iterations unless the fit allows them more (posed full scans) and a
// trial is still settling; then they go on for at most that many more, never more than the
// stages' budget. The scores are those of the rest pose (right orientation, catching up) and a
// library pose (wrong orientation, ahead at 10 iterations) on a benchmark scan.
TEST(FitSearchTest, StartTrialsGoOnWhileAPosedScanIsStillSettling) {
  using internal::TrialProgress;
  using internal::TrialsGoOn;
  const int ten = internal::kTrialIterations;
  const int posed = internal::PosedTrialExtraIterations(45);
  EXPECT_EQ(posed, internal::kPosedTrialIterations - ten);
  EXPECT_EQ(internal::PosedTrialExtraIterations(2), 2);
  // Whole rounds of two, within the budget.
  EXPECT_EQ(internal::PosedTrialExtraIterations(3), 2);
  EXPECT_EQ(internal::PosedTrialExtraIterations(1), 0);
  const std::vector<TrialProgress> settling = {{0.0426, 0.0455, true}, {0.0385, 0.0411, true}};
  const std::vector<TrialProgress> settled = {{0.0312, 0.0318, true}, {0.0347, 0.0350, true}};
  // Before 10 iterations every scan's trials go on, settled or not.
  EXPECT_TRUE(TrialsGoOn(settled, 8, 0));
  EXPECT_TRUE(TrialsGoOn(settled, 8, posed));
  // At 10 only trials allowed more go on, and only while one of them is settling.
  EXPECT_FALSE(TrialsGoOn(settling, ten, 0));
  EXPECT_TRUE(TrialsGoOn(settling, ten, posed));
  EXPECT_FALSE(TrialsGoOn(settled, ten, posed));
  // One settling trial is enough, but a dropped one does not count.
  std::vector<TrialProgress> one = {settled[0], settling[1]};
  EXPECT_TRUE(TrialsGoOn(one, 14, posed));
  one.push_back(settled[1]);
  one[1].alive = false;
  EXPECT_FALSE(TrialsGoOn(one, 14, posed));
  // Never past the allowed iterations, and never with one trial left.
  EXPECT_FALSE(TrialsGoOn(settling, internal::kPosedTrialIterations, posed));
  EXPECT_TRUE(TrialsGoOn(settling, ten, internal::PosedTrialExtraIterations(2)));
  EXPECT_FALSE(TrialsGoOn(settling, ten + 2, internal::PosedTrialExtraIterations(2)));
  EXPECT_FALSE(TrialsGoOn({settling[0]}, 0, posed));
  EXPECT_FALSE(TrialsGoOn({settling[0], {0.05, 0.06, false}}, 4, posed));
  // Before their first round the trials have no scores: they start.
  const double inf = std::numeric_limits<double>::infinity();
  EXPECT_TRUE(TrialsGoOn({{inf, inf, true}, {inf, inf, true}}, 0, 0));
  // The extra rounds prune harder: a trial 1.4x behind survives up to 10 iterations, not after.
  EXPECT_LE(1.4, internal::TrialPruneRatio(ten));
  EXPECT_GT(1.4, internal::TrialPruneRatio(ten + 2));
}

// A round drops the trials too far behind the best alive one; from 10 iterations on, only the
// internal::kLateTrials best go on, and those cut for the count alone are marked outranked. The
// scores are those of posed #112 of the second benchmark set after 8 and 10 iterations (its winner,
// library pose #13, is the fourth trial).
TEST(FitSearchTest, RoundsDropTrialsFarBehindAndKeepTheBestFewAfterTen) {
  using internal::TrialProgress;
  const auto alive = [](const std::vector<TrialProgress>& trials) {
    std::vector<int> out;
    for (size_t k = 0; k < trials.size(); ++k) {
      if (trials[k].alive) out.push_back(static_cast<int>(k));
    }
    return out;
  };
  const double inf = std::numeric_limits<double>::infinity();
  const std::vector<double> at8 = {0.0249, 0.0253, 0.0278, 0.0240, 0.0261, 0.0289, 0.0250, 0.0244};
  const std::vector<double> at10 = {0.0228, 0.0238, 0.0259, 0.0218, 0.0238, 0.0270, 0.0233, 0.0227};
  std::vector<TrialProgress> trials;
  for (double s : at8) trials.push_back({s, inf, true});
  // Within the ratio of the best and before 10 iterations: all go on.
  internal::PruneTrials(8, &trials);
  EXPECT_EQ(alive(trials), (std::vector<int>{0, 1, 2, 3, 4, 5, 6, 7}));
  for (size_t k = 0; k < trials.size(); ++k) trials[k].score = at10[k];
  internal::PruneTrials(internal::kTrialIterations, &trials);
  ASSERT_EQ(internal::kLateTrials, 3);
  EXPECT_EQ(alive(trials), (std::vector<int>{0, 3, 7}));
  // Those cut for the count were within the ratio: outranked, not beaten.
  for (size_t k = 0; k < trials.size(); ++k) EXPECT_EQ(trials[k].outranked, !trials[k].alive) << k;
  // A dropped trial stays dropped however it scored, and equal scores keep the earlier trial.
  trials[1] = {0.0100, 0.0238, false};
  trials[4] = {0.0228, 0.0238, true};
  internal::PruneTrials(internal::kTrialIterations + 2, &trials);
  EXPECT_EQ(alive(trials), (std::vector<int>{0, 3, 7}));
  // Far behind the best: dropped at once, whatever the count. After the first round (scores like
  // posed #100's: the winner, trials 1.53x, 1.38x and 1.31x behind) the ratio is tighter.
  const std::vector<TrialProgress> first = {
      {0.0254, inf, true}, {0.0389, inf, true}, {0.0350, inf, true}, {0.0333, inf, true}};
  std::vector<TrialProgress> after_first = first;
  internal::PruneTrials(2, &after_first);
  EXPECT_EQ(alive(after_first), (std::vector<int>{0, 2, 3}));
  EXPECT_FALSE(after_first[1].outranked);  // beaten by the ratio
  std::vector<TrialProgress> after_second = first;
  internal::PruneTrials(4, &after_second);
  EXPECT_EQ(alive(after_second), (std::vector<int>{0, 1, 2, 3}));
  std::vector<TrialProgress> two = {{0.0254, inf, true}, {0.0389, inf, true}, {0.0420, inf, true}};
  internal::PruneTrials(4, &two);
  EXPECT_EQ(alive(two), (std::vector<int>{0, 1}));
  // After 10 iterations: one trial beyond the late ratio is beaten, one within it but fourth is
  // outranked.
  std::vector<TrialProgress> late = {{0.0300, inf, true},
                                     {0.0310, inf, true},
                                     {0.0320, inf, true},
                                     {0.0330, inf, true},
                                     {0.0400, inf, true}};
  internal::PruneTrials(internal::kTrialIterations + 2, &late);
  EXPECT_EQ(alive(late), (std::vector<int>{0, 1, 2}));
  EXPECT_TRUE(late[3].outranked);
  EXPECT_FALSE(late[4].outranked);
  // With no trial alive nothing changes.
  std::vector<TrialProgress> none = {{0.02, inf, false}};
  internal::PruneTrials(12, &none);
  EXPECT_TRUE(alive(none).empty());
}

}  // namespace
}  // namespace symscape
