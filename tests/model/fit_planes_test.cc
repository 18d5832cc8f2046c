// Floors and walls found in a scan and left out of the fit (internal/fit_planes.h).
#include "internal/fit_planes.h"

#include <cmath>
#include <memory>
#include <random>
#include <vector>

#include <Eigen/Geometry>

#include "gtest/gtest.h"
#include "symscape/body_model.h"
#include "symscape/pose.h"
#include "symscape/scan_synth.h"
#include "testutil/synthetic_scan.h"
#include "testutil/toy_body.h"

namespace symscape {
namespace {

const BodyModel& ToyModel() {
  static const std::shared_ptr<const BodyModel> model = [] {
    absl::StatusOr<std::shared_ptr<const BodyModel>> m =
        BodyModel::Create(testutil::MakeToyModelData(4, 3));
    if (!m.ok()) ADD_FAILURE() << m.status();
    return m.ok() ? *m : nullptr;
  }();
  return *model;
}

// A toy scan: 4,000 surface points (2 mm noise), randomly rotated, in millimetres, the floor and
// wall as asked, posed up to `angle` per part.
testutil::ScanFixture ToyScan(double floor, double wall, double angle, uint32_t seed,
                              bool partial = false) {
  ScanSynthOptions o;
  o.num_points = 4000;
  o.noise_sigma_m = 0.002;
  o.outlier_fraction = 0.03;
  o.floor_fraction = floor;
  o.wall_fraction = wall;
  o.random_rotation = true;
  o.units_per_metre = 1000;
  o.partial = partial;
  o.seed = seed;
  const Pose pose = testutil::RandomPose(ToyModel().num_parts(), angle, 0.05, seed);
  absl::StatusOr<testutil::ScanFixture> s = testutil::MakeScan(ToyModel(), ShapeParams{}, pose, o);
  if (!s.ok()) ADD_FAILURE() << s.status();
  return s.ok() ? *std::move(s) : testutil::ScanFixture{};
}

// How many of rows [begin, end) the removal kept.
int KeptIn(const internal::ClutterPlanes& c, int begin, int end) {
  int n = 0;
  for (int i : c.kept) n += i >= begin && i < end;
  return n;
}

// A floor of 20% and a wall of 15% of the points: both found, with the scan's up and forward
// axes for normals; all but a few of their points dropped; the body keeps all but its soles (the
// floor lies at the feet's lowest point), and the uniform outliers stay (the fit's robust terms
// handle them).
TEST(FitPlanesTest, FindsTheFloorAndTheWallAndKeepsTheBody) {
  const testutil::ScanFixture s = ToyScan(0.2, 0.15, 0.2, 4);
  const SyntheticScan& scan = s.scan;
  ASSERT_GT(scan.num_floor_points, 0);
  ASSERT_GT(scan.num_wall_points, 0);
  const internal::ClutterPlanes c = internal::FindClutterPlanes(scan.cloud.points);
  ASSERT_EQ(c.planes.size(), 2u);
  const Eigen::Vector3d up = scan.rotation * Eigen::Vector3d::UnitY();
  const Eigen::Vector3d forward = scan.rotation * Eigen::Vector3d::UnitZ();
  // One is the floor and one the wall, either first; each normal points to the body's side.
  const bool floor_first = std::abs(c.planes[0].normal.dot(up)) > 0.5;
  const internal::ScanPlane& floor = c.planes[floor_first ? 0 : 1];
  const internal::ScanPlane& wall = c.planes[floor_first ? 1 : 0];
  EXPECT_GT(floor.normal.dot(up), 0.999);
  EXPECT_GT(wall.normal.dot(forward), 0.999);
  // Bands of three noise sigmas (2 mm).
  EXPECT_NEAR(floor.band, 6.0, 1.5);
  EXPECT_NEAR(wall.band, 6.0, 1.5);

  const int body = scan.num_surface_points;
  const int outliers_end = body + scan.num_outliers;
  const int floor_end = outliers_end + scan.num_floor_points;
  const int wall_end = floor_end + scan.num_wall_points;
  ASSERT_EQ(wall_end, scan.cloud.points.rows());
  EXPECT_GT(KeptIn(c, 0, body), 0.97 * body);
  EXPECT_LT(KeptIn(c, outliers_end, floor_end), 0.01 * scan.num_floor_points);
  EXPECT_LT(KeptIn(c, floor_end, wall_end), 0.01 * scan.num_wall_points);
  EXPECT_GT(KeptIn(c, body, outliers_end), 0.9 * scan.num_outliers);
  for (size_t i = 1; i < c.kept.size(); ++i) ASSERT_LT(c.kept[i - 1], c.kept[i]);
}

// A body alone, in several poses, full and single view, has no plane: the toy's boxes have flat
// sides, but none as wide as a floor.
TEST(FitPlanesTest, FindsNoPlaneOnABodyAlone) {
  for (uint32_t seed = 1; seed <= 4; ++seed) {
    for (const bool partial : {false, true}) {
      const testutil::ScanFixture s = ToyScan(0, 0, 0.1 * seed, seed, partial);
      const internal::ClutterPlanes c = internal::FindClutterPlanes(s.scan.cloud.points);
      EXPECT_TRUE(c.planes.empty()) << "seed " << seed << (partial ? " single view" : "");
      EXPECT_EQ(c.kept.size(), static_cast<size_t>(s.scan.cloud.points.rows()));
    }
  }
}

// A small floor (2% of the points) is not clutter: too few points to tell from a body's flattest
// stretch. At 5% it is found.
TEST(FitPlanesTest, ASmallFloorIsLeftAndALargerOneFound) {
  EXPECT_TRUE(
      internal::FindClutterPlanes(ToyScan(0.02, 0, 0.2, 5).scan.cloud.points).planes.empty());
  EXPECT_EQ(internal::FindClutterPlanes(ToyScan(0.05, 0, 0.2, 5).scan.cloud.points).planes.size(),
            1u);
}

// A plane with the body on both sides is not a floor or a wall: a sheet of points through the
// body's middle (a turntable's axis plane, say) spread as wide as a floor stays.
TEST(FitPlanesTest, APlaneThroughTheBodyIsKept) {
  testutil::ScanFixture s = ToyScan(0, 0, 0.1, 6);
  Vertices& p = s.scan.cloud.points;
  const int n = static_cast<int>(p.rows());
  const int sheet = n / 5;
  const Eigen::Vector3d centre = p.colwise().mean().transpose();
  const Eigen::Vector3d up = s.scan.rotation * Eigen::Vector3d::UnitY();
  const Eigen::Vector3d across = s.scan.rotation * Eigen::Vector3d::UnitX();
  p.conservativeResize(n + sheet, 3);
  std::mt19937 rng(6);
  std::uniform_real_distribution<double> u(-800, 800);
  for (int i = 0; i < sheet; ++i) {
    p.row(n + i) = (centre + u(rng) * up + u(rng) * across).transpose();
  }
  EXPECT_TRUE(internal::FindClutterPlanes(p).planes.empty());
}

// Degenerate input is returned whole, not dropped: fewer than three points.
TEST(FitPlanesTest, TinyCloudsAreKeptWhole) {
  Vertices two(2, 3);
  two << 0, 0, 0, 1, 0, 0;
  const internal::ClutterPlanes c = internal::FindClutterPlanes(two);
  EXPECT_TRUE(c.planes.empty());
  EXPECT_EQ(c.kept, (std::vector<int>{0, 1}));
}

}  // namespace
}  // namespace symscape
