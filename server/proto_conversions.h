// The only place that sees both proto and model types: request decoding with validation
// (every error is InvalidArgument whose message starts with the field path) and response
// encoding. Pure functions over the immutable model, so a fuzzer can drive them directly.
#ifndef SYMSCAPE_SERVER_PROTO_CONVERSIONS_H_
#define SYMSCAPE_SERVER_PROTO_CONVERSIONS_H_

#include <cstdint>
#include <string>

#include "absl/status/status.h"
#include "absl/status/statusor.h"
#include "absl/strings/string_view.h"
#include "server/server_options.h"
#include "symscape/body_model.h"
#include "symscape/fit.h"
#include "symscape/pose.h"
#include "symscape/types.h"
#include "symscape/v1/body_model_service.pb.h"

namespace symscape::server {

// Limits of requests, from ServerOptions.
struct RequestLimits {
  int max_points = 200000;
  int fit_threads = 1;
};
RequestLimits LimitsFrom(const ServerOptions& options);

// Decoded Fit/FitStream request, ready for symscape::Fit (hooks not yet set).
struct FitJob {
  PointCloud scan;
  FitOptions options;
};
absl::StatusOr<FitJob> DecodeFitRequest(const v1::FitRequest& request, const BodyModel& model,
                                        const RequestLimits& limits);

// Scan: xyz (and normals) packed float32, 1 .. max_points points, finite; enums in range.
absl::Status DecodePointCloud(const v1::PointCloud& proto, int max_points, absl::string_view field,
                              PointCloud* scan, Units* units, UpAxis* up_axis);
// Options over the library defaults; shape_components defaults to DefaultShapeComponents(model).
absl::StatusOr<FitOptions> DecodeFitOptions(const v1::FitOptions& proto, const BodyModel& model,
                                            absl::string_view field);
// Coefficient counts within the model's, finite values.
absl::StatusOr<ShapeParams> DecodeShape(const v1::ShapeParams& proto, const BodyModel& model,
                                        absl::string_view field);
// Into `pose` (storage reused: no allocation once sized): empty rotations = rest pose, else exactly
// 3 * num_parts finite values; finite translation.
absl::Status DecodePoseInto(const v1::Pose& proto, int num_parts, absl::string_view field,
                            Pose* pose);

struct SynthesizeJob {
  ShapeParams shape;
  Pose pose;
};
absl::StatusOr<SynthesizeJob> DecodeSynthesizeRequest(const v1::SynthesizeRequest& request,
                                                      const BodyModel& model);

// int16 quantization of Animate frames.
inline constexpr double kDefaultQuantizationStepM = 5e-5;  // 0.05 mm: ±1.638 m around the origin
inline constexpr double kMinQuantizationStepM = 1e-6;
inline constexpr double kMaxQuantizationStepM = 1e-2;

struct AnimateSetup {
  ShapeParams shape;
  v1::VertexEncoding encoding = v1::VERTEX_ENCODING_FLOAT32;  // never UNSPECIFIED
  double quantization_step_m = 0;                             // > 0 only for INT16
};
absl::StatusOr<AnimateSetup> DecodeAnimateStart(const v1::AnimateStart& start,
                                                const BodyModel& model);

struct BenchmarkPlan {
  int synthesize_runs = 20;
  int rig_runs = 5;
  int skin_runs = 1000;
  int fit_runs = 2;
  int fit_points = 5000;
  uint32_t seed = 1;
};
absl::StatusOr<BenchmarkPlan> DecodeBenchmarkRequest(const v1::BenchmarkRequest& request,
                                                     const RequestLimits& limits);

// --- Encoding.
void EncodeVertices(const Vertices& vertices, v1::Mesh* mesh);  // float32, rows as points
void EncodeShape(const ShapeParams& shape, v1::ShapeParams* proto);
void EncodePose(const Pose& pose, v1::Pose* proto);
void EncodeFitSummary(const FitSummary& summary, v1::FitSummary* proto);
void EncodeFitResult(const FitResult& result, v1::FitResponse* response);
void EncodeProgress(const FitProgress& progress, double elapsed_s, v1::FitProgress* proto);
void EncodeModelInfo(const BodyModel& model, const ServerOptions& options,
                     v1::GetModelInfoResponse* info);

// Packs `n` float32 xyz points as int16 around the centre of their bounding box, written to
// `out` (6 n bytes, little-endian); returns the number of coordinates clamped to ±32767.
uint32_t QuantizeInt16(const float* xyz, int n, double step_m, char* out, Eigen::Vector3f* origin);

}  // namespace symscape::server

#endif  // SYMSCAPE_SERVER_PROTO_CONVERSIONS_H_
