#include "symscape/model_io.h"

#include <unistd.h>

#include <cmath>
#include <cstdint>
#include <cstring>
#include <filesystem>
#include <fstream>
#include <iterator>
#include <limits>
#include <random>
#include <string>
#include <vector>

#include "gmock/gmock.h"
#include "gtest/gtest.h"
#include "symscape/array_file.h"
#include "testutil/files.h"
#include "testutil/toy_body.h"

namespace symscape {
namespace {

using ::testing::AllOf;
using ::testing::HasSubstr;

// Header layout from model_io.cc: magic 8, version u32 @8, variant u32 @12, nine i64 counts
// @16.. (vertices, faces, parts, shape, asym, skin influences, regressor, vertex basis, vertex
// pose basis), payload bytes u64 @88, payload CRC u32 @96; payload from 100.
constexpr size_t kVersionOffset = 8;
constexpr size_t kVariantOffset = 12;
constexpr size_t kFacesCountOffset = 16 + 8;
constexpr size_t kPayloadBytesOffset = 88;
constexpr size_t kCrcOffset = 96;
constexpr size_t kHeaderBytes = 100;

using ModelIoTest = testutil::TempDirTest;
using testutil::ReadFileBytes;
using testutil::WriteFileBytes;

template <typename T>
void Poke(std::string* bytes, size_t offset, T value) {
  std::memcpy(&(*bytes)[offset], &value, sizeof(T));
}

// Makes the header's payload size and checksum agree with the bytes after it again.
void ResealPayload(std::string* bytes) {
  const uint64_t payload = bytes->size() - kHeaderBytes;
  Poke(bytes, kPayloadBytesOffset, payload);
  Poke(bytes, kCrcOffset, Crc32(bytes->data() + kHeaderBytes, payload));
}

template <typename M>
void FillRandom(M* m, std::mt19937* rng) {
  std::uniform_real_distribution<double> u(-2.0, 2.0);
  for (Eigen::Index i = 0; i < m->size(); ++i) {
    m->data()[i] = static_cast<typename M::Scalar>(u(*rng));
  }
}

// A small ModelData with every field filled and every count distinct, so that a swapped or
// dropped field cannot go unnoticed. Not a valid body model (ReadModelData does not need one).
ModelData MakeSampleData(uint32_t seed) {
  std::mt19937 rng(seed);
  const int nv = 6, nf = 4, np = 3, k = 2, ka = 1, kv = 5, kp = 7;
  ModelData d;
  d.variant = Variant::kBlend;
  BodyTemplate& b = d.body;
  b.vertices.resize(nv, 3);
  FillRandom(&b.vertices, &rng);
  b.vertices(0, 0) = -0.0;  // signed zero
  b.vertices(1, 1) = std::numeric_limits<double>::denorm_min();
  b.vertices(2, 2) = 0.1;  // not exact in binary
  b.faces.resize(nf, 3);
  b.faces << 0, 1, 2, 0, 2, 3, 3, 4, 5, 5, 1, 0;
  b.vertex_mirror = {1, 0, 3, 2, 5, 4};
  b.face_mirror = {1, 0, 3, 2};
  b.parts.names = {"pelvis", "thigh.L", std::string("odd\0name", 8)};
  b.parts.parent = {-1, 0, 0};
  b.parts.mirror = {0, 2, 1};
  b.face_part = {0, 1, 2, 0};
  b.joints.resize(np, 3);
  FillRandom(&b.joints, &rng);
  b.skin_weights.resize(nv);
  for (int v = 0; v < nv; ++v) {
    for (int j = 0; j <= v % 3; ++j)
      b.skin_weights[v].push_back({j, 1.0 / (1 + v % 3) + 1e-17 * v});
  }
  d.blend_parts.resize(nf, kMaxBlendParts);
  for (Eigen::Index i = 0; i < d.blend_parts.size(); ++i) d.blend_parts.data()[i] = i % 4 - 1;
  d.blend_weights.resize(nf, kMaxBlendParts);
  FillRandom(&d.blend_weights, &rng);
  d.face_joints.resize(nf, kJointsPerFace);
  d.face_joints << 1, -1, 2, -1, 1, 2, -1, -1, 2, 1, -1, 2, -1, -1, 1, 2;
  d.pose_coeffs.resize(nf, kQCoeffsPerFace);
  FillRandom(&d.pose_coeffs, &rng);
  uint32_t nan_bits = 0x7fc01234u;  // a NaN with a payload: must survive bit for bit
  std::memcpy(&d.pose_coeffs(3, 170), &nan_bits, 4);
  d.shape_mean.resize(nf, 9);
  FillRandom(&d.shape_mean, &rng);
  d.shape_basis.resize(k, 9 * nf);
  FillRandom(&d.shape_basis, &rng);
  d.shape_variances.resize(k);
  FillRandom(&d.shape_variances, &rng);
  d.asym_basis.resize(ka, 9 * nf);
  FillRandom(&d.asym_basis, &rng);
  d.asym_variances.resize(ka);
  FillRandom(&d.asym_variances, &rng);
  d.vertex_mean_offset.resize(nv, 3);
  FillRandom(&d.vertex_mean_offset, &rng);
  d.vertex_basis.resize(kv, 3 * nv);
  FillRandom(&d.vertex_basis, &rng);
  d.vertex_pose_basis.resize(kp, 3 * nv);
  FillRandom(&d.vertex_pose_basis, &rng);
  d.joint_regressor = {{0, 1, 0.5f}, {0, 2, 0.5f}, {1, 3, 1.0f}, {2, 4, 0.25f}, {2, 5, 0.75f}};
  d.manifest_digest = "sha256:0123456789abcdef";
  d.training_info = R"({"iterations": 3, "note": "caf\u00e9"})";
  d.pose_library.resize(2, 3 * np);
  FillRandom(&d.pose_library, &rng);
  return d;
}

template <typename M>
void ExpectSameBits(const M& a, const M& b, const char* what) {
  ASSERT_EQ(a.rows(), b.rows()) << what;
  ASSERT_EQ(a.cols(), b.cols()) << what;
  if (a.size() > 0) {
    EXPECT_EQ(std::memcmp(a.data(), b.data(), sizeof(typename M::Scalar) * a.size()), 0) << what;
  }
}

void ExpectBitExact(const ModelData& a, const ModelData& b) {
  EXPECT_EQ(a.variant, b.variant);
  ExpectSameBits(a.body.vertices, b.body.vertices, "vertices");
  ExpectSameBits(a.body.faces, b.body.faces, "faces");
  EXPECT_EQ(a.body.vertex_mirror, b.body.vertex_mirror);
  EXPECT_EQ(a.body.face_mirror, b.body.face_mirror);
  EXPECT_EQ(a.body.parts.names, b.body.parts.names);
  EXPECT_EQ(a.body.parts.parent, b.body.parts.parent);
  EXPECT_EQ(a.body.parts.mirror, b.body.parts.mirror);
  EXPECT_EQ(a.body.face_part, b.body.face_part);
  ExpectSameBits(a.body.joints, b.body.joints, "joints");
  ASSERT_EQ(a.body.skin_weights.size(), b.body.skin_weights.size());
  for (size_t v = 0; v < a.body.skin_weights.size(); ++v) {
    ASSERT_EQ(a.body.skin_weights[v].size(), b.body.skin_weights[v].size()) << v;
    for (size_t j = 0; j < a.body.skin_weights[v].size(); ++j) {
      EXPECT_EQ(a.body.skin_weights[v][j].part, b.body.skin_weights[v][j].part);
      EXPECT_EQ(std::memcmp(&a.body.skin_weights[v][j].weight, &b.body.skin_weights[v][j].weight,
                            sizeof(double)),
                0);
    }
  }
  ExpectSameBits(a.blend_parts, b.blend_parts, "blend_parts");
  ExpectSameBits(a.blend_weights, b.blend_weights, "blend_weights");
  ExpectSameBits(a.face_joints, b.face_joints, "face_joints");
  ExpectSameBits(a.pose_coeffs, b.pose_coeffs, "pose_coeffs");
  ExpectSameBits(a.shape_mean, b.shape_mean, "shape_mean");
  ExpectSameBits(a.shape_basis, b.shape_basis, "shape_basis");
  ExpectSameBits(a.shape_variances, b.shape_variances, "shape_variances");
  ExpectSameBits(a.asym_basis, b.asym_basis, "asym_basis");
  ExpectSameBits(a.asym_variances, b.asym_variances, "asym_variances");
  ExpectSameBits(a.vertex_mean_offset, b.vertex_mean_offset, "vertex_mean_offset");
  ExpectSameBits(a.vertex_basis, b.vertex_basis, "vertex_basis");
  ExpectSameBits(a.vertex_pose_basis, b.vertex_pose_basis, "vertex_pose_basis");
  ASSERT_EQ(a.joint_regressor.size(), b.joint_regressor.size());
  for (size_t i = 0; i < a.joint_regressor.size(); ++i) {
    EXPECT_EQ(a.joint_regressor[i].part, b.joint_regressor[i].part);
    EXPECT_EQ(a.joint_regressor[i].vertex, b.joint_regressor[i].vertex);
    EXPECT_EQ(a.joint_regressor[i].weight, b.joint_regressor[i].weight);
  }
  EXPECT_EQ(a.manifest_digest, b.manifest_digest);
  EXPECT_EQ(a.training_info, b.training_info);
  ExpectSameBits(a.pose_library, b.pose_library, "pose_library");
  ExpectSameBits(a.pose_library_fitted, b.pose_library_fitted, "pose_library_fitted");
}

std::string Message(const absl::Status& s) { return std::string(s.message()); }

TEST_F(ModelIoTest, RoundTripIsBitExact) {
  const ModelData data = MakeSampleData(7);
  ASSERT_TRUE(SaveModel(data, Path("m.ssm")).ok());
  const absl::StatusOr<ModelData> read = ReadModelData(Path("m.ssm"));
  ASSERT_TRUE(read.ok()) << read.status();
  ExpectBitExact(data, *read);
  // Saving what was read reproduces the file byte for byte.
  ASSERT_TRUE(SaveModel(*read, Path("again.ssm")).ok());
  EXPECT_EQ(ReadFileBytes(Path("m.ssm")), ReadFileBytes(Path("again.ssm")));
}

TEST_F(ModelIoTest, EmptyOptionalArraysRoundTrip) {
  ModelData data = MakeSampleData(8);
  data.variant = Variant::kScape;
  data.asym_basis.resize(0, 0);
  data.asym_variances.resize(0);
  data.vertex_mean_offset.resize(0, 3);
  data.vertex_basis.resize(0, 3 * data.body.num_vertices());  // empty but with its width
  data.vertex_pose_basis.resize(0, 0);
  data.joint_regressor.clear();
  data.training_info.clear();
  data.body.skin_weights[2].clear();
  ASSERT_TRUE(SaveModel(data, Path("m.ssm")).ok());
  const absl::StatusOr<ModelData> read = ReadModelData(Path("m.ssm"));
  ASSERT_TRUE(read.ok()) << read.status();
  ExpectBitExact(data, *read);
  EXPECT_EQ(read->vertex_basis.cols(), 3 * data.body.num_vertices());
}

TEST_F(ModelIoTest, FileInfoReadsTheHeader) {
  ModelData data = MakeSampleData(9);
  ASSERT_TRUE(SaveModel(data, Path("m.ssm")).ok());
  absl::StatusOr<ModelFileInfo> info = ReadModelFileInfo(Path("m.ssm"));
  ASSERT_TRUE(info.ok()) << info.status();
  EXPECT_EQ(info->version, kModelFormatVersion);
  EXPECT_EQ(info->variant, Variant::kBlend);
  EXPECT_EQ(info->num_vertices, 6);
  EXPECT_EQ(info->num_faces, 4);
  EXPECT_EQ(info->num_parts, 3);
  EXPECT_EQ(info->num_shape_components, 2);
  EXPECT_EQ(info->num_asym_components, 1);
  const std::string bytes = ReadFileBytes(Path("m.ssm"));
  EXPECT_EQ(info->payload_bytes, bytes.size() - kHeaderBytes);
  EXPECT_EQ(info->payload_crc32, Crc32(bytes.data() + kHeaderBytes, bytes.size() - kHeaderBytes));
  // The vertex-offset variant counts its components in the vertex basis.
  data.variant = Variant::kVertex;
  ASSERT_TRUE(SaveModel(data, Path("v.ssm")).ok());
  info = ReadModelFileInfo(Path("v.ssm"));
  ASSERT_TRUE(info.ok()) << info.status();
  EXPECT_EQ(info->num_shape_components, 5);
}

TEST_F(ModelIoTest, MissingFileIsNotFound) {
  const std::string path = Path("missing.ssm");
  EXPECT_TRUE(absl::IsNotFound(ReadModelData(path).status()));
  EXPECT_TRUE(absl::IsNotFound(ReadModelFileInfo(path).status()));
  const absl::Status s = LoadModel(path).status();
  EXPECT_TRUE(absl::IsNotFound(s)) << s;
  EXPECT_THAT(Message(s), HasSubstr("missing.ssm"));
}

TEST_F(ModelIoTest, WrongMagicIsDataLoss) {
  ASSERT_TRUE(SaveModel(MakeSampleData(1), Path("m.ssm")).ok());
  std::string bytes = ReadFileBytes(Path("m.ssm"));
  bytes[0] = 'X';
  WriteFileBytes(Path("m.ssm"), bytes);
  const absl::Status s = ReadModelData(Path("m.ssm")).status();
  EXPECT_TRUE(absl::IsDataLoss(s)) << s;
  EXPECT_THAT(Message(s), AllOf(HasSubstr("m.ssm"), HasSubstr("wrong magic")));
  WriteFileBytes(Path("short.ssm"), "SYM");
  EXPECT_THAT(Message(ReadModelData(Path("short.ssm")).status()),
              AllOf(HasSubstr("truncated"), HasSubstr("header needs 100 bytes, file has 3")));
  WriteFileBytes(Path("text.ssm"), "hello");
  EXPECT_THAT(Message(ReadModelData(Path("text.ssm")).status()), HasSubstr("wrong magic"));
}

TEST_F(ModelIoTest, OtherVersionIsRejected) {
  ASSERT_TRUE(SaveModel(MakeSampleData(1), Path("m.ssm")).ok());
  std::string bytes = ReadFileBytes(Path("m.ssm"));
  Poke<uint32_t>(&bytes, kVersionOffset, 99);
  WriteFileBytes(Path("m.ssm"), bytes);
  for (const absl::Status& s :
       {ReadModelData(Path("m.ssm")).status(), ReadModelFileInfo(Path("m.ssm")).status()}) {
    EXPECT_TRUE(absl::IsDataLoss(s)) << s;
    EXPECT_THAT(Message(s), HasSubstr("unsupported format version 99 (this build reads 1 to 5)"));
  }
}

// A matrix as the payload stores it: u64 rows, u64 cols, then the elements in storage order.
template <typename M>
std::string MatrixBytes(const M& m) {
  std::string out(16 + sizeof(typename M::Scalar) * static_cast<size_t>(m.size()), '\0');
  Poke<uint64_t>(&out, 0, static_cast<uint64_t>(m.rows()));
  Poke<uint64_t>(&out, 8, static_cast<uint64_t>(m.cols()));
  if (m.size() > 0) std::memcpy(&out[16], m.data(), out.size() - 16);
  return out;
}

// Sample data whose pose model fits in the two joint slots of format versions 1 and 2.
ModelData MakeTwoSlotSampleData(uint32_t seed) {
  ModelData d = MakeSampleData(seed);
  d.face_joints.rightCols(kJointsPerFace - 2).setConstant(-1);
  d.pose_coeffs.rightCols(kQCoeffsPerFace - 171).setZero();
  return d;
}

// Replaces the unique occurrence of `from` in the payload of `bytes` with `to`.
void ReplacePayloadBytes(std::string* bytes, const std::string& from, const std::string& to) {
  const size_t at = bytes->find(from, kHeaderBytes);
  ASSERT_NE(at, std::string::npos);
  ASSERT_EQ(bytes->find(from, at + 1), std::string::npos);  // unique
  bytes->replace(at, from.size(), to);
}

using FaceJoints = Eigen::Matrix<int, Eigen::Dynamic, Eigen::Dynamic, Eigen::RowMajor>;
using PoseCoeffs = Eigen::Matrix<float, Eigen::Dynamic, Eigen::Dynamic, Eigen::RowMajor>;

// The fitted pose library is the last field (version 5): a version 4 payload is the current one
// without it. `current_bytes` is a current file of `d`; the result is not resealed.
std::string WithoutFittedLibrary(const ModelData& d, const std::string& current_bytes) {
  const size_t fitted_bytes =
      16 + sizeof(double) * static_cast<size_t>(d.pose_library_fitted.size());
  return current_bytes.substr(0, current_bytes.size() - fitted_bytes);
}

// A version 2 file of `d` (two joint slots) from the current file's bytes. The current version
// stores only the slots in use, so the face joints and pose coefficients are already at version
// 2's widths (2 and 171 columns): apart from the fitted pose library, only the version differs.
std::string AsVersion2(const ModelData& d, const std::string& current_bytes) {
  std::string bytes = WithoutFittedLibrary(d, current_bytes);
  const FaceJoints joints = d.face_joints.leftCols(2);
  const PoseCoeffs coeffs = d.pose_coeffs.leftCols(171);
  EXPECT_NE(bytes.find(MatrixBytes(joints), kHeaderBytes), std::string::npos);
  EXPECT_NE(bytes.find(MatrixBytes(coeffs), kHeaderBytes), std::string::npos);
  Poke<uint32_t>(&bytes, kVersionOffset, 2);
  ResealPayload(&bytes);
  return bytes;
}

// The pose library is the last field: a version 1 file is a version 2 file without it.
std::string AsVersion1(const ModelData& d, const std::string& v2_bytes) {
  const size_t library_bytes = 16 + sizeof(double) * static_cast<size_t>(d.pose_library.size());
  std::string bytes = v2_bytes.substr(0, v2_bytes.size() - library_bytes);
  Poke<uint32_t>(&bytes, kVersionOffset, 1);
  ResealPayload(&bytes);
  return bytes;
}

// Versions 1 and 2 have two face-joint slots: they load with the other slots empty, which is the
// same model (an empty slot reads no feature).
TEST_F(ModelIoTest, Version2FilesLoadWithTheExtraJointSlotsEmpty) {
  const ModelData data = MakeTwoSlotSampleData(3);
  ASSERT_TRUE(SaveModel(data, Path("m.ssm")).ok());
  const std::string v2 = AsVersion2(data, ReadFileBytes(Path("m.ssm")));
  // Two slots: the same layout, without the (empty) fitted pose library.
  ASSERT_EQ(v2.size(), WithoutFittedLibrary(data, ReadFileBytes(Path("m.ssm"))).size());
  WriteFileBytes(Path("v2.ssm"), v2);
  const absl::StatusOr<ModelData> read = ReadModelData(Path("v2.ssm"));
  ASSERT_TRUE(read.ok()) << read.status();
  ExpectBitExact(data, *read);
  absl::StatusOr<ModelFileInfo> info = ReadModelFileInfo(Path("v2.ssm"));
  ASSERT_TRUE(info.ok()) << info.status();
  EXPECT_EQ(info->version, 2u);
  // Saving it again writes the current version, which reads back the same.
  ASSERT_TRUE(SaveModel(*read, Path("again.ssm")).ok());
  EXPECT_EQ(ReadFileBytes(Path("again.ssm")), ReadFileBytes(Path("m.ssm")));
  // A four-slot face-joint matrix in a file that says version 2 is refused by name.
  ASSERT_TRUE(SaveModel(MakeSampleData(3), Path("m4.ssm")).ok());
  std::string wide = ReadFileBytes(Path("m4.ssm"));
  Poke<uint32_t>(&wide, kVersionOffset, 2);
  ResealPayload(&wide);
  WriteFileBytes(Path("wide.ssm"), wide);
  const absl::Status s = ReadModelData(Path("wide.ssm")).status();
  EXPECT_TRUE(absl::IsDataLoss(s)) << s;
  EXPECT_THAT(Message(s), HasSubstr("face joints is 4 x 4, expected any x 2"));
}

// The current version stores only the joint slots in use: a three-slot model is smaller than
// its version 3 file (all four slots) by the fourth slot's joint and 81 coefficients per face,
// and both read back as the same model; a version 3 file is read at its fixed width.
TEST_F(ModelIoTest, OnlyTheUsedJointSlotsAreStoredAndVersion3FilesStillLoad) {
  ModelData data = MakeSampleData(5);
  data.face_joints.col(3).setConstant(-1);
  data.pose_coeffs.rightCols(kFeaturesPerJoint * 9).setZero();
  ASSERT_TRUE(SaveModel(data, Path("m.ssm")).ok());
  const std::string current = ReadFileBytes(Path("m.ssm"));
  const absl::StatusOr<ModelData> read = ReadModelData(Path("m.ssm"));
  ASSERT_TRUE(read.ok()) << read.status();
  ExpectBitExact(data, *read);
  // The same model as version 3 wrote it.
  std::string v3 = WithoutFittedLibrary(data, current);
  const FaceJoints joints3 = data.face_joints.leftCols(3);
  const PoseCoeffs coeffs3 = data.pose_coeffs.leftCols(9 * (1 + 3 * kFeaturesPerJoint));
  ReplacePayloadBytes(&v3, MatrixBytes(joints3), MatrixBytes(data.face_joints));
  ReplacePayloadBytes(&v3, MatrixBytes(coeffs3), MatrixBytes(data.pose_coeffs));
  Poke<uint32_t>(&v3, kVersionOffset, 3);
  ResealPayload(&v3);
  const size_t nf = static_cast<size_t>(data.face_joints.rows());
  EXPECT_EQ(v3.size() - WithoutFittedLibrary(data, current).size(),
            nf * (sizeof(int) + sizeof(float) * 9 * kFeaturesPerJoint));
  WriteFileBytes(Path("v3.ssm"), v3);
  const absl::StatusOr<ModelData> read3 = ReadModelData(Path("v3.ssm"));
  ASSERT_TRUE(read3.ok()) << read3.status();
  ExpectBitExact(data, *read3);
  absl::StatusOr<ModelFileInfo> info = ReadModelFileInfo(Path("v3.ssm"));
  ASSERT_TRUE(info.ok()) << info.status();
  EXPECT_EQ(info->version, 3u);
  ASSERT_TRUE(SaveModel(*read3, Path("again.ssm")).ok());
  EXPECT_EQ(ReadFileBytes(Path("again.ssm")), current);
  // Version 3 has four slots: the current file's three-slot matrix is refused there by name.
  std::string narrow = current;
  Poke<uint32_t>(&narrow, kVersionOffset, 3);
  ResealPayload(&narrow);
  WriteFileBytes(Path("narrow.ssm"), narrow);
  absl::Status s = ReadModelData(Path("narrow.ssm")).status();
  EXPECT_TRUE(absl::IsDataLoss(s)) << s;
  EXPECT_THAT(Message(s), HasSubstr("face joints is 4 x 3, expected any x 4"));
  // Pose coefficients that do not match the stored slots are refused with both widths.
  std::string mismatched = current;
  const PoseCoeffs coeffs2 = data.pose_coeffs.leftCols(9 * (1 + 2 * kFeaturesPerJoint));
  ReplacePayloadBytes(&mismatched, MatrixBytes(coeffs3), MatrixBytes(coeffs2));
  ResealPayload(&mismatched);
  WriteFileBytes(Path("mismatched.ssm"), mismatched);
  s = ReadModelData(Path("mismatched.ssm")).status();
  EXPECT_TRUE(absl::IsDataLoss(s)) << s;
  EXPECT_THAT(Message(s),
              HasSubstr("pose coefficients is 4 x 171, expected 4 x 252 for 3 joint slots"));
  // More slots than the runtime has.
  std::string too_many = current;
  const FaceJoints joints5 = FaceJoints::Constant(static_cast<Eigen::Index>(nf), 5, 1);
  ReplacePayloadBytes(&too_many, MatrixBytes(joints3), MatrixBytes(joints5));
  ResealPayload(&too_many);
  WriteFileBytes(Path("too_many.ssm"), too_many);
  s = ReadModelData(Path("too_many.ssm")).status();
  EXPECT_TRUE(absl::IsDataLoss(s)) << s;
  EXPECT_THAT(Message(s), HasSubstr("face joints has 5 slots, at most 4"));
}

// A model with no joint slot in use (every face_joints entry empty) stores none.
TEST_F(ModelIoTest, AModelWithoutJointSlotsRoundTrips) {
  ModelData data = MakeSampleData(6);
  data.face_joints.setConstant(-1);
  data.pose_coeffs.rightCols(kQCoeffsPerFace - 9).setZero();
  ASSERT_TRUE(SaveModel(data, Path("m.ssm")).ok());
  const absl::StatusOr<ModelData> read = ReadModelData(Path("m.ssm"));
  ASSERT_TRUE(read.ok()) << read.status();
  ExpectBitExact(data, *read);
}

TEST_F(ModelIoTest, Version1FilesLoadWithAnEmptyPoseLibrary) {
  const ModelData data = MakeTwoSlotSampleData(3);
  ASSERT_TRUE(SaveModel(data, Path("m.ssm")).ok());
  WriteFileBytes(Path("v1.ssm"), AsVersion1(data, AsVersion2(data, ReadFileBytes(Path("m.ssm")))));
  const absl::StatusOr<ModelData> read = ReadModelData(Path("v1.ssm"));
  ASSERT_TRUE(read.ok()) << read.status();
  EXPECT_EQ(read->pose_library.rows(), 0);
  ModelData expected = data;
  expected.pose_library.resize(0, 0);
  ExpectBitExact(expected, *read);
  absl::StatusOr<ModelFileInfo> info = ReadModelFileInfo(Path("v1.ssm"));
  ASSERT_TRUE(info.ok()) << info.status();
  EXPECT_EQ(info->version, 1u);
}

TEST_F(ModelIoTest, CorruptPoseLibraryIsDataLoss) {
  const ModelData data = MakeSampleData(4);
  ASSERT_TRUE(SaveModel(data, Path("m.ssm")).ok());
  const std::string full = ReadFileBytes(Path("m.ssm"));
  const size_t library =
      WithoutFittedLibrary(data, full).size() - 16 - sizeof(double) * data.pose_library.size();
  const auto read = [&](const std::string& bytes) {
    WriteFileBytes(Path("bad.ssm"), bytes);
    return ReadModelData(Path("bad.ssm")).status();
  };
  {  // Cut inside the section, resealed: the rows announced are not there.
    std::string bytes = full.substr(0, full.size() - 8);
    ResealPayload(&bytes);
    const absl::Status s = read(bytes);
    EXPECT_TRUE(absl::IsDataLoss(s)) << s;
    EXPECT_THAT(Message(s), AllOf(HasSubstr("pose library"), HasSubstr("payload bytes remain")));
  }
  {  // The section missing altogether from a current-version file.
    std::string bytes = full.substr(0, library);
    ResealPayload(&bytes);
    const absl::Status s = read(bytes);
    EXPECT_TRUE(absl::IsDataLoss(s)) << s;
    EXPECT_THAT(Message(s), HasSubstr("pose library"));
  }
  {  // The same numbers as 6 poses of 3 (not 3 per part), with a valid checksum.
    std::string bytes = full;
    Poke<uint64_t>(&bytes, library, 6);
    Poke<uint64_t>(&bytes, library + 8, 3);
    ResealPayload(&bytes);
    const absl::Status s = read(bytes);
    EXPECT_TRUE(absl::IsDataLoss(s)) << s;
    EXPECT_THAT(Message(s),
                AllOf(HasSubstr("pose library has 3 columns, expected 9"), HasSubstr("3 x parts")));
  }
  {  // A non-finite rotation, with a valid checksum.
    std::string bytes = full;
    Poke<double>(&bytes, library + 16 + 8, std::numeric_limits<double>::quiet_NaN());
    ResealPayload(&bytes);
    const absl::Status s = read(bytes);
    EXPECT_TRUE(absl::IsDataLoss(s)) << s;
    EXPECT_THAT(Message(s), HasSubstr("pose library has a non-finite rotation"));
  }
  {  // A flipped byte in the section without resealing: the checksum says so.
    std::string bytes = full;
    bytes[library + 20] ^= 0x10;
    EXPECT_THAT(Message(read(bytes)), HasSubstr("checksum mismatch"));
  }
  // Saving refuses a library of the wrong width and writes nothing.
  ModelData wrong = data;
  wrong.pose_library.resize(1, 4);
  wrong.pose_library.setZero();
  const absl::Status s = SaveModel(wrong, Path("wrong.ssm"));
  EXPECT_TRUE(absl::IsInvalidArgument(s)) << s;
  EXPECT_FALSE(std::filesystem::exists(Path("wrong.ssm")));
}

// Version 5 adds the pose library as the model fits it (one row per library row); version 4
// files load with it empty, which the fit reads as "start from the library's own rows".
TEST_F(ModelIoTest, FittedPoseLibraryRoundTripsAndVersion4FilesLoadWithoutIt) {
  ModelData data = MakeSampleData(9);
  std::mt19937 rng(19);
  data.pose_library_fitted.resize(data.pose_library.rows(), data.pose_library.cols());
  FillRandom(&data.pose_library_fitted, &rng);
  ASSERT_TRUE(SaveModel(data, Path("m.ssm")).ok());
  const std::string current = ReadFileBytes(Path("m.ssm"));
  const absl::StatusOr<ModelData> read = ReadModelData(Path("m.ssm"));
  ASSERT_TRUE(read.ok()) << read.status();
  ExpectBitExact(data, *read);

  std::string v4 = WithoutFittedLibrary(data, current);
  Poke<uint32_t>(&v4, kVersionOffset, 4);
  ResealPayload(&v4);
  WriteFileBytes(Path("v4.ssm"), v4);
  const absl::StatusOr<ModelData> read4 = ReadModelData(Path("v4.ssm"));
  ASSERT_TRUE(read4.ok()) << read4.status();
  ModelData expected = data;
  expected.pose_library_fitted.resize(0, 0);
  ExpectBitExact(expected, *read4);

  {  // A non-finite fitted rotation, with a valid checksum.
    std::string bytes = current;
    const size_t fitted = current.size() - 16 - sizeof(double) * data.pose_library_fitted.size();
    Poke<double>(&bytes, fitted + 16 + 8, std::numeric_limits<double>::quiet_NaN());
    ResealPayload(&bytes);
    WriteFileBytes(Path("nan.ssm"), bytes);
    const absl::Status s = ReadModelData(Path("nan.ssm")).status();
    EXPECT_TRUE(absl::IsDataLoss(s)) << s;
    EXPECT_THAT(Message(s), HasSubstr("fitted pose library has a non-finite rotation"));
  }
  // Saving refuses a fitted library with other rows than the library, and writes nothing.
  ModelData wrong = data;
  wrong.pose_library_fitted.conservativeResize(1, Eigen::NoChange);
  const absl::Status s = SaveModel(wrong, Path("wrong.ssm"));
  EXPECT_TRUE(absl::IsInvalidArgument(s)) << s;
  EXPECT_THAT(Message(s), HasSubstr("fitted pose library has 1 rows, the pose library 2"));
  EXPECT_FALSE(std::filesystem::exists(Path("wrong.ssm")));
}

TEST_F(ModelIoTest, UnknownVariantIsRejected) {
  ASSERT_TRUE(SaveModel(MakeSampleData(1), Path("m.ssm")).ok());
  std::string bytes = ReadFileBytes(Path("m.ssm"));
  Poke<uint32_t>(&bytes, kVariantOffset, 17);
  WriteFileBytes(Path("m.ssm"), bytes);
  EXPECT_THAT(Message(ReadModelData(Path("m.ssm")).status()), HasSubstr("unknown variant 17"));
}

TEST_F(ModelIoTest, TruncatedAndOverlongFilesAreRejected) {
  ASSERT_TRUE(SaveModel(MakeSampleData(2), Path("m.ssm")).ok());
  const std::string full = ReadFileBytes(Path("m.ssm"));
  const size_t payload = full.size() - kHeaderBytes;
  WriteFileBytes(Path("m.ssm"), full.substr(0, full.size() - 10));
  absl::Status s = ReadModelData(Path("m.ssm")).status();
  EXPECT_TRUE(absl::IsDataLoss(s)) << s;
  EXPECT_THAT(Message(s), HasSubstr("truncated: header says " + std::to_string(payload) +
                                    " payload bytes, file has " + std::to_string(payload - 10)));
  EXPECT_THAT(Message(ReadModelFileInfo(Path("m.ssm")).status()), HasSubstr("truncated"));
  WriteFileBytes(Path("m.ssm"), full + "extra");
  s = ReadModelData(Path("m.ssm")).status();
  EXPECT_TRUE(absl::IsDataLoss(s)) << s;
  EXPECT_THAT(Message(s), HasSubstr("file has " + std::to_string(payload + 5)));
  // Every cut through the header and the first payload fields, then every 23rd, is DataLoss.
  for (size_t n = 0; n < full.size(); n += n < 2 * kHeaderBytes ? 1 : 23) {
    WriteFileBytes(Path("m.ssm"), full.substr(0, n));
    s = ReadModelData(Path("m.ssm")).status();
    EXPECT_TRUE(absl::IsDataLoss(s)) << "cut at " << n << ": " << s;
  }
}

TEST_F(ModelIoTest, FlippedPayloadByteIsChecksumMismatch) {
  ASSERT_TRUE(SaveModel(MakeSampleData(3), Path("m.ssm")).ok());
  const std::string full = ReadFileBytes(Path("m.ssm"));
  // Every byte of the first 600 payload bytes (the template arrays, with the dims and length
  // fields that the parser reads: a corrupted length must be reported as the corruption, not as
  // its symptom), then every 7th byte to the end.
  for (size_t offset = kHeaderBytes; offset < full.size();
       offset += offset < kHeaderBytes + 600 ? 1 : 7) {
    std::string bytes = full;
    bytes[offset] ^= 0x10;
    WriteFileBytes(Path("m.ssm"), bytes);
    const absl::Status s = ReadModelData(Path("m.ssm")).status();
    ASSERT_TRUE(absl::IsDataLoss(s)) << offset << ": " << s;
    ASSERT_THAT(Message(s), HasSubstr("checksum mismatch")) << offset;
  }
}

TEST_F(ModelIoTest, InconsistentCountsWithAValidChecksum) {
  const ModelData data = MakeSampleData(4);
  ASSERT_TRUE(SaveModel(data, Path("m.ssm")).ok());
  const std::string full = ReadFileBytes(Path("m.ssm"));

  // A header count that disagrees with the (intact, checksummed) payload.
  std::string bytes = full;
  Poke<int64_t>(&bytes, kFacesCountOffset, 5);
  WriteFileBytes(Path("m.ssm"), bytes);
  absl::Status s = ReadModelData(Path("m.ssm")).status();
  EXPECT_TRUE(absl::IsDataLoss(s)) << s;
  EXPECT_THAT(Message(s), HasSubstr("inconsistent counts: template faces: 4, but the header says "
                                    "5 faces"));

  // A payload array that disagrees with the header, resealed with a correct checksum: drop the
  // last entry of the face mirror (u64 size 4, then int32 {1, 0, 3, 2}).
  std::string needle;
  const uint64_t four = 4;
  needle.append(reinterpret_cast<const char*>(&four), 8);
  for (const int32_t v : data.body.face_mirror) needle.append(reinterpret_cast<const char*>(&v), 4);
  bytes = full;
  const size_t at = bytes.find(needle, kHeaderBytes);
  ASSERT_NE(at, std::string::npos);
  ASSERT_EQ(bytes.find(needle, at + 1), std::string::npos);
  Poke<uint64_t>(&bytes, at, 3);
  bytes.erase(at + 8 + 12, 4);
  ResealPayload(&bytes);
  WriteFileBytes(Path("m.ssm"), bytes);
  s = ReadModelData(Path("m.ssm")).status();
  EXPECT_TRUE(absl::IsDataLoss(s)) << s;
  EXPECT_THAT(Message(s),
              HasSubstr("inconsistent counts: face mirror: 3, but the header says 4 faces"));

  // A well-formed payload with bytes left over after the last field.
  bytes = full + std::string(3, '\0');
  ResealPayload(&bytes);
  WriteFileBytes(Path("m.ssm"), bytes);
  EXPECT_THAT(Message(ReadModelData(Path("m.ssm")).status()),
              HasSubstr("3 bytes left after the last field"));
}

TEST_F(ModelIoTest, AbsurdLengthsWithAValidChecksumDoNotAllocate) {
  const ModelData data = MakeSampleData(5);
  ASSERT_TRUE(SaveModel(data, Path("m.ssm")).ok());
  std::string bytes = ReadFileBytes(Path("m.ssm"));
  // The first payload field is the rows of the template vertices.
  Poke<uint64_t>(&bytes, kHeaderBytes, uint64_t{1} << 60);
  ResealPayload(&bytes);
  WriteFileBytes(Path("m.ssm"), bytes);
  absl::Status s = ReadModelData(Path("m.ssm")).status();
  EXPECT_TRUE(absl::IsDataLoss(s)) << s;
  EXPECT_THAT(Message(s), AllOf(HasSubstr("template vertices"), HasSubstr("absurd dims")));
  Poke<uint64_t>(&bytes, kHeaderBytes, uint64_t{1} << 30);  // plausible, but not in this file
  ResealPayload(&bytes);
  WriteFileBytes(Path("m.ssm"), bytes);
  s = ReadModelData(Path("m.ssm")).status();
  EXPECT_THAT(Message(s), AllOf(HasSubstr("template vertices"), HasSubstr("payload bytes remain")));
}

TEST_F(ModelIoTest, RandomBytesNeverCrash) {
  ASSERT_TRUE(SaveModel(MakeSampleData(6), Path("valid.ssm")).ok());
  const std::string valid = ReadFileBytes(Path("valid.ssm"));
  std::mt19937 rng(4321);
  for (int trial = 0; trial < 600; ++trial) {
    std::string bytes;
    switch (trial % 3) {
      case 0:  // noise
        bytes.resize(rng() % 512);
        for (char& c : bytes) c = static_cast<char>(rng());
        break;
      case 1:  // a valid header, then noise (resealed half of the time so the parser sees it)
        bytes = valid.substr(0, kHeaderBytes);
        bytes.resize(kHeaderBytes + rng() % 4096);
        for (size_t i = kHeaderBytes; i < bytes.size(); ++i) bytes[i] = static_cast<char>(rng());
        if (rng() % 2) ResealPayload(&bytes);
        break;
      default:  // a valid file with a few bytes changed, maybe resealed, maybe cut
        bytes = valid;
        for (int k = 0, n = 1 + static_cast<int>(rng() % 4); k < n; ++k) {
          bytes[rng() % bytes.size()] = static_cast<char>(rng());
        }
        if (rng() % 2) ResealPayload(&bytes);
        if (rng() % 4 == 0) bytes.resize(rng() % bytes.size());
        break;
    }
    WriteFileBytes(Path("r.ssm"), bytes);
    const absl::StatusOr<ModelData> read = ReadModelData(Path("r.ssm"));
    const absl::StatusOr<ModelFileInfo> info = ReadModelFileInfo(Path("r.ssm"));
    if (!read.ok()) {
      EXPECT_TRUE(absl::IsDataLoss(read.status())) << "trial " << trial << ": " << read.status();
    }
    if (!info.ok()) {
      EXPECT_TRUE(absl::IsDataLoss(info.status())) << "trial " << trial;
    }
    if (trial % 3 == 0) {
      EXPECT_FALSE(read.ok()) << "trial " << trial;
    }
  }
}

TEST_F(ModelIoTest, SaveRefusesInconsistentDataAndWritesNothing) {
  ModelData data = MakeSampleData(10);
  data.body.vertex_mirror.pop_back();
  const absl::Status s = SaveModel(data, Path("m.ssm"));
  EXPECT_TRUE(absl::IsInvalidArgument(s)) << s;
  EXPECT_THAT(Message(s), HasSubstr("vertex mirror: 5, but the header says 6 vertices"));
  EXPECT_TRUE(std::filesystem::is_empty(dir()));
}

TEST_F(ModelIoTest, SaveIsAtomic) {
  ASSERT_TRUE(SaveModel(MakeSampleData(11), Path("m.ssm")).ok());
  const std::string first = ReadFileBytes(Path("m.ssm"));
  ModelData second = MakeSampleData(12);
  second.training_info = "second";
  ASSERT_TRUE(SaveModel(second, Path("m.ssm")).ok());
  EXPECT_NE(ReadFileBytes(Path("m.ssm")), first);
  absl::StatusOr<ModelData> read = ReadModelData(Path("m.ssm"));
  ASSERT_TRUE(read.ok()) << read.status();
  EXPECT_EQ(read->training_info, "second");
  // Nothing but the model itself is left in the directory.
  std::vector<std::string> names;
  for (const auto& e : std::filesystem::directory_iterator(dir())) {
    names.push_back(e.path().filename().string());
  }
  EXPECT_EQ(names, std::vector<std::string>{"m.ssm"});
  // A failed save (no such directory) reports the path and leaves nothing behind.
  const absl::Status s = SaveModel(second, Path("nowhere/m.ssm"));
  EXPECT_FALSE(s.ok());
  EXPECT_THAT(Message(s), HasSubstr("nowhere/m.ssm"));
}

TEST_F(ModelIoTest, LoadModelCreatesTheBodyModel) {
  const ModelData toy = testutil::MakeToyModelData(/*num_shape_components=*/4, /*seed=*/3);
  ASSERT_TRUE(SaveModel(toy, Path("toy.ssm")).ok());
  const absl::StatusOr<std::shared_ptr<const BodyModel>> model = LoadModel(Path("toy.ssm"));
  ASSERT_TRUE(model.ok()) << model.status();
  EXPECT_EQ((*model)->num_vertices(), toy.body.num_vertices());
  EXPECT_EQ((*model)->num_faces(), toy.body.num_faces());
  EXPECT_EQ((*model)->num_parts(), toy.body.num_parts());
  EXPECT_EQ((*model)->num_shape_components(), 4);
  ExpectBitExact((*model)->data(), toy);
}

TEST_F(ModelIoTest, EveryToyVariantRoundTrips) {
  for (const Variant variant :
       {Variant::kSymmetric, Variant::kBlend, Variant::kScape, Variant::kVertex}) {
    SCOPED_TRACE(VariantName(variant));
    testutil::ToyModelOptions options;
    options.variant = variant;
    options.num_shape_components = 3;
    options.num_asym_components = variant == Variant::kSymmetric ? 2 : 0;
    const ModelData toy = testutil::MakeToyModelData(options);
    ASSERT_TRUE(SaveModel(toy, Path("toy.ssm")).ok());
    const absl::StatusOr<ModelData> read = ReadModelData(Path("toy.ssm"));
    ASSERT_TRUE(read.ok()) << read.status();
    ExpectBitExact(*read, toy);
    const absl::StatusOr<ModelFileInfo> info = ReadModelFileInfo(Path("toy.ssm"));
    ASSERT_TRUE(info.ok()) << info.status();
    EXPECT_EQ(info->variant, variant);
    EXPECT_EQ(info->num_shape_components, 3);
    EXPECT_EQ(info->num_asym_components, options.num_asym_components);
  }
}

TEST_F(ModelIoTest, IntactFileWithAnInvalidModelIsInvalidArgument) {
  ModelData toy = testutil::MakeToyModelData(/*num_shape_components=*/2, /*seed=*/5);
  toy.body.faces(0, 1) = toy.body.num_vertices() + 100;  // counts agree, the index does not
  ASSERT_TRUE(SaveModel(toy, Path("bad.ssm")).ok());
  ASSERT_TRUE(ReadModelData(Path("bad.ssm")).ok());
  const absl::Status s = LoadModel(Path("bad.ssm")).status();
  EXPECT_TRUE(absl::IsInvalidArgument(s)) << s;
  EXPECT_THAT(Message(s), AllOf(HasSubstr("bad.ssm"), HasSubstr("invalid model")));
}

}  // namespace
}  // namespace symscape
