// .ssm files with arrays large enough (>= 32 MiB) to take the two-thread read path of
// model_io.cc: bit-exact round trip and checksum errors in either half of a split array.
#include <stdlib.h>
#include <unistd.h>

#include <cstdint>
#include <cstring>
#include <filesystem>
#include <fstream>
#include <iterator>
#include <random>
#include <string>

#include "gmock/gmock.h"
#include "gtest/gtest.h"
#include "symscape/model_io.h"

namespace symscape {
namespace {

using ::testing::HasSubstr;

constexpr size_t kHeaderBytes = 100;
// 9 floats per row: 1,000,003 rows are 36 MB, an odd size, so that the halves split unevenly.
constexpr int64_t kBasisRows = 1000003;

class ModelIoLargeTest : public ::testing::Test {
 protected:
  void SetUp() override {
    std::string templ = (std::filesystem::temp_directory_path() / "ssm-large-XXXXXX").string();
    ASSERT_NE(mkdtemp(templ.data()), nullptr);
    dir_ = templ;
  }
  void TearDown() override { std::filesystem::remove_all(dir_); }
  std::string Path(const std::string& name) const { return dir_ + "/" + name; }

  std::string dir_;
};

// One triangle, one part, and a shape basis of kBasisRows x 9 random floats (not a valid body
// model: ReadModelData checks the file's structure, not the model).
ModelData MakeLargeData() {
  ModelData d;
  d.variant = Variant::kBlend;
  BodyTemplate& b = d.body;
  b.vertices.resize(3, 3);
  b.vertices << 0, 0, 0, 1, 0, 0, 0, 1, 0;
  b.faces.resize(1, 3);
  b.faces << 0, 1, 2;
  b.vertex_mirror = {0, 2, 1};
  b.face_mirror = {0};
  b.parts.names = {"root"};
  b.parts.parent = {-1};
  b.parts.mirror = {0};
  b.face_part = {0};
  b.joints.setZero(1, 3);
  b.skin_weights.assign(3, {{0, 1.0}});
  d.shape_mean.setZero(1, 9);
  d.shape_basis.resize(kBasisRows, 9);
  std::mt19937 rng(11);
  for (Eigen::Index i = 0; i < d.shape_basis.size(); ++i) {
    d.shape_basis.data()[i] = static_cast<float>(static_cast<int32_t>(rng())) * 1e-9f;
  }
  d.shape_variances.setOnes(kBasisRows);
  return d;
}

// Offset of the first shape-basis element in the file written by SaveModel.
size_t BasisOffset(const std::string& bytes, const ModelData& d) {
  const size_t basis_bytes = static_cast<size_t>(d.shape_basis.size()) * sizeof(float);
  // The basis is the only array of this size; find it by content (its first 16 bytes).
  const std::string head(reinterpret_cast<const char*>(d.shape_basis.data()), 16);
  const size_t at = bytes.find(head, kHeaderBytes);
  EXPECT_NE(at, std::string::npos);
  EXPECT_LE(at + basis_bytes, bytes.size());
  return at;
}

std::string ReadBytes(const std::string& path) {
  std::ifstream in(path, std::ios::binary);
  return std::string(std::istreambuf_iterator<char>(in), {});
}

void WriteBytes(const std::string& path, const std::string& bytes) {
  std::ofstream out(path, std::ios::binary | std::ios::trunc);
  out.write(bytes.data(), static_cast<std::streamsize>(bytes.size()));
}

TEST_F(ModelIoLargeTest, SplitReadRoundTripIsBitExact) {
  const ModelData data = MakeLargeData();
  ASSERT_GE(data.shape_basis.size() * sizeof(float), size_t{32} << 20);
  ASSERT_TRUE(SaveModel(data, Path("m.ssm")).ok());
  const absl::StatusOr<ModelData> read = ReadModelData(Path("m.ssm"));
  ASSERT_TRUE(read.ok()) << read.status();
  ASSERT_EQ(read->shape_basis.rows(), kBasisRows);
  ASSERT_EQ(read->shape_basis.cols(), 9);
  EXPECT_EQ(std::memcmp(read->shape_basis.data(), data.shape_basis.data(),
                        data.shape_basis.size() * sizeof(float)),
            0);
  // The fields after the split array are read from the right place.
  EXPECT_EQ(read->shape_variances.size(), kBasisRows);
  EXPECT_EQ(read->shape_variances, data.shape_variances);
  EXPECT_EQ(read->body.face_mirror, data.body.face_mirror);
  // And the file re-saved from what was read is the same file.
  ASSERT_TRUE(SaveModel(*read, Path("again.ssm")).ok());
  EXPECT_EQ(ReadBytes(Path("m.ssm")), ReadBytes(Path("again.ssm")));
}

TEST_F(ModelIoLargeTest, CorruptionInEitherHalfIsAChecksumMismatch) {
  const ModelData data = MakeLargeData();
  ASSERT_TRUE(SaveModel(data, Path("m.ssm")).ok());
  const std::string bytes = ReadBytes(Path("m.ssm"));
  const size_t basis = BasisOffset(bytes, data);
  const size_t basis_bytes = static_cast<size_t>(data.shape_basis.size()) * sizeof(float);
  for (const size_t at : {basis + 5, basis + basis_bytes / 2 + 4096, basis + basis_bytes - 1}) {
    std::string corrupt = bytes;
    corrupt[at] = static_cast<char>(corrupt[at] ^ 0x20);
    WriteBytes(Path("bad.ssm"), corrupt);
    const absl::StatusOr<ModelData> read = ReadModelData(Path("bad.ssm"));
    ASSERT_FALSE(read.ok()) << "byte " << at << " flipped";
    EXPECT_EQ(read.status().code(), absl::StatusCode::kDataLoss);
    EXPECT_THAT(std::string(read.status().message()), HasSubstr("checksum mismatch"))
        << "byte " << at;
  }
}

}  // namespace
}  // namespace symscape
