// The named-array container (.ssa). Layout, all little-endian:
//   "SSARRAY1" | u32 version (1) | u32 entry count |
//   entries: u32 name length, name bytes, u32 dtype, u32 ndims, u64 dims[ndims], raw data |
//   u32 CRC-32 (zlib) of every byte before it.
// The reader loads the whole file (its size bounds every allocation), walks the entries checking
// each length against the bytes that remain, and only then trusts the checksum.
#include "symscape/array_file.h"

#include <cstring>
#include <limits>
#include <utility>

#include <zlib.h>

#include "absl/strings/str_cat.h"
#include "absl/strings/str_join.h"
#include "internal/file_io.h"

static_assert(__BYTE_ORDER__ == __ORDER_LITTLE_ENDIAN__,
              "the .ssa and .ssm formats are little-endian and written with memcpy");

namespace symscape {
namespace {

constexpr char kArrayMagic[8] = {'S', 'S', 'A', 'R', 'R', 'A', 'Y', '1'};
constexpr uint32_t kArrayFormatVersion = 1;
constexpr size_t kPreambleBytes = sizeof(kArrayMagic) + 2 * sizeof(uint32_t);
constexpr size_t kCrcBytes = sizeof(uint32_t);
// More dimensions than this, or a payload beyond this many bytes, is not a plausible array.
constexpr uint32_t kMaxDims = 8;
constexpr uint64_t kMaxArrayBytes = uint64_t{1} << 48;

bool KnownDType(uint32_t dtype) { return dtype <= static_cast<uint32_t>(DType::kUInt8); }

size_t ElementSize(DType dtype) {
  switch (dtype) {
    case DType::kFloat32:
      return 4;
    case DType::kInt32:
      return 4;
    case DType::kUInt8:
      return 1;
  }
  return 0;
}

// Product of `dims` times `element_size`, or false on overflow / beyond kMaxArrayBytes.
bool ByteCount(const std::vector<uint64_t>& dims, size_t element_size, uint64_t* bytes) {
  uint64_t n = element_size;
  for (const uint64_t d : dims) {
    if (d != 0 && n > kMaxArrayBytes / d) return false;
    n *= d;
  }
  if (n > kMaxArrayBytes) return false;
  *bytes = n;
  return true;
}

template <typename T>
void AppendPod(std::string* out, T value) {
  out->append(reinterpret_cast<const char*>(&value), sizeof(T));
}

// Walks a byte range; every Take() is bounds-checked by the caller through remaining().
class ByteCursor {
 public:
  ByteCursor(const uint8_t* data, size_t size) : data_(data), size_(size) {}
  size_t position() const { return position_; }
  size_t remaining() const { return size_ - position_; }
  const uint8_t* Take(size_t n) {
    const uint8_t* p = data_ + position_;
    position_ += n;
    return p;
  }
  template <typename T>
  T TakePod() {
    T value;
    std::memcpy(&value, Take(sizeof(T)), sizeof(T));
    return value;
  }

 private:
  const uint8_t* data_;
  size_t size_;
  size_t position_ = 0;
};

std::string DimsString(const std::vector<uint64_t>& dims) {
  return absl::StrCat("[", absl::StrJoin(dims, ", "), "]");
}

}  // namespace

uint64_t NamedArray::NumElements() const {
  uint64_t n = 1;
  for (const uint64_t d : dims) n *= d;
  return n;
}

NamedArray NamedArray::FromFloats(const float* data, std::vector<uint64_t> dims) {
  NamedArray a;
  a.dtype = DType::kFloat32;
  a.dims = std::move(dims);
  const auto* p = reinterpret_cast<const uint8_t*>(data);
  a.bytes.assign(p, p + a.NumElements() * sizeof(float));
  return a;
}

NamedArray NamedArray::FromInts(const int32_t* data, std::vector<uint64_t> dims) {
  NamedArray a;
  a.dtype = DType::kInt32;
  a.dims = std::move(dims);
  const auto* p = reinterpret_cast<const uint8_t*>(data);
  a.bytes.assign(p, p + a.NumElements() * sizeof(int32_t));
  return a;
}

NamedArray NamedArray::FromString(const std::string& s) {
  NamedArray a;
  a.dtype = DType::kUInt8;
  a.dims = {s.size()};
  a.bytes.assign(s.begin(), s.end());
  return a;
}

std::string NamedArray::AsString() const { return std::string(bytes.begin(), bytes.end()); }

uint32_t Crc32(const void* data, size_t size, uint32_t crc) {
  // zlib takes a 32-bit length; feed it in chunks.
  const auto* p = static_cast<const Bytef*>(data);
  uLong c = crc;
  while (size > 0) {
    const size_t n = size < (size_t{1} << 30) ? size : (size_t{1} << 30);
    c = crc32(c, p, static_cast<uInt>(n));
    p += n;
    size -= n;
  }
  return static_cast<uint32_t>(c);
}

absl::Status WriteFileAtomically(const std::string& path, const std::string& contents) {
  internal::AtomicFileWriter writer;
  if (absl::Status s = writer.Open(path); !s.ok()) return s;
  if (absl::Status s = writer.Write(contents.data(), contents.size()); !s.ok()) return s;
  return writer.Commit();
}

absl::Status WriteArrayBundle(const ArrayBundle& bundle, const std::string& path) {
  if (bundle.size() > std::numeric_limits<uint32_t>::max()) {
    return absl::InvalidArgumentError(
        absl::StrCat(path, ": too many arrays (", bundle.size(), ")"));
  }
  std::string out(kArrayMagic, sizeof(kArrayMagic));
  AppendPod<uint32_t>(&out, kArrayFormatVersion);
  AppendPod<uint32_t>(&out, static_cast<uint32_t>(bundle.size()));
  for (const auto& [name, array] : bundle) {
    if (!KnownDType(static_cast<uint32_t>(array.dtype))) {
      return absl::InvalidArgumentError(absl::StrCat(
          path, ": array '", name, "' has unknown dtype ", static_cast<uint32_t>(array.dtype)));
    }
    uint64_t expected = 0;
    if (array.dims.size() > kMaxDims ||
        !ByteCount(array.dims, ElementSize(array.dtype), &expected)) {
      return absl::InvalidArgumentError(
          absl::StrCat(path, ": array '", name, "' has absurd dims ", DimsString(array.dims)));
    }
    if (expected != array.bytes.size()) {
      return absl::InvalidArgumentError(
          absl::StrCat(path, ": array '", name, "' has dims ", DimsString(array.dims), " (",
                       expected, " bytes) but holds ", array.bytes.size(), " bytes"));
    }
    if (name.size() > std::numeric_limits<uint32_t>::max()) {
      return absl::InvalidArgumentError(absl::StrCat(path, ": array name too long"));
    }
    AppendPod<uint32_t>(&out, static_cast<uint32_t>(name.size()));
    out.append(name);
    AppendPod<uint32_t>(&out, static_cast<uint32_t>(array.dtype));
    AppendPod<uint32_t>(&out, static_cast<uint32_t>(array.dims.size()));
    for (const uint64_t d : array.dims) AppendPod<uint64_t>(&out, d);
    out.append(reinterpret_cast<const char*>(array.bytes.data()), array.bytes.size());
  }
  AppendPod<uint32_t>(&out, Crc32(out.data(), out.size()));
  return WriteFileAtomically(path, out);
}

absl::StatusOr<ArrayBundle> ReadArrayBundle(const std::string& path) {
  internal::FileReader file;
  if (absl::Status s = file.Open(path); !s.ok()) return s;
  // The magic first (so that a large unrelated file is not read whole), then the whole file in
  // memory: its real size bounds every allocation below.
  std::vector<uint8_t> bytes(file.size() < sizeof(kArrayMagic) ? file.size() : sizeof(kArrayMagic));
  if (absl::Status s = file.Read(bytes.data(), bytes.size()); !s.ok()) return s;
  if (bytes.size() == sizeof(kArrayMagic) &&
      std::memcmp(bytes.data(), kArrayMagic, sizeof(kArrayMagic)) == 0) {
    bytes.resize(file.size());
    const size_t rest = bytes.size() - sizeof(kArrayMagic);
    if (absl::Status s = file.Read(bytes.data() + sizeof(kArrayMagic), rest); !s.ok()) return s;
  }

  auto data_loss = [&path](auto&&... parts) {
    return absl::DataLossError(absl::StrCat(path, ": ", parts...));
  };
  if (bytes.size() < sizeof(kArrayMagic) ||
      std::memcmp(bytes.data(), kArrayMagic, sizeof(kArrayMagic)) != 0) {
    // A prefix of the magic is a truncated array file, anything else is not one at all.
    if (bytes.size() < sizeof(kArrayMagic) &&
        (bytes.empty() || std::memcmp(bytes.data(), kArrayMagic, bytes.size()) == 0)) {
      return data_loss("truncated: ", bytes.size(), " bytes, an array file needs at least ",
                       kPreambleBytes + kCrcBytes);
    }
    return data_loss("bad magic (not a symscape array file)");
  }
  if (bytes.size() < kPreambleBytes + kCrcBytes) {
    return data_loss("truncated: ", bytes.size(), " bytes, an array file needs at least ",
                     kPreambleBytes + kCrcBytes);
  }
  ByteCursor in(bytes.data(), bytes.size());
  in.Take(sizeof(kArrayMagic));
  const uint32_t version = in.TakePod<uint32_t>();
  if (version != kArrayFormatVersion) {
    return data_loss("unsupported array file version ", version, " (this build reads ",
                     kArrayFormatVersion, ")");
  }
  const uint32_t count = in.TakePod<uint32_t>();

  // The stored checksum, if the structure below turns out to leave exactly 4 bytes for it.
  auto checksum_ok = [&bytes]() {
    const size_t body = bytes.size() - kCrcBytes;
    uint32_t stored;
    std::memcpy(&stored, bytes.data() + body, sizeof(stored));
    return Crc32(bytes.data(), body) == stored;
  };
  // A structural problem in a file whose checksum does not match is reported as the checksum
  // mismatch: the corruption is the cause, the odd field only its symptom.
  auto structural = [&](absl::Status problem) {
    if (!checksum_ok()) {
      return data_loss("checksum mismatch (first symptom: ", problem.message(), ")");
    }
    return absl::DataLossError(absl::StrCat(path, ": ", problem.message()));
  };

  ArrayBundle bundle;
  for (uint32_t i = 0; i < count; ++i) {
    const std::string where = absl::StrCat("entry #", i);
    if (in.remaining() < sizeof(uint32_t)) {
      return data_loss("truncated: ", where, " of ", count, " needs ", sizeof(uint32_t),
                       " bytes for its name length at offset ", in.position(), ", only ",
                       in.remaining(), " remain");
    }
    const uint32_t name_size = in.TakePod<uint32_t>();
    if (in.remaining() < name_size) {
      return data_loss("truncated: ", where, " needs ", name_size, " bytes for its name at offset ",
                       in.position(), ", only ", in.remaining(), " remain");
    }
    const uint8_t* name_bytes = in.Take(name_size);
    std::string name(reinterpret_cast<const char*>(name_bytes), name_size);
    const std::string label = absl::StrCat(where, " '", name, "'");
    if (in.remaining() < 2 * sizeof(uint32_t)) {
      return data_loss("truncated: ", label, " needs 8 bytes for dtype and ndims at offset ",
                       in.position(), ", only ", in.remaining(), " remain");
    }
    const uint32_t dtype = in.TakePod<uint32_t>();
    const uint32_t ndims = in.TakePod<uint32_t>();
    if (!KnownDType(dtype)) {
      return structural(absl::DataLossError(absl::StrCat("unknown dtype ", dtype, " in ", label)));
    }
    if (ndims > kMaxDims) {
      return structural(absl::DataLossError(absl::StrCat("absurd dims in ", label, ": ", ndims,
                                                         " dimensions (at most ", kMaxDims, ")")));
    }
    if (in.remaining() < ndims * sizeof(uint64_t)) {
      return data_loss("truncated: ", label, " needs ", ndims * sizeof(uint64_t),
                       " bytes for its dims at offset ", in.position(), ", only ", in.remaining(),
                       " remain");
    }
    NamedArray array;
    array.dtype = static_cast<DType>(dtype);
    array.dims.resize(ndims);
    for (uint64_t& d : array.dims) d = in.TakePod<uint64_t>();
    uint64_t data_bytes = 0;
    if (!ByteCount(array.dims, ElementSize(array.dtype), &data_bytes)) {
      return structural(absl::DataLossError(
          absl::StrCat("absurd dims in ", label, ": ", DimsString(array.dims))));
    }
    if (in.remaining() < data_bytes) {
      return data_loss("truncated: ", label, " with dims ", DimsString(array.dims), " needs ",
                       data_bytes, " data bytes at offset ", in.position(), ", only ",
                       in.remaining(), " remain");
    }
    const uint8_t* p = in.Take(static_cast<size_t>(data_bytes));
    array.bytes.assign(p, p + data_bytes);
    if (!bundle.emplace(std::move(name), std::move(array)).second) {
      return structural(absl::DataLossError(absl::StrCat("duplicate array name in ", label)));
    }
  }
  if (in.remaining() < kCrcBytes) {
    return data_loss("truncated: the checksum needs ", kCrcBytes, " bytes at offset ",
                     in.position(), ", only ", in.remaining(), " remain");
  }
  if (in.remaining() > kCrcBytes) {
    return structural(absl::DataLossError(absl::StrCat(
        in.remaining() - kCrcBytes, " unexpected bytes after the last of ", count, " entries")));
  }
  if (!checksum_ok()) return data_loss("checksum mismatch");
  return bundle;
}

}  // namespace symscape
