// The model file (.ssm). Little-endian throughout.
//
// Header (100 bytes):
//   char[8] "SYMSCAPE" | u32 format version | u32 variant |
//   i64 vertices, faces, parts, shape components (rows of shape_basis), asym components (rows of
//       asym_basis), skin influences (all vertices), joint-regressor entries, vertex-basis rows,
//       vertex-pose-basis rows |
//   u64 payload bytes | u32 CRC-32 of the payload (zlib's polynomial, via zlib's crc32).
// Payload: every field of ModelData, in the order of VisitPayload() below. A matrix is u64 rows,
// u64 cols, then its elements in the storage order of its C++ type (template vertices and joints
// column-major float64, everything else row-major; float32 where ModelData holds float), so a
// round trip is bit-exact. A std::vector is u64 size + elements; a string u64 size + bytes.
// Version 2 adds, after the training info, the pose library: u64 poses, u64 numbers per pose
// (3 x parts, or 0 when empty), then float64 row-major. Version 1 files end before it.
// Version 3 widens the face joints from 2 to kJointsPerFace (4) columns and the pose coefficients
// from 171 to kQCoeffsPerFace (333); versions 1 and 2 are read at their old widths and widened
// with empty slots (joint -1, coefficients 0), which is the same model.
// Version 4 stores only the joint slots the model uses: s = 1 + the last slot any face fills
// (0 to kJointsPerFace), face joints faces x s and pose coefficients faces x 9 (1 + 9 s) (Q⁰,
// then slot by slot, as in memory); reading widens them with empty slots as for versions 1-2.
// Three slots save 81 floats per face (8.7 MB on the default template) against version 3.
// Version 5 adds, after the pose library, the fitted pose library in the same layout (0 rows, or
// as many as the pose library). Version 2-4 files end before it and load with it empty.
// Skinning weights are CSR (i32 count per vertex, i32 parts, f64 weights); the joint regressor
// is three parallel arrays (i32 part, i32 vertex, f32 weight).
//
// Checksum speed: zlib 1.2.13's crc32 hashes about 6 GB/s on the development machine (300 MB in
// ~0.05 s), so the zlib polynomial is kept rather than switching to CRC-32C.
//
// Reading never trusts a length before checking it against the payload bytes that remain (so a
// corrupt file cannot make us allocate more than its own size), streams each array straight into
// its destination buffer, and folds the checksum in chunk by chunk while the bytes are in cache.
// Arrays of 32 MiB and more (the shape bases) are read and hashed by two threads, one per half.
#include "symscape/model_io.h"

#include <array>
#include <cstdint>
#include <cstring>
#include <limits>
#include <string>
#include <thread>
#include <type_traits>
#include <utility>
#include <vector>

#include <zlib.h>

#include "absl/strings/str_cat.h"
#include "absl/strings/str_format.h"
#include "internal/file_io.h"
#include "symscape/array_file.h"

static_assert(__BYTE_ORDER__ == __ORDER_LITTLE_ENDIAN__,
              "the .ssm format is little-endian and written with memcpy");
static_assert(sizeof(int) == 4 && sizeof(float) == 4 && sizeof(double) == 8,
              "the .ssm format stores int as int32, float as float32, double as float64");

namespace symscape {
namespace {

struct Header {
  uint32_t version = kModelFormatVersion;
  uint32_t variant = 0;
  int64_t num_vertices = 0;
  int64_t num_faces = 0;
  int64_t num_parts = 0;
  int64_t num_shape_components = 0;
  int64_t num_asym_components = 0;
  int64_t num_skin_influences = 0;
  int64_t num_regressor_entries = 0;
  int64_t num_vertex_components = 0;
  int64_t num_vertex_pose_rows = 0;
  uint64_t payload_bytes = 0;
  uint32_t payload_crc32 = 0;
};

constexpr size_t kHeaderBytes = sizeof(kModelMagic) + 2 * 4 + 9 * 8 + 8 + 4;
static_assert(kHeaderBytes == 100);

// Chunk size for streaming reads: big enough to amortise the syscall, small enough that the
// checksum pass finds the bytes still in cache.
constexpr size_t kReadChunk = size_t{4} << 20;
// Arrays from this size on are read by two threads (see PayloadReader::SplitRead).
constexpr size_t kSplitReadBytes = size_t{32} << 20;
// No matrix dimension is this large, even an empty one's.
constexpr uint64_t kMaxDim = uint64_t{1} << 40;

template <typename T>
void PutPod(std::string* out, T value) {
  out->append(reinterpret_cast<const char*>(&value), sizeof(T));
}

template <typename T>
T GetPod(const uint8_t** p) {
  T value;
  std::memcpy(&value, *p, sizeof(T));
  *p += sizeof(T);
  return value;
}

std::string EncodeHeader(const Header& h) {
  std::string out(kModelMagic, sizeof(kModelMagic));
  PutPod(&out, h.version);
  PutPod(&out, h.variant);
  for (const int64_t count : {h.num_vertices, h.num_faces, h.num_parts, h.num_shape_components,
                              h.num_asym_components, h.num_skin_influences, h.num_regressor_entries,
                              h.num_vertex_components, h.num_vertex_pose_rows}) {
    PutPod(&out, count);
  }
  PutPod(&out, h.payload_bytes);
  PutPod(&out, h.payload_crc32);
  return out;
}

absl::Status DataLoss(const std::string& path, const std::string& message) {
  return absl::DataLossError(absl::StrCat(path, ": ", message));
}

// Reads and checks the header: magic, version, variant, counts >= 0, and that the file holds
// exactly the header plus the payload it announces.
absl::StatusOr<Header> ReadHeader(internal::FileReader* file) {
  const std::string& path = file->path();
  const uint64_t file_size = file->size();
  std::array<uint8_t, kHeaderBytes> bytes{};
  const size_t available = file_size < kHeaderBytes ? static_cast<size_t>(file_size) : kHeaderBytes;
  if (absl::Status s = file->Read(bytes.data(), available); !s.ok()) return s;
  const size_t magic_bytes = available < sizeof(kModelMagic) ? available : sizeof(kModelMagic);
  if (std::memcmp(bytes.data(), kModelMagic, magic_bytes) != 0) {
    return DataLoss(path, "wrong magic (not a symscape model file)");
  }
  if (available < kHeaderBytes) {
    return DataLoss(path, absl::StrCat("truncated: the header needs ", kHeaderBytes,
                                       " bytes, file has ", file_size));
  }
  Header h;
  const uint8_t* p = bytes.data() + sizeof(kModelMagic);
  h.version = GetPod<uint32_t>(&p);
  if (h.version < kOldestModelFormatVersion || h.version > kModelFormatVersion) {
    return DataLoss(path,
                    absl::StrCat("unsupported format version ", h.version, " (this build reads ",
                                 kOldestModelFormatVersion, " to ", kModelFormatVersion, ")"));
  }
  h.variant = GetPod<uint32_t>(&p);
  if (h.variant > static_cast<uint32_t>(Variant::kVertex)) {
    return DataLoss(path, absl::StrCat("unknown variant ", h.variant));
  }
  const std::pair<int64_t*, const char*> counts[] = {
      {&h.num_vertices, "vertices"},
      {&h.num_faces, "faces"},
      {&h.num_parts, "parts"},
      {&h.num_shape_components, "shape components"},
      {&h.num_asym_components, "asym components"},
      {&h.num_skin_influences, "skin influences"},
      {&h.num_regressor_entries, "regressor entries"},
      {&h.num_vertex_components, "vertex-basis rows"},
      {&h.num_vertex_pose_rows, "vertex-pose-basis rows"}};
  for (const auto& [count, name] : counts) {
    *count = GetPod<int64_t>(&p);
    if (*count < 0) {
      return DataLoss(path, absl::StrCat("inconsistent counts: header says ", *count, " ", name));
    }
  }
  h.payload_bytes = GetPod<uint64_t>(&p);
  h.payload_crc32 = GetPod<uint32_t>(&p);
  const uint64_t file_payload = file_size - kHeaderBytes;
  if (file_payload < h.payload_bytes) {
    return DataLoss(path, absl::StrCat("truncated: header says ", h.payload_bytes,
                                       " payload bytes, file has ", file_payload));
  }
  if (file_payload > h.payload_bytes) {
    return DataLoss(path, absl::StrCat("trailing data: header says ", h.payload_bytes,
                                       " payload bytes, file has ", file_payload));
  }
  return h;
}

// ----------------------------------------------------------------------------------------------
// Writer and reader with the same method set, driven by VisitPayload().

class PayloadWriter {
 public:
  explicit PayloadWriter(internal::AtomicFileWriter* file) : file_(file) {}

  template <typename M>
  void Matrix(const M* m, const char* /*what*/) {
    Pod<uint64_t>(static_cast<uint64_t>(m->rows()));
    Pod<uint64_t>(static_cast<uint64_t>(m->cols()));
    Bytes(m->data(), static_cast<size_t>(m->size()) * sizeof(typename M::Scalar));
  }
  template <typename T>
  void Vector(const std::vector<T>* v, const char* /*what*/) {
    Pod<uint64_t>(v->size());
    Bytes(v->data(), v->size() * sizeof(T));
  }
  void String(const std::string* s, const char* /*what*/) {
    Pod<uint64_t>(s->size());
    Bytes(s->data(), s->size());
  }
  void Strings(const std::vector<std::string>* v, const char* what, int64_t /*expected*/) {
    Pod<uint64_t>(v->size());
    for (const std::string& s : *v) String(&s, what);
  }
  void SkinWeights(const std::vector<std::vector<SkinInfluence>>* lists, int64_t /*vertices*/) {
    std::vector<int> counts, parts;
    std::vector<double> weights;
    counts.reserve(lists->size());
    for (const auto& list : *lists) {
      counts.push_back(static_cast<int>(list.size()));
      for (const SkinInfluence& influence : list) {
        parts.push_back(influence.part);
        weights.push_back(influence.weight);
      }
    }
    Vector(&counts, "skin counts");
    Vector(&parts, "skin parts");
    Vector(&weights, "skin weights");
  }
  void Regressor(const std::vector<ModelData::RegressorEntry>* entries) {
    std::vector<int> parts, vertices;
    std::vector<float> weights;
    for (const auto& e : *entries) {
      parts.push_back(e.part);
      vertices.push_back(e.vertex);
      weights.push_back(e.weight);
    }
    Vector(&parts, "regressor parts");
    Vector(&vertices, "regressor vertices");
    Vector(&weights, "regressor weights");
  }

  // Writes out what is buffered; returns the first error of any call.
  absl::Status Finish() {
    Flush();
    return status_;
  }
  uint64_t bytes() const { return bytes_; }
  uint32_t crc() const { return crc_; }

 private:
  template <typename T>
  void Pod(T value) {
    Bytes(&value, sizeof(T));
  }
  // Small pieces are gathered into one buffer; big arrays go straight to the file.
  void Bytes(const void* data, size_t size) {
    if (size == 0 || !status_.ok()) return;
    crc_ = Crc32(data, size, crc_);
    bytes_ += size;
    if (size < kBufferBytes) {
      buffer_.append(static_cast<const char*>(data), size);
      if (buffer_.size() >= kBufferBytes) Flush();
      return;
    }
    Flush();
    if (status_.ok()) status_ = file_->Write(data, size);
  }
  void Flush() {
    if (buffer_.empty() || !status_.ok()) return;
    status_ = file_->Write(buffer_.data(), buffer_.size());
    buffer_.clear();
  }

  static constexpr size_t kBufferBytes = size_t{1} << 16;
  internal::AtomicFileWriter* file_;
  std::string buffer_;
  absl::Status status_;
  uint64_t bytes_ = 0;
  uint32_t crc_ = 0;
};

class PayloadReader {
 public:
  PayloadReader(internal::FileReader* file, uint64_t payload_bytes)
      : file_(file), remaining_(payload_bytes) {}

  template <typename M>
  void Matrix(M* m, const char* what) {
    uint64_t rows = 0, cols = 0;
    if (!Pod(&rows, what) || !Pod(&cols, what)) return;
    constexpr int kFixedRows = M::RowsAtCompileTime, kFixedCols = M::ColsAtCompileTime;
    if ((kFixedRows != Eigen::Dynamic && rows != static_cast<uint64_t>(kFixedRows)) ||
        (kFixedCols != Eigen::Dynamic && cols != static_cast<uint64_t>(kFixedCols))) {
      Fail(absl::StrCat("malformed payload: ", what, " is ", rows, " x ", cols, ", expected ",
                        FixedDim(kFixedRows), " x ", FixedDim(kFixedCols)));
      return;
    }
    if (rows > kMaxDim || cols > kMaxDim) {
      Fail(absl::StrCat("malformed payload: ", what, " has absurd dims ", rows, " x ", cols));
      return;
    }
    using Scalar = typename M::Scalar;
    if (!Fits(rows, cols, sizeof(Scalar), what)) return;
    m->resize(static_cast<Eigen::Index>(rows), static_cast<Eigen::Index>(cols));
    const size_t bytes = static_cast<size_t>(rows * cols) * sizeof(Scalar);
    internal::AdviseHugePages(m->data(), bytes);
    Bytes(m->data(), bytes, what);
  }
  template <typename T>
  void Vector(std::vector<T>* v, const char* what) {
    uint64_t size = 0;
    if (!Pod(&size, what) || !Fits(size, 1, sizeof(T), what)) return;
    v->resize(static_cast<size_t>(size));  // small arrays: no huge-page hint (resize zero-fills)
    Bytes(v->data(), v->size() * sizeof(T), what);
  }
  void String(std::string* s, const char* what) {
    uint64_t size = 0;
    if (!Pod(&size, what) || !Fits(size, 1, 1, what)) return;
    s->resize(static_cast<size_t>(size));
    Bytes(s->data(), s->size(), what);
  }
  // `expected`: the count implied by arrays already read, checked before any string is built.
  void Strings(std::vector<std::string>* v, const char* what, int64_t expected) {
    uint64_t count = 0;
    if (!Pod(&count, what)) return;
    if (count != static_cast<uint64_t>(expected)) {
      Fail(absl::StrCat("inconsistent counts: ", count, " ", what, ", expected ", expected));
      return;
    }
    v->clear();
    for (uint64_t i = 0; i < count && ok(); ++i) {
      v->emplace_back();
      String(&v->back(), what);
    }
  }
  void SkinWeights(std::vector<std::vector<SkinInfluence>>* lists, int64_t num_vertices) {
    std::vector<int> counts, parts;
    std::vector<double> weights;
    Vector(&counts, "skin counts");
    Vector(&parts, "skin parts");
    Vector(&weights, "skin weights");
    if (!ok()) return;
    // Checked before building the lists: |V| vectors cost more memory than their counts did.
    if (static_cast<int64_t>(counts.size()) != num_vertices) {
      Fail(absl::StrCat("inconsistent counts: skin weights have ", counts.size(),
                        " vertex lists, the template has ", num_vertices, " vertices"));
      return;
    }
    if (parts.size() != weights.size()) {
      Fail(absl::StrCat("malformed payload: ", parts.size(), " skin parts but ", weights.size(),
                        " skin weights"));
      return;
    }
    uint64_t total = 0;
    for (const int c : counts) {
      if (c < 0) {
        Fail(absl::StrCat("malformed payload: negative skin influence count ", c));
        return;
      }
      total += static_cast<uint64_t>(c);
    }
    if (total != parts.size()) {
      Fail(absl::StrCat("inconsistent counts: skin counts sum to ", total, ", payload has ",
                        parts.size(), " influences"));
      return;
    }
    lists->assign(counts.size(), {});
    size_t k = 0;
    for (size_t v = 0; v < counts.size(); ++v) {
      auto& list = (*lists)[v];
      list.resize(static_cast<size_t>(counts[v]));
      for (SkinInfluence& influence : list) {
        influence.part = parts[k];
        influence.weight = weights[k];
        ++k;
      }
    }
  }
  void Regressor(std::vector<ModelData::RegressorEntry>* entries) {
    std::vector<int> parts, vertices;
    std::vector<float> weights;
    Vector(&parts, "regressor parts");
    Vector(&vertices, "regressor vertices");
    Vector(&weights, "regressor weights");
    if (!ok()) return;
    if (parts.size() != vertices.size() || parts.size() != weights.size()) {
      Fail(absl::StrCat("malformed payload: regressor arrays of sizes ", parts.size(), ", ",
                        vertices.size(), ", ", weights.size()));
      return;
    }
    entries->resize(parts.size());
    for (size_t i = 0; i < parts.size(); ++i) {
      (*entries)[i] = {parts[i], vertices[i], weights[i]};
    }
  }

  // Hashes whatever the parse left unread, then reports, in order of precedence: an OS error,
  // a checksum mismatch (which explains any odd field), the first structural problem, unused
  // payload bytes.
  absl::Status Finish(uint32_t expected_crc) {
    if (!io_error_.ok()) return io_error_;
    const uint64_t unused = remaining_;
    std::vector<uint8_t> scratch(remaining_ < kReadChunk ? static_cast<size_t>(remaining_)
                                                         : kReadChunk);
    while (remaining_ > 0) {
      const size_t n =
          remaining_ < scratch.size() ? static_cast<size_t>(remaining_) : scratch.size();
      if (absl::Status s = file_->Read(scratch.data(), n); !s.ok()) return s;
      crc_ = Crc32(scratch.data(), n, crc_);
      remaining_ -= n;
    }
    const std::string& path = file_->path();
    if (crc_ != expected_crc) {
      std::string message = absl::StrFormat(
          "checksum mismatch: header says %08x, payload hashes to %08x", expected_crc, crc_);
      if (!problem_.empty()) absl::StrAppend(&message, " (first symptom: ", problem_, ")");
      return DataLoss(path, message);
    }
    if (!problem_.empty()) return DataLoss(path, problem_);
    if (unused > 0) {
      return DataLoss(
          path, absl::StrCat("malformed payload: ", unused, " bytes left after the last field"));
    }
    return absl::OkStatus();
  }

  // A field whose dimensions disagree with another's (the first problem is the one reported).
  void Malformed(const std::string& message) { Fail(absl::StrCat("malformed payload: ", message)); }

 private:
  bool ok() const { return io_error_.ok() && problem_.empty(); }
  void Fail(std::string message) {
    if (problem_.empty()) problem_ = std::move(message);
  }
  static std::string FixedDim(int d) { return d == Eigen::Dynamic ? "any" : absl::StrCat(d); }

  // Whether rows x cols elements of `element_size` bytes fit in the remaining payload.
  bool Fits(uint64_t rows, uint64_t cols, size_t element_size, const char* what) {
    const uint64_t capacity = remaining_ / element_size;
    if ((cols != 0 && rows > capacity / cols) || (rows != 0 && cols > capacity / rows)) {
      Fail(absl::StrCat("malformed payload: ", what, " declares ", rows, " x ", cols,
                        " elements of ", element_size, " bytes, but only ", remaining_,
                        " payload bytes remain"));
      return false;
    }
    return true;
  }
  template <typename T>
  bool Pod(T* value, const char* what) {
    return Bytes(value, sizeof(T), what);
  }
  bool Bytes(void* data, size_t size, const char* what) {
    if (!ok()) return false;
    if (size > remaining_) {
      Fail(absl::StrCat("malformed payload: ", what, " needs ", size, " bytes, only ", remaining_,
                        " payload bytes remain"));
      return false;
    }
    auto* p = static_cast<uint8_t*>(data);
    if (size >= kSplitReadBytes) return SplitRead(p, size);
    while (size > 0) {
      const size_t n = size < kReadChunk ? size : kReadChunk;
      if (absl::Status s = file_->Read(p, n); !s.ok()) {
        io_error_ = s;
        return false;
      }
      crc_ = Crc32(p, n, crc_);
      p += n;
      size -= n;
      remaining_ -= n;
    }
    return true;
  }

  // A big array is read as two halves on two threads. Reading into fresh memory is bound by the
  // kernel's first-touch work (zeroing pages, then copying from the page cache), which runs on the
  // reading thread: two readers halve the wall time when a second core is free. Each half is
  // hashed chunk by chunk as it arrives; crc32_combine joins the halves' checksums in order.
  bool SplitRead(uint8_t* p, size_t size) {
    const uint64_t offset = file_->position();
    const size_t first = (size / 2 + kReadChunk - 1) / kReadChunk * kReadChunk;
    const size_t second = size - first;
    uint32_t crc_first = 0, crc_second = 0;
    absl::Status status_second;
    std::thread reader(
        [&] { status_second = ReadHashed(offset + first, p + first, second, &crc_second); });
    const absl::Status status_first = ReadHashed(offset, p, first, &crc_first);
    reader.join();
    if (!status_first.ok() || !status_second.ok()) {
      io_error_ = status_first.ok() ? status_second : status_first;
      return false;
    }
    file_->Skip(size);
    remaining_ -= size;
    crc_ = static_cast<uint32_t>(crc32_combine(crc_, crc_first, static_cast<z_off_t>(first)));
    crc_ = static_cast<uint32_t>(crc32_combine(crc_, crc_second, static_cast<z_off_t>(second)));
    return true;
  }
  absl::Status ReadHashed(uint64_t offset, uint8_t* p, size_t size, uint32_t* crc) const {
    while (size > 0) {
      const size_t n = size < kReadChunk ? size : kReadChunk;
      if (absl::Status s = file_->ReadAt(offset, p, n); !s.ok()) return s;
      *crc = Crc32(p, n, *crc);
      p += n;
      offset += n;
      size -= n;
    }
    return absl::OkStatus();
  }

  internal::FileReader* file_;
  uint64_t remaining_;
  uint32_t crc_ = 0;
  absl::Status io_error_;
  std::string problem_;
};

// Face joints and pose coefficients of a version 1 or 2 file: two joint slots (2 and 171
// columns), widened to kJointsPerFace slots with the new slots empty (no joint, zero
// coefficients), so the model is unchanged: Q_f(θ) reads no feature from an empty slot.
constexpr int kLegacyJointsPerFace = 2;
constexpr int kLegacyQCoeffsPerFace = 9 * (1 + kLegacyJointsPerFace * kFeaturesPerJoint);
static_assert(kJointsPerFace >= kLegacyJointsPerFace);

template <typename Io>
void ReadLegacyPoseModel(Io* io, ModelData* d) {
  Eigen::Matrix<int, Eigen::Dynamic, kLegacyJointsPerFace, Eigen::RowMajor> joints;
  Eigen::Matrix<float, Eigen::Dynamic, kLegacyQCoeffsPerFace, Eigen::RowMajor> coeffs;
  io->Matrix(&joints, "face joints");
  io->Matrix(&coeffs, "pose coefficients");
  d->face_joints.setConstant(joints.rows(), kJointsPerFace, -1);
  d->face_joints.leftCols(kLegacyJointsPerFace) = joints;
  // Q⁰ and the blocks of slots 0 and 1 keep their offsets; the new slots' blocks follow them.
  d->pose_coeffs.setZero(coeffs.rows(), kQCoeffsPerFace);
  d->pose_coeffs.leftCols(kLegacyQCoeffsPerFace) = coeffs;
}

// The payload, field by field. `Data` is `const ModelData` for writing and `ModelData` for
// reading; both sides call this one function, so their orders cannot drift apart.
// Version 4: the slots up to the last one any face fills (empty slots read no feature, so the
// model is unchanged when the trailing ones are dropped).
int StoredJointSlots(const ModelData& d) {
  int slots = 0;
  for (Eigen::Index f = 0; f < d.face_joints.rows(); ++f)
    for (int j = slots; j < kJointsPerFace; ++j)
      if (d.face_joints(f, j) >= 0) slots = j + 1;
  return slots;
}

using StoredFaceJoints = Eigen::Matrix<int, Eigen::Dynamic, Eigen::Dynamic, Eigen::RowMajor>;
using StoredPoseCoeffs = Eigen::Matrix<float, Eigen::Dynamic, Eigen::Dynamic, Eigen::RowMajor>;

template <typename Io>
void WriteStoredPoseModel(Io* io, const ModelData& d) {
  const int slots = StoredJointSlots(d);
  const StoredFaceJoints joints = d.face_joints.leftCols(slots);
  const StoredPoseCoeffs coeffs = d.pose_coeffs.leftCols(9 * (1 + slots * kFeaturesPerJoint));
  io->Matrix(&joints, "face joints");
  io->Matrix(&coeffs, "pose coefficients");
}

template <typename Io>
void ReadStoredPoseModel(Io* io, ModelData* d) {
  StoredFaceJoints joints;
  StoredPoseCoeffs coeffs;
  io->Matrix(&joints, "face joints");
  io->Matrix(&coeffs, "pose coefficients");
  const Eigen::Index slots = joints.cols();
  if (slots > kJointsPerFace) {
    io->Malformed(absl::StrCat("face joints has ", slots, " slots, at most ", kJointsPerFace));
    return;
  }
  if (coeffs.rows() != joints.rows() || coeffs.cols() != 9 * (1 + slots * kFeaturesPerJoint)) {
    io->Malformed(absl::StrCat(
        "pose coefficients is ", coeffs.rows(), " x ", coeffs.cols(), ", expected ", joints.rows(),
        " x ", 9 * (1 + slots * kFeaturesPerJoint), " for ", slots, " joint slots"));
    return;
  }
  d->face_joints.setConstant(joints.rows(), kJointsPerFace, -1);
  d->face_joints.leftCols(slots) = joints;
  d->pose_coeffs.setZero(coeffs.rows(), kQCoeffsPerFace);
  d->pose_coeffs.leftCols(coeffs.cols()) = coeffs;
}

template <typename Io, typename Data>
void VisitPayload(Io* io, Data* d, uint32_t version) {
  auto& body = d->body;
  io->Matrix(&body.vertices, "template vertices");
  io->Matrix(&body.faces, "template faces");
  io->Matrix(&body.joints, "joints");
  io->Vector(&body.vertex_mirror, "vertex mirror");
  io->Vector(&body.face_mirror, "face mirror");
  io->Strings(&body.parts.names, "part names", static_cast<int64_t>(body.joints.rows()));
  io->Vector(&body.parts.parent, "part parents");
  io->Vector(&body.parts.mirror, "part mirror");
  io->Vector(&body.face_part, "face parts");
  io->SkinWeights(&body.skin_weights, static_cast<int64_t>(body.vertices.rows()));
  io->Matrix(&d->blend_parts, "blend parts");
  io->Matrix(&d->blend_weights, "blend weights");
  if constexpr (!std::is_const_v<Data>) {
    if (version < 3) {
      ReadLegacyPoseModel(io, d);
    } else if (version == 3) {
      io->Matrix(&d->face_joints, "face joints");
      io->Matrix(&d->pose_coeffs, "pose coefficients");
    } else {
      ReadStoredPoseModel(io, d);
    }
  } else {
    WriteStoredPoseModel(io, *d);  // the writer writes the current version only
  }
  io->Matrix(&d->shape_mean, "shape mean");
  io->Matrix(&d->shape_basis, "shape basis");
  io->Matrix(&d->shape_variances, "shape variances");
  io->Matrix(&d->asym_basis, "asym basis");
  io->Matrix(&d->asym_variances, "asym variances");
  io->Matrix(&d->vertex_mean_offset, "vertex mean offset");
  io->Matrix(&d->vertex_basis, "vertex basis");
  io->Matrix(&d->vertex_pose_basis, "vertex pose basis");
  io->Regressor(&d->joint_regressor);
  io->String(&d->manifest_digest, "manifest digest");
  io->String(&d->training_info, "training info");
  if (version >= 2) io->Matrix(&d->pose_library, "pose library");
  if (version >= 5) io->Matrix(&d->pose_library_fitted, "fitted pose library");
}

int64_t NumSkinInfluences(const BodyTemplate& body) {
  int64_t n = 0;
  for (const auto& list : body.skin_weights) n += static_cast<int64_t>(list.size());
  return n;
}

Header HeaderFor(const ModelData& d) {
  Header h;
  h.variant = static_cast<uint32_t>(d.variant);
  h.num_vertices = d.body.vertices.rows();
  h.num_faces = d.body.faces.rows();
  h.num_parts = static_cast<int64_t>(d.body.parts.names.size());
  h.num_shape_components = d.shape_basis.rows();
  h.num_asym_components = d.asym_basis.rows();
  h.num_skin_influences = NumSkinInfluences(d.body);
  h.num_regressor_entries = static_cast<int64_t>(d.joint_regressor.size());
  h.num_vertex_components = d.vertex_basis.rows();
  h.num_vertex_pose_rows = d.vertex_pose_basis.rows();
  return h;
}

// The first disagreement between the header counts and the arrays (or among the arrays), or ""
// when they agree. Per-face and per-vertex model arrays may be empty (a variant without them);
// whether a variant needs them is BodyModel::Create's question.
std::string CountMismatch(const Header& h, const ModelData& d) {
  std::string first;
  auto expect = [&first](const char* what, int64_t actual, const char* field, int64_t expected) {
    if (first.empty() && actual != expected) {
      first = absl::StrCat(what, ": ", actual, ", but the header says ", expected, " ", field);
    }
  };
  auto expect_rows = [&first](const char* what, int64_t rows, const char* field, int64_t n) {
    if (first.empty() && rows != 0 && rows != n) {
      first = absl::StrCat(what, " has ", rows, " rows, expected 0 or ", n, " (", field, ")");
    }
  };
  auto expect_cols = [&first](const char* what, int64_t rows, int64_t cols, const char* rule,
                              int64_t n) {
    if (first.empty() && rows > 0 && cols != n) {
      first = absl::StrCat(what, " has ", cols, " columns, expected ", n, " (", rule, ")");
    }
  };
  const BodyTemplate& b = d.body;
  const int64_t nv = h.num_vertices, nf = h.num_faces, np = h.num_parts;
  expect("template vertices", b.vertices.rows(), "vertices", nv);
  expect("template faces", b.faces.rows(), "faces", nf);
  expect("part names", static_cast<int64_t>(b.parts.names.size()), "parts", np);
  expect("vertex mirror", static_cast<int64_t>(b.vertex_mirror.size()), "vertices", nv);
  expect("face mirror", static_cast<int64_t>(b.face_mirror.size()), "faces", nf);
  expect("part parents", static_cast<int64_t>(b.parts.parent.size()), "parts", np);
  expect("part mirror", static_cast<int64_t>(b.parts.mirror.size()), "parts", np);
  expect("face parts", static_cast<int64_t>(b.face_part.size()), "faces", nf);
  expect("joints", b.joints.rows(), "parts", np);
  expect("skin weight lists", static_cast<int64_t>(b.skin_weights.size()), "vertices", nv);
  expect("skin influences", NumSkinInfluences(b), "skin influences", h.num_skin_influences);
  expect_rows("blend parts", d.blend_parts.rows(), "faces", nf);
  if (first.empty() && d.blend_weights.rows() != d.blend_parts.rows()) {
    first = absl::StrCat("blend weights has ", d.blend_weights.rows(), " rows, blend parts ",
                         d.blend_parts.rows());
  }
  expect_rows("face joints", d.face_joints.rows(), "faces", nf);
  expect_rows("pose coefficients", d.pose_coeffs.rows(), "faces", nf);
  expect_rows("shape mean", d.shape_mean.rows(), "faces", nf);
  expect("shape basis", d.shape_basis.rows(), "shape components", h.num_shape_components);
  expect_cols("shape basis", d.shape_basis.rows(), d.shape_basis.cols(), "9 x faces", 9 * nf);
  expect("asym basis", d.asym_basis.rows(), "asym components", h.num_asym_components);
  expect_cols("asym basis", d.asym_basis.rows(), d.asym_basis.cols(), "9 x faces", 9 * nf);
  expect_rows("vertex mean offset", d.vertex_mean_offset.rows(), "vertices", nv);
  expect("vertex basis", d.vertex_basis.rows(), "vertex-basis rows", h.num_vertex_components);
  expect_cols("vertex basis", d.vertex_basis.rows(), d.vertex_basis.cols(), "3 x vertices", 3 * nv);
  expect("vertex pose basis", d.vertex_pose_basis.rows(), "vertex-pose-basis rows",
         h.num_vertex_pose_rows);
  expect_cols("vertex pose basis", d.vertex_pose_basis.rows(), d.vertex_pose_basis.cols(),
              "3 x vertices", 3 * nv);
  expect("joint regressor", static_cast<int64_t>(d.joint_regressor.size()), "regressor entries",
         h.num_regressor_entries);
  expect_cols("pose library", d.pose_library.rows(), d.pose_library.cols(), "3 x parts", 3 * np);
  if (first.empty() && !d.pose_library.allFinite()) {
    first = "pose library has a non-finite rotation";
  }
  if (d.pose_library_fitted.rows() > 0 || d.pose_library_fitted.cols() > 0) {
    expect_cols("fitted pose library", d.pose_library_fitted.rows(), d.pose_library_fitted.cols(),
                "3 x parts", 3 * np);
    if (first.empty() && d.pose_library_fitted.rows() != d.pose_library.rows()) {
      first = absl::StrCat("fitted pose library has ", d.pose_library_fitted.rows(),
                           " rows, the pose library ", d.pose_library.rows());
    }
    if (first.empty() && !d.pose_library_fitted.allFinite()) {
      first = "fitted pose library has a non-finite rotation";
    }
  }
  return first;
}

}  // namespace

absl::Status SaveModel(const ModelData& data, const std::string& path) {
  if (static_cast<uint32_t>(data.variant) > static_cast<uint32_t>(Variant::kVertex)) {
    return absl::InvalidArgumentError(absl::StrCat("SaveModel(", path, "): unknown variant ",
                                                   static_cast<uint32_t>(data.variant)));
  }
  Header header = HeaderFor(data);
  // Never write a file that ReadModelData would refuse.
  if (const std::string mismatch = CountMismatch(header, data); !mismatch.empty()) {
    return absl::InvalidArgumentError(
        absl::StrCat("SaveModel(", path, "): inconsistent model data: ", mismatch));
  }
  internal::AtomicFileWriter file;
  if (absl::Status s = file.Open(path); !s.ok()) return s;
  // The header goes first with a zero size and checksum, and is rewritten once both are known.
  if (absl::Status s = file.Write(EncodeHeader(header).data(), kHeaderBytes); !s.ok()) return s;
  PayloadWriter writer(&file);
  VisitPayload(&writer, &data, header.version);
  if (absl::Status s = writer.Finish(); !s.ok()) return s;
  header.payload_bytes = writer.bytes();
  header.payload_crc32 = writer.crc();
  if (absl::Status s = file.WriteAt(0, EncodeHeader(header).data(), kHeaderBytes); !s.ok()) {
    return s;
  }
  return file.Commit();
}

absl::StatusOr<ModelData> ReadModelData(const std::string& path) {
  internal::FileReader file;
  if (absl::Status s = file.Open(path); !s.ok()) return s;
  absl::StatusOr<Header> header = ReadHeader(&file);
  if (!header.ok()) return header.status();
  ModelData data;
  data.variant = static_cast<Variant>(header->variant);
  PayloadReader reader(&file, header->payload_bytes);
  VisitPayload(&reader, &data, header->version);
  if (absl::Status s = reader.Finish(header->payload_crc32); !s.ok()) return s;
  if (const std::string mismatch = CountMismatch(*header, data); !mismatch.empty()) {
    return DataLoss(path, absl::StrCat("inconsistent counts: ", mismatch));
  }
  return data;
}

absl::StatusOr<std::shared_ptr<const BodyModel>> LoadModel(const std::string& path) {
  absl::StatusOr<ModelData> data = ReadModelData(path);
  if (!data.ok()) return data.status();
  absl::StatusOr<std::shared_ptr<const BodyModel>> model = BodyModel::Create(*std::move(data));
  if (!model.ok()) {
    // Keep the code (InvalidArgument: the file is intact but holds an invalid model), add the path.
    return absl::Status(model.status().code(),
                        absl::StrCat(path, ": invalid model: ", model.status().message()));
  }
  return model;
}

absl::StatusOr<ModelFileInfo> ReadModelFileInfo(const std::string& path) {
  internal::FileReader file;
  if (absl::Status s = file.Open(path); !s.ok()) return s;
  absl::StatusOr<Header> header = ReadHeader(&file);
  if (!header.ok()) return header.status();
  ModelFileInfo info;
  info.version = header->version;
  info.variant = static_cast<Variant>(header->variant);
  info.num_vertices = header->num_vertices;
  info.num_faces = header->num_faces;
  info.num_parts = header->num_parts;
  // The vertex-offset variant keeps its shape components in vertex_basis.
  info.num_shape_components = info.variant == Variant::kVertex ? header->num_vertex_components
                                                               : header->num_shape_components;
  info.num_asym_components = header->num_asym_components;
  info.payload_bytes = header->payload_bytes;
  info.payload_crc32 = header->payload_crc32;
  return info;
}

}  // namespace symscape
