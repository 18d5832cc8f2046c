// Scan and mesh files: every reader on a small file written here, the writers' round trips and
// each error class.
#include "symscape/scan_io.h"

#include <unistd.h>

#include <cstdio>
#include <filesystem>
#include <fstream>
#include <string>

#include "gtest/gtest.h"
#include "testutil/files.h"

namespace symscape {
namespace {

class ScanIoTest : public testutil::TempDirTest {
 protected:
  std::string Write(const std::string& name, const std::string& contents) const {
    std::ofstream(Path(name), std::ios::binary) << contents;
    return Path(name);
  }

  static PointCloud Cloud(bool normals) {
    PointCloud c;
    c.points.resize(4, 3);
    c.points << 0.5, 1.25, -2, 1e-3, 2, 3, -4.5, 0, 1, 100, 200, 300;
    if (normals) {
      c.normals.resize(4, 3);
      c.normals << 1, 0, 0, 0, 1, 0, 0, 0, 1, 0.6, 0.8, 0;
    }
    return c;
  }
};

TEST_F(ScanIoTest, FormatFromExtension) {
  EXPECT_EQ(*ScanFormatFromPath("a/b.PLY"), ScanFormat::kPly);
  EXPECT_EQ(*ScanFormatFromPath("x.pcd"), ScanFormat::kPcd);
  EXPECT_EQ(*ScanFormatFromPath("x.obj"), ScanFormat::kObj);
  EXPECT_EQ(*ScanFormatFromPath("x.xyz"), ScanFormat::kXyz);
  EXPECT_EQ(ScanFormatFromPath("x.stl").status().code(), absl::StatusCode::kInvalidArgument);
  EXPECT_EQ(ScanFormatFromPath("dir.v2/noext").status().code(), absl::StatusCode::kInvalidArgument);
}

TEST_F(ScanIoTest, BinaryPlyRoundTripWithNormals) {
  const PointCloud c = Cloud(true);
  ASSERT_TRUE(WritePointCloud(Path("c.ply"), c).ok());
  absl::StatusOr<PointCloud> r = ReadPointCloud(Path("c.ply"));
  ASSERT_TRUE(r.ok()) << r.status();
  ASSERT_EQ(r->points.rows(), 4);
  ASSERT_TRUE(r->has_normals());
  EXPECT_LT((r->points - c.points).cwiseAbs().maxCoeff(), 1e-5);
  EXPECT_LT((r->normals - c.normals).cwiseAbs().maxCoeff(), 1e-6);
}

TEST_F(ScanIoTest, AsciiPlyWithDoublesAndFaces) {
  const std::string p = Write("a.ply",
                              "ply\nformat ascii 1.0\nelement vertex 3\nproperty double x\n"
                              "property double y\nproperty double z\nelement face 1\n"
                              "property list uchar int vertex_indices\nend_header\n"
                              "0.125 1 2\n3 4 5.5\n-1 -2 -3\n3 0 1 2\n");
  absl::StatusOr<PointCloud> r = ReadPointCloud(p);
  ASSERT_TRUE(r.ok()) << r.status();
  ASSERT_EQ(r->points.rows(), 3);
  EXPECT_DOUBLE_EQ(r->points(0, 0), 0.125);
  EXPECT_DOUBLE_EQ(r->points(1, 2), 5.5);
  EXPECT_FALSE(r->has_normals());
  absl::StatusOr<TriangleMesh> m = ReadMesh(p);
  ASSERT_TRUE(m.ok()) << m.status();
  ASSERT_EQ(m->faces.rows(), 1);
  EXPECT_EQ(m->faces(0, 2), 2);
}

TEST_F(ScanIoTest, PcdAsciiAndXyzRoundTrips) {
  const PointCloud c = Cloud(true);
  for (const char* name : {"c.pcd", "c.xyz"}) {
    ASSERT_TRUE(WritePointCloud(Path(name), c).ok()) << name;
    absl::StatusOr<PointCloud> r = ReadPointCloud(Path(name));
    ASSERT_TRUE(r.ok()) << name << ": " << r.status();
    ASSERT_EQ(r->points.rows(), 4) << name;
    EXPECT_LT((r->points - c.points).cwiseAbs().maxCoeff(), 1e-5) << name;
    ASSERT_TRUE(r->has_normals()) << name;
  }
}

TEST_F(ScanIoTest, XyzWithCommentsSeparatorsAndColours) {
  const std::string p = Write("s.xyz", "# header\n\n1, 2, 3\n4\t5\t6\n// note\n7 8 9\n");
  absl::StatusOr<PointCloud> r = ReadPointCloud(p);
  ASSERT_TRUE(r.ok()) << r.status();
  ASSERT_EQ(r->points.rows(), 3);
  EXPECT_EQ(r->points(2, 1), 8);
  // Six columns that are not unit vectors are colours, not normals.
  absl::StatusOr<PointCloud> rgb =
      ReadPointCloud(Write("rgb.xyz", "1 2 3 255 0 0\n4 5 6 0 255 0\n"));
  ASSERT_TRUE(rgb.ok());
  EXPECT_FALSE(rgb->has_normals());
}

TEST_F(ScanIoTest, ObjPointsAndMeshRoundTrip) {
  Vertices v(4, 3);
  v << 0, 0, 0, 1, 0, 0, 0, 1, 0, 0, 0, 1;
  Faces f(2, 3);
  f << 0, 1, 2, 0, 2, 3;
  for (const char* name : {"m.obj", "m.ply"}) {
    ASSERT_TRUE(WriteMesh(Path(name), v, f).ok()) << name;
    absl::StatusOr<TriangleMesh> m = ReadMesh(Path(name));
    ASSERT_TRUE(m.ok()) << name << ": " << m.status();
    EXPECT_LT((m->vertices - v).cwiseAbs().maxCoeff(), 1e-6) << name;
    ASSERT_EQ(m->faces.rows(), 2) << name;
    EXPECT_EQ(m->faces, f) << name;
    absl::StatusOr<PointCloud> c = ReadPointCloud(Path(name));
    ASSERT_TRUE(c.ok()) << name << ": " << c.status();
    EXPECT_EQ(c->points.rows(), 4) << name;
  }
}

TEST_F(ScanIoTest, WritesLeaveNoTemporaryFiles) {
  Vertices v(3, 3);
  v << 0, 0, 0, 1, 0, 0, 0, 1, 0;
  Faces f(1, 3);
  f << 0, 1, 2;
  ASSERT_TRUE(WriteMesh(Path("t.ply"), v, f).ok());
  ASSERT_TRUE(WriteMesh(Path("t.ply"), v, f).ok());  // overwrite
  int files = 0;
  for ([[maybe_unused]] const auto& entry : std::filesystem::directory_iterator(dir())) ++files;
  EXPECT_EQ(files, 1);
}

TEST_F(ScanIoTest, ErrorsNameTheProblem) {
  absl::Status missing = ReadPointCloud(Path("none.ply")).status();
  EXPECT_EQ(missing.code(), absl::StatusCode::kNotFound);
  EXPECT_NE(missing.message().find("none.ply"), std::string::npos);

  EXPECT_EQ(ReadPointCloud(Write("x.stl", "solid")).status().code(),
            absl::StatusCode::kInvalidArgument);
  EXPECT_EQ(ReadPointCloud(Write("bad.ply", "this is not a ply file\n")).status().code(),
            absl::StatusCode::kInvalidArgument);
  EXPECT_EQ(ReadPointCloud(Write("empty.ply", "")).status().code(),
            absl::StatusCode::kInvalidArgument);
  EXPECT_EQ(ReadPointCloud(Write("bad.pcd", "VERSION 0.7\nFIELDS q\n")).status().code(),
            absl::StatusCode::kInvalidArgument);
  EXPECT_EQ(ReadPointCloud(Write("empty.xyz", "# nothing\n")).status().code(),
            absl::StatusCode::kInvalidArgument);
  absl::Status line = ReadPointCloud(Write("l.xyz", "1 2 3\n4 5 six\n")).status();
  EXPECT_EQ(line.code(), absl::StatusCode::kInvalidArgument);
  EXPECT_NE(line.message().find(":2:"), std::string::npos) << line;
  EXPECT_EQ(ReadPointCloud(Write("short.xyz", "1 2\n")).status().code(),
            absl::StatusCode::kInvalidArgument);
  const std::string truncated =
      Write("trunc.ply",
            "ply\nformat binary_little_endian 1.0\nelement vertex 100\nproperty float x\n"
            "property float y\nproperty float z\nend_header\n\x01\x02\x03");
  EXPECT_FALSE(ReadPointCloud(truncated).ok());
  const std::string no_xyz = Write(
      "noxyz.ply", "ply\nformat ascii 1.0\nelement vertex 1\nproperty float a\nend_header\n1\n");
  EXPECT_EQ(ReadPointCloud(no_xyz).status().code(), absl::StatusCode::kInvalidArgument);

  Vertices v(3, 3);
  v.setZero();
  Faces f(1, 3);
  f << 0, 1, 5;
  EXPECT_EQ(WriteMesh(Path("o.ply"), v, f).code(), absl::StatusCode::kInvalidArgument);
  f << 0, 1, 2;
  EXPECT_EQ(WriteMesh(Path("o.stl"), v, f).code(), absl::StatusCode::kInvalidArgument);
  EXPECT_FALSE(WriteMesh("/nonexistent_dir/o.ply", v, f).ok());
}

}  // namespace
}  // namespace symscape
