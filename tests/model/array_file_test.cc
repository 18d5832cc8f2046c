#include "symscape/array_file.h"

#include <unistd.h>

#include <cstdint>
#include <cstring>
#include <filesystem>
#include <fstream>
#include <iterator>
#include <random>
#include <string>
#include <vector>

#include "gmock/gmock.h"
#include "gtest/gtest.h"
#include "testutil/files.h"

namespace symscape {
namespace {

using ::testing::AllOf;
using ::testing::HasSubstr;

using ArrayFileTest = testutil::TempDirTest;
using testutil::ReadFileBytes;
using testutil::WriteFileBytes;

template <typename T>
void Put(std::string* out, T value) {
  out->append(reinterpret_cast<const char*>(&value), sizeof(T));
}

// Builds .ssa bytes by hand, following the layout documented in array_file.h.
struct RawEntry {
  std::string name;
  uint32_t dtype;
  std::vector<uint64_t> dims;
  std::string data;
};
std::string BuildRaw(const std::vector<RawEntry>& entries, bool valid_crc = true,
                     uint32_t version = 1) {
  std::string out = "SSARRAY1";
  Put<uint32_t>(&out, version);
  Put<uint32_t>(&out, static_cast<uint32_t>(entries.size()));
  for (const RawEntry& e : entries) {
    Put<uint32_t>(&out, static_cast<uint32_t>(e.name.size()));
    out += e.name;
    Put<uint32_t>(&out, e.dtype);
    Put<uint32_t>(&out, static_cast<uint32_t>(e.dims.size()));
    for (const uint64_t d : e.dims) Put<uint64_t>(&out, d);
    out += e.data;
  }
  const uint32_t crc = Crc32(out.data(), out.size());
  Put<uint32_t>(&out, valid_crc ? crc : crc ^ 0x1u);
  return out;
}

ArrayBundle SampleBundle() {
  ArrayBundle bundle;
  const std::vector<float> floats = {1.5f, -0.0f, 3.25e-39f /* denormal */, 1e30f, -7.0f, 0.1f};
  bundle["floats"] = NamedArray::FromFloats(floats.data(), {2, 3});
  const std::vector<int32_t> ints = {-1, 0, 2147483647, -2147483647 - 1};
  bundle["ints"] = NamedArray::FromInts(ints.data(), {4});
  bundle["text"] = NamedArray::FromString(std::string("manifest\0with nul \xc3\xa9", 21));
  bundle["empty"] = NamedArray::FromFloats(nullptr, {0, 3});
  const float scalar = 42.0f;
  bundle["scalar"] = NamedArray::FromFloats(&scalar, {});
  return bundle;
}

TEST(Crc32Test, MatchesTheStandardCheckValueAndChains) {
  const std::string check = "123456789";
  EXPECT_EQ(Crc32(check.data(), check.size()), 0xCBF43926u);
  const uint32_t first = Crc32(check.data(), 4);
  EXPECT_EQ(Crc32(check.data() + 4, check.size() - 4, first), 0xCBF43926u);
  EXPECT_EQ(Crc32(nullptr, 0), 0u);
}

TEST(NamedArrayTest, HelpersKeepDimsAndBytes) {
  const std::vector<float> f = {1, 2, 3, 4, 5, 6};
  const NamedArray a = NamedArray::FromFloats(f.data(), {3, 2});
  EXPECT_EQ(a.dtype, DType::kFloat32);
  EXPECT_EQ(a.NumElements(), 6u);
  ASSERT_EQ(a.bytes.size(), 24u);
  EXPECT_EQ(a.f32()[5], 6.0f);
  const int32_t i[] = {7, -8};
  const NamedArray b = NamedArray::FromInts(i, {2});
  EXPECT_EQ(b.dtype, DType::kInt32);
  EXPECT_EQ(b.i32()[1], -8);
  const NamedArray s = NamedArray::FromString("abc");
  EXPECT_EQ(s.dtype, DType::kUInt8);
  EXPECT_EQ(s.dims, std::vector<uint64_t>{3});
  EXPECT_EQ(s.AsString(), "abc");
  EXPECT_EQ(NamedArray::FromFloats(nullptr, {4, 0}).NumElements(), 0u);
}

TEST_F(ArrayFileTest, RoundTripIsBitExact) {
  const ArrayBundle bundle = SampleBundle();
  ASSERT_TRUE(WriteArrayBundle(bundle, Path("a.ssa")).ok());
  const absl::StatusOr<ArrayBundle> read = ReadArrayBundle(Path("a.ssa"));
  ASSERT_TRUE(read.ok()) << read.status();
  ASSERT_EQ(read->size(), bundle.size());
  for (const auto& [name, array] : bundle) {
    SCOPED_TRACE(name);
    ASSERT_EQ(read->count(name), 1u);
    const NamedArray& r = read->at(name);
    EXPECT_EQ(r.dtype, array.dtype);
    EXPECT_EQ(r.dims, array.dims);
    EXPECT_EQ(r.bytes, array.bytes);
  }
  EXPECT_EQ(read->at("text").AsString(), std::string("manifest\0with nul \xc3\xa9", 21));
  // The file is exactly the layout documented in array_file.h (entries in name order).
  std::vector<RawEntry> raw;
  for (const auto& [name, array] : bundle) {
    raw.push_back({name, static_cast<uint32_t>(array.dtype), array.dims,
                   std::string(array.bytes.begin(), array.bytes.end())});
  }
  EXPECT_EQ(ReadFileBytes(Path("a.ssa")), BuildRaw(raw));
  EXPECT_EQ(ReadFileBytes(Path("a.ssa")).size(), 20u + 5 * 12 + 25 + 8 * 6 + 65);
}

TEST_F(ArrayFileTest, EmptyBundleRoundTrips) {
  ASSERT_TRUE(WriteArrayBundle({}, Path("e.ssa")).ok());
  const absl::StatusOr<ArrayBundle> read = ReadArrayBundle(Path("e.ssa"));
  ASSERT_TRUE(read.ok()) << read.status();
  EXPECT_TRUE(read->empty());
}

TEST_F(ArrayFileTest, MissingFileIsNotFound) {
  const absl::StatusOr<ArrayBundle> read = ReadArrayBundle(Path("nope.ssa"));
  EXPECT_TRUE(absl::IsNotFound(read.status())) << read.status();
  EXPECT_THAT(std::string(read.status().message()), HasSubstr("nope.ssa"));
}

TEST_F(ArrayFileTest, BadMagicIsDataLoss) {
  WriteFileBytes(Path("m.ssa"), "this is not an array file at all");
  const absl::StatusOr<ArrayBundle> read = ReadArrayBundle(Path("m.ssa"));
  EXPECT_TRUE(absl::IsDataLoss(read.status())) << read.status();
  EXPECT_THAT(std::string(read.status().message()),
              AllOf(HasSubstr("m.ssa"), HasSubstr("bad magic")));
}

TEST_F(ArrayFileTest, UnsupportedVersionIsDataLoss) {
  WriteFileBytes(Path("v.ssa"), BuildRaw({}, true, /*version=*/99));
  const absl::StatusOr<ArrayBundle> read = ReadArrayBundle(Path("v.ssa"));
  EXPECT_TRUE(absl::IsDataLoss(read.status())) << read.status();
  EXPECT_THAT(std::string(read.status().message()),
              HasSubstr("unsupported array file version 99 (this build reads 1)"));
}

TEST_F(ArrayFileTest, TruncationNamesTheEntryAndTheBytesExpected) {
  ASSERT_TRUE(WriteArrayBundle(SampleBundle(), Path("t.ssa")).ok());
  const std::string full = ReadFileBytes(Path("t.ssa"));
  // Entries are stored in name order: empty, floats, ints, scalar, text. Cut inside the data of
  // "text" (21 bytes, followed by the 4-byte checksum): 10 of its bytes remain.
  WriteFileBytes(Path("t.ssa"), full.substr(0, full.size() - 4 - 11));
  absl::StatusOr<ArrayBundle> read = ReadArrayBundle(Path("t.ssa"));
  EXPECT_TRUE(absl::IsDataLoss(read.status())) << read.status();
  EXPECT_THAT(std::string(read.status().message()),
              AllOf(HasSubstr("t.ssa"), HasSubstr("truncated"), HasSubstr("entry #4 'text'"),
                    HasSubstr("needs 21 data bytes"), HasSubstr("only 10 remain")));
  // Only the checksum missing.
  WriteFileBytes(Path("t.ssa"), full.substr(0, full.size() - 2));
  read = ReadArrayBundle(Path("t.ssa"));
  EXPECT_THAT(std::string(read.status().message()),
              AllOf(HasSubstr("truncated"), HasSubstr("checksum needs 4 bytes")));
  // Every possible cut is rejected as DataLoss.
  for (size_t n = 0; n < full.size(); ++n) {
    WriteFileBytes(Path("t.ssa"), full.substr(0, n));
    read = ReadArrayBundle(Path("t.ssa"));
    EXPECT_TRUE(absl::IsDataLoss(read.status())) << "cut at " << n << ": " << read.status();
  }
}

TEST_F(ArrayFileTest, FlippedDataByteIsChecksumMismatch) {
  ASSERT_TRUE(WriteArrayBundle(SampleBundle(), Path("c.ssa")).ok());
  std::string bytes = ReadFileBytes(Path("c.ssa"));
  bytes[bytes.size() - 10] ^= 0x20;  // inside the "text" data
  WriteFileBytes(Path("c.ssa"), bytes);
  const absl::StatusOr<ArrayBundle> read = ReadArrayBundle(Path("c.ssa"));
  EXPECT_TRUE(absl::IsDataLoss(read.status())) << read.status();
  EXPECT_THAT(std::string(read.status().message()),
              AllOf(HasSubstr("c.ssa"), HasSubstr("checksum mismatch")));
}

TEST_F(ArrayFileTest, UnknownDtypeIsReportedWhenTheChecksumHolds) {
  WriteFileBytes(Path("d.ssa"), BuildRaw({{"x", 7, {2}, "ab"}}));
  absl::StatusOr<ArrayBundle> read = ReadArrayBundle(Path("d.ssa"));
  EXPECT_TRUE(absl::IsDataLoss(read.status())) << read.status();
  EXPECT_THAT(std::string(read.status().message()),
              AllOf(HasSubstr("unknown dtype 7"), HasSubstr("'x'")));
  // With a broken checksum the odd field is reported as a symptom of the corruption.
  WriteFileBytes(Path("d.ssa"), BuildRaw({{"x", 7, {2}, "ab"}}, /*valid_crc=*/false));
  read = ReadArrayBundle(Path("d.ssa"));
  EXPECT_THAT(std::string(read.status().message()),
              AllOf(HasSubstr("checksum mismatch"), HasSubstr("unknown dtype 7")));
}

TEST_F(ArrayFileTest, AbsurdDimsAreRejectedWithoutAllocating) {
  const uint64_t huge = uint64_t{1} << 62;
  WriteFileBytes(Path("a.ssa"), BuildRaw({{"big", 0, {huge, huge}, ""}}));
  absl::StatusOr<ArrayBundle> read = ReadArrayBundle(Path("a.ssa"));
  EXPECT_TRUE(absl::IsDataLoss(read.status())) << read.status();
  EXPECT_THAT(std::string(read.status().message()),
              AllOf(HasSubstr("absurd dims"), HasSubstr("'big'")));
  WriteFileBytes(Path("a.ssa"), BuildRaw({{"deep", 0, std::vector<uint64_t>(9, 1), "abcd"}}));
  read = ReadArrayBundle(Path("a.ssa"));
  EXPECT_THAT(std::string(read.status().message()), HasSubstr("absurd dims in entry #0 'deep': 9"));
  // Plausible dims that merely exceed the file are a truncation.
  WriteFileBytes(Path("a.ssa"), BuildRaw({{"long", 0, {1000000}, "abcd"}}));
  read = ReadArrayBundle(Path("a.ssa"));
  EXPECT_THAT(std::string(read.status().message()),
              AllOf(HasSubstr("truncated"), HasSubstr("needs 4000000 data bytes")));
}

TEST_F(ArrayFileTest, DuplicateNamesAndTrailingBytesAreDataLoss) {
  WriteFileBytes(Path("d.ssa"), BuildRaw({{"x", 2, {1}, "a"}, {"x", 2, {1}, "b"}}));
  absl::StatusOr<ArrayBundle> read = ReadArrayBundle(Path("d.ssa"));
  EXPECT_THAT(std::string(read.status().message()), HasSubstr("duplicate array name"));
  std::string bytes = BuildRaw({{"x", 2, {1}, "a"}});
  bytes.insert(bytes.size() - 4, "zz");
  const uint32_t crc = Crc32(bytes.data(), bytes.size() - 4);
  std::memcpy(&bytes[bytes.size() - 4], &crc, 4);
  WriteFileBytes(Path("d.ssa"), bytes);
  read = ReadArrayBundle(Path("d.ssa"));
  EXPECT_TRUE(absl::IsDataLoss(read.status())) << read.status();
  EXPECT_THAT(std::string(read.status().message()), HasSubstr("2 unexpected bytes"));
}

TEST_F(ArrayFileTest, WriteRejectsBytesThatDisagreeWithDims) {
  ArrayBundle bundle;
  NamedArray a = NamedArray::FromFloats(nullptr, {0});
  a.dims = {3};
  bundle["bad"] = a;
  const absl::Status s = WriteArrayBundle(bundle, Path("w.ssa"));
  EXPECT_TRUE(absl::IsInvalidArgument(s)) << s;
  EXPECT_THAT(std::string(s.message()), HasSubstr("'bad'"));
  EXPECT_FALSE(std::filesystem::exists(Path("w.ssa")));
}

TEST_F(ArrayFileTest, RandomBytesNeverCrash) {
  std::mt19937 rng(1234);
  const std::string valid =
      BuildRaw({{"a", 0, {2, 2}, std::string(16, 'x')}, {"b", 2, {3}, "abc"}});
  for (int trial = 0; trial < 600; ++trial) {
    std::string bytes;
    switch (trial % 3) {
      case 0: {  // noise
        bytes.resize(rng() % 256);
        for (char& c : bytes) c = static_cast<char>(rng());
        break;
      }
      case 1: {  // a valid preamble, then noise
        bytes = valid.substr(0, 16);
        const size_t extra = rng() % 200;
        for (size_t i = 0; i < extra; ++i) bytes.push_back(static_cast<char>(rng()));
        break;
      }
      default: {  // a valid file with a few bytes changed and maybe cut
        bytes = valid;
        for (int k = 0, n = 1 + static_cast<int>(rng() % 4); k < n; ++k) {
          bytes[rng() % bytes.size()] = static_cast<char>(rng());
        }
        if (rng() % 2) bytes.resize(rng() % bytes.size());
        break;
      }
    }
    WriteFileBytes(Path("r.ssa"), bytes);
    const absl::StatusOr<ArrayBundle> read = ReadArrayBundle(Path("r.ssa"));
    if (!read.ok()) {
      EXPECT_TRUE(absl::IsDataLoss(read.status())) << "trial " << trial << ": " << read.status();
    } else {
      // Only a mutation that left the file intact can load.
      EXPECT_EQ(bytes, valid) << "trial " << trial;
    }
  }
}

TEST_F(ArrayFileTest, WriteFileAtomicallyReplacesAndLeavesNoTemporaries) {
  ASSERT_TRUE(WriteFileAtomically(Path("f.txt"), "first").ok());
  ASSERT_TRUE(WriteFileAtomically(Path("f.txt"), "second, longer").ok());
  EXPECT_EQ(ReadFileBytes(Path("f.txt")), "second, longer");
  int files = 0;
  for (const auto& entry : std::filesystem::directory_iterator(dir())) {
    ++files;
    EXPECT_EQ(entry.path().filename(), "f.txt");
  }
  EXPECT_EQ(files, 1);
  const absl::Status s = WriteFileAtomically(Path("no/such/dir/f.txt"), "x");
  EXPECT_TRUE(absl::IsNotFound(s)) << s;
  EXPECT_THAT(std::string(s.message()), HasSubstr("no/such/dir/f.txt"));
}

}  // namespace
}  // namespace symscape
