// The model file (.ssm): one little-endian, versioned, checksummed file.
#ifndef SYMSCAPE_MODEL_IO_H_
#define SYMSCAPE_MODEL_IO_H_

#include <cstdint>
#include <memory>
#include <string>

#include "absl/status/status.h"
#include "absl/status/statusor.h"
#include "symscape/body_model.h"

namespace symscape {

inline constexpr char kModelMagic[8] = {'S', 'Y', 'M', 'S', 'C', 'A', 'P', 'E'};
// Version 2 appends the pose library (ModelData::pose_library); version 1 files still load, with
// an empty library. Version 3 has kJointsPerFace (4) face-joint slots; version 1 and 2 files
// (2 slots) load with the extra slots empty. Version 4 stores only the slots the model uses
// (version 3 always stored all four). Version 5 appends the fitted pose library
// (ModelData::pose_library_fitted); older files load with it empty. Every older version still
// loads.
inline constexpr uint32_t kModelFormatVersion = 5;
inline constexpr uint32_t kOldestModelFormatVersion = 1;

// Writes `data` to `path` atomically (temporary file in the same directory, then rename).
// Internal/Unavailable-style errors carry the path and the OS error.
absl::Status SaveModel(const ModelData& data, const std::string& path);

// Reads and validates a model file. Errors: NotFound (no file), DataLoss with a precise message
// (wrong magic, unsupported version, truncated, checksum mismatch, inconsistent counts).
absl::StatusOr<ModelData> ReadModelData(const std::string& path);

// ReadModelData + BodyModel::Create.
absl::StatusOr<std::shared_ptr<const BodyModel>> LoadModel(const std::string& path);

// Header summary without reading the payload (for tools): variant and counts.
struct ModelFileInfo {
  uint32_t version = 0;
  Variant variant = Variant::kSymmetric;
  int64_t num_vertices = 0, num_faces = 0, num_parts = 0, num_shape_components = 0,
          num_asym_components = 0;
  uint64_t payload_bytes = 0;
  uint32_t payload_crc32 = 0;
};
absl::StatusOr<ModelFileInfo> ReadModelFileInfo(const std::string& path);

}  // namespace symscape

#endif  // SYMSCAPE_MODEL_IO_H_
