// A small container of named arrays (.ssa): magic "SSARRAY1", u32 version, u32 count, entries
// {u32 name length, name, u32 dtype (0 f32, 1 i32, 2 u8), u32 ndims, u64 dims[ndims], data}, then
// a CRC-32 of everything before it. Little-endian. Written atomically.
#ifndef SYMSCAPE_ARRAY_FILE_H_
#define SYMSCAPE_ARRAY_FILE_H_

#include <cstdint>
#include <map>
#include <string>
#include <vector>

#include "absl/status/status.h"
#include "absl/status/statusor.h"

namespace symscape {

enum class DType : uint32_t { kFloat32 = 0, kInt32 = 1, kUInt8 = 2 };

struct NamedArray {
  DType dtype = DType::kFloat32;
  std::vector<uint64_t> dims;
  std::vector<uint8_t> bytes;  // raw little-endian payload

  uint64_t NumElements() const;
  const float* f32() const { return reinterpret_cast<const float*>(bytes.data()); }
  const int32_t* i32() const { return reinterpret_cast<const int32_t*>(bytes.data()); }
  static NamedArray FromFloats(const float* data, std::vector<uint64_t> dims);
  static NamedArray FromInts(const int32_t* data, std::vector<uint64_t> dims);
  static NamedArray FromString(const std::string& s);
  std::string AsString() const;
};

using ArrayBundle = std::map<std::string, NamedArray>;

absl::Status WriteArrayBundle(const ArrayBundle& bundle, const std::string& path);
// DataLoss naming the file for bad magic, truncation, checksum mismatch; NotFound if missing.
absl::StatusOr<ArrayBundle> ReadArrayBundle(const std::string& path);

// Writes `contents` to `path` through a temporary file and rename (never leaves a partial file).
absl::Status WriteFileAtomically(const std::string& path, const std::string& contents);
// CRC-32 (zlib polynomial).
uint32_t Crc32(const void* data, size_t size, uint32_t crc = 0);

}  // namespace symscape

#endif  // SYMSCAPE_ARRAY_FILE_H_
