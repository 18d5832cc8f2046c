#include "server/proto_conversions.h"

#include <algorithm>
#include <cmath>
#include <cstring>
#include <limits>

#if defined(__SSE2__)
#include <emmintrin.h>
#endif

#include "absl/strings/str_cat.h"
#include "symscape/status_macros.h"

namespace symscape::server {
namespace {

// The wire layout is little-endian float32/int16; on this (little-endian) host that is memcpy.
static_assert(__BYTE_ORDER__ == __ORDER_LITTLE_ENDIAN__,
              "packed arrays assume a little-endian host");
constexpr int kBytesPerPoint = 3 * sizeof(float);
constexpr int kMaxIterations = 1000;
constexpr double kMaxTimeLimitS = 600.0;
constexpr double kMaxRobustLossScaleM = 1.0;
// For a 4-bit in-range mask: how many lanes are out of range (a table, as popcount is a library
// call without -mpopcnt).
constexpr uint8_t kOutOfRangeLanes[16] = {4, 3, 3, 2, 3, 2, 2, 1, 3, 2, 2, 1, 2, 1, 1, 0};

absl::Status FieldError(absl::string_view field, absl::string_view rule) {
  return absl::InvalidArgumentError(absl::StrCat(field, ": ", rule));
}

// Decodes packed float32 xyz into rows of `out`; `field` names the bytes field.
absl::Status DecodePacked(const std::string& bytes, absl::string_view field, Vertices* out) {
  const size_t n = bytes.size() / kBytesPerPoint;
  out->resize(static_cast<Eigen::Index>(n), 3);
  const char* p = bytes.data();
  for (size_t i = 0; i < n; ++i) {
    float v[3];
    std::memcpy(v, p + i * kBytesPerPoint, kBytesPerPoint);
    for (int c = 0; c < 3; ++c) {
      if (!std::isfinite(v[c])) {
        return FieldError(field, absl::StrCat("point ", i, " has a non-finite coordinate"));
      }
      (*out)(static_cast<Eigen::Index>(i), c) = v[c];
    }
  }
  return absl::OkStatus();
}

absl::Status CheckPackedLength(const std::string& bytes, absl::string_view field) {
  if (bytes.size() % kBytesPerPoint != 0) {
    return FieldError(
        field,
        absl::StrCat(bytes.size(), " bytes is not a multiple of 12 (float32 x, y, z per point)"));
  }
  return absl::OkStatus();
}

absl::StatusOr<Units> ToUnits(v1::Units u, absl::string_view field) {
  switch (u) {
    case v1::UNITS_AUTO:
      return Units::kAuto;
    case v1::UNITS_METRES:
      return Units::kMetres;
    case v1::UNITS_MILLIMETRES:
      return Units::kMillimetres;
    case v1::UNITS_CENTIMETRES:
      return Units::kCentimetres;
    default:
      break;
  }
  return FieldError(field, absl::StrCat("unknown value ", static_cast<int>(u)));
}

absl::StatusOr<UpAxis> ToUpAxis(v1::UpAxis a, absl::string_view field) {
  switch (a) {
    case v1::UP_AXIS_AUTO:
      return UpAxis::kAuto;
    case v1::UP_AXIS_X:
      return UpAxis::kX;
    case v1::UP_AXIS_Y:
      return UpAxis::kY;
    case v1::UP_AXIS_Z:
      return UpAxis::kZ;
    case v1::UP_AXIS_MINUS_X:
      return UpAxis::kMinusX;
    case v1::UP_AXIS_MINUS_Y:
      return UpAxis::kMinusY;
    case v1::UP_AXIS_MINUS_Z:
      return UpAxis::kMinusZ;
    default:
      break;
  }
  return FieldError(field, absl::StrCat("unknown value ", static_cast<int>(a)));
}

v1::Units FromUnits(Units u) {
  switch (u) {
    case Units::kAuto:
      return v1::UNITS_AUTO;
    case Units::kMetres:
      return v1::UNITS_METRES;
    case Units::kMillimetres:
      return v1::UNITS_MILLIMETRES;
    case Units::kCentimetres:
      return v1::UNITS_CENTIMETRES;
  }
  return v1::UNITS_AUTO;
}

v1::UpAxis FromUpAxis(UpAxis a) {
  switch (a) {
    case UpAxis::kAuto:
      return v1::UP_AXIS_AUTO;
    case UpAxis::kX:
      return v1::UP_AXIS_X;
    case UpAxis::kY:
      return v1::UP_AXIS_Y;
    case UpAxis::kZ:
      return v1::UP_AXIS_Z;
    case UpAxis::kMinusX:
      return v1::UP_AXIS_MINUS_X;
    case UpAxis::kMinusY:
      return v1::UP_AXIS_MINUS_Y;
    case UpAxis::kMinusZ:
      return v1::UP_AXIS_MINUS_Z;
  }
  return v1::UP_AXIS_AUTO;
}

v1::Termination FromTermination(FitSummary::Termination t) {
  switch (t) {
    case FitSummary::Termination::kNotRun:
      return v1::TERMINATION_UNSPECIFIED;
    case FitSummary::Termination::kConverged:
      return v1::TERMINATION_CONVERGED;
    case FitSummary::Termination::kIterationLimit:
      return v1::TERMINATION_ITERATION_LIMIT;
    case FitSummary::Termination::kTimeLimit:
      return v1::TERMINATION_TIME_LIMIT;
    case FitSummary::Termination::kCancelled:
      return v1::TERMINATION_CANCELLED;
  }
  return v1::TERMINATION_UNSPECIFIED;
}

void EncodeDistances(const DistanceStats& d, v1::DistanceStats* proto) {
  proto->set_mean_mm(d.mean_mm);
  proto->set_median_mm(d.median_mm);
  proto->set_p95_mm(d.p95_mm);
}

// Shape coefficients beyond this many standard deviations describe no body; they are rejected
// before they reach the solvers (where they would only produce overflow).
constexpr double kMaxShapeSigmas = 50.0;
// Pose values beyond these are numerically absurd (radians per axis-angle component; metres).
constexpr double kMaxRotationRad = 100.0;
constexpr double kMaxTranslationM = 1000.0;

absl::Status DecodeCoefficients(const google::protobuf::RepeatedField<double>& values,
                                int max_count, const Eigen::VectorXf& variances,
                                absl::string_view field, absl::string_view what,
                                Eigen::VectorXd* out) {
  if (values.size() > max_count) {
    return FieldError(
        field, absl::StrCat(values.size(), " values exceed the model's ", max_count, " ", what));
  }
  out->resize(values.size());
  for (int i = 0; i < values.size(); ++i) {
    if (!std::isfinite(values[i])) {
      return FieldError(field, absl::StrCat("value ", i, " is not finite"));
    }
    const double sd = i < variances.size() ? std::sqrt(std::max(0.0f, variances[i])) : 0.0;
    if (sd > 0 && std::abs(values[i]) > kMaxShapeSigmas * sd) {
      return FieldError(field, absl::StrCat("value ", i, " = ", values[i], " exceeds ",
                                            kMaxShapeSigmas, " standard deviations (", sd, ")"));
    }
    (*out)[i] = values[i];
  }
  return absl::OkStatus();
}

}  // namespace

RequestLimits LimitsFrom(const ServerOptions& options) {
  RequestLimits limits;
  limits.max_points = options.max_points;
  limits.fit_threads = options.fit_threads;
  return limits;
}

absl::Status DecodePointCloud(const v1::PointCloud& proto, int max_points, absl::string_view field,
                              PointCloud* scan, Units* units, UpAxis* up_axis) {
  const std::string xyz_field = absl::StrCat(field, ".xyz");
  const std::string normals_field = absl::StrCat(field, ".normals");
  if (proto.xyz().empty()) return FieldError(xyz_field, "is empty (no points)");
  SYMSCAPE_RETURN_IF_ERROR(CheckPackedLength(proto.xyz(), xyz_field));
  const size_t n = proto.xyz().size() / kBytesPerPoint;
  if (n > static_cast<size_t>(max_points)) {
    return FieldError(xyz_field, absl::StrCat(n, " points exceed the limit of ", max_points));
  }
  if (!proto.normals().empty()) {
    SYMSCAPE_RETURN_IF_ERROR(CheckPackedLength(proto.normals(), normals_field));
    if (proto.normals().size() != proto.xyz().size()) {
      return FieldError(normals_field, absl::StrCat(proto.normals().size() / kBytesPerPoint,
                                                    " normals for ", n, " points (need one each)"));
    }
  }
  SYMSCAPE_ASSIGN_OR_RETURN(*units, ToUnits(proto.units(), absl::StrCat(field, ".units")));
  SYMSCAPE_ASSIGN_OR_RETURN(*up_axis, ToUpAxis(proto.up_axis(), absl::StrCat(field, ".up_axis")));
  SYMSCAPE_RETURN_IF_ERROR(DecodePacked(proto.xyz(), xyz_field, &scan->points));
  if (proto.normals().empty()) {
    scan->normals.resize(0, 3);
  } else {
    SYMSCAPE_RETURN_IF_ERROR(DecodePacked(proto.normals(), normals_field, &scan->normals));
  }
  return absl::OkStatus();
}

absl::StatusOr<FitOptions> DecodeFitOptions(const v1::FitOptions& proto, const BodyModel& model,
                                            absl::string_view field) {
  FitOptions options;
  const int model_components = model.num_shape_components();
  options.shape_components = DefaultShapeComponents(model);
  if (proto.has_shape_components()) {
    const int k = proto.shape_components();
    if (k < 0 || k > model_components) {
      return FieldError(
          absl::StrCat(field, ".shape_components"),
          absl::StrCat(k, " is outside 0..", model_components, " (the model's shape components)"));
    }
    options.shape_components = k;
  }
  switch (proto.symmetry()) {
    case v1::SYMMETRY_MODE_UNSPECIFIED:
      break;
    case v1::SYMMETRY_MODE_SYMMETRIC:
      options.symmetry = SymmetryMode::kSymmetric;
      break;
    case v1::SYMMETRY_MODE_LEARNED:
      options.symmetry = SymmetryMode::kLearned;
      break;
    case v1::SYMMETRY_MODE_FREE:
      options.symmetry = SymmetryMode::kFree;
      break;
    default:
      return FieldError(absl::StrCat(field, ".symmetry"),
                        absl::StrCat("unknown value ", static_cast<int>(proto.symmetry())));
  }
  if (proto.has_partial()) options.partial = proto.partial();
  if (proto.has_max_iterations()) {
    const int it = proto.max_iterations();
    if (it < 1 || it > kMaxIterations) {
      return FieldError(absl::StrCat(field, ".max_iterations"),
                        absl::StrCat(it, " is outside 1..", kMaxIterations));
    }
    options.max_iterations = it;
  }
  if (proto.has_time_limit_s()) {
    const double t = proto.time_limit_s();
    if (!(t > 0.0 && t <= kMaxTimeLimitS)) {  // also rejects NaN
      return FieldError(absl::StrCat(field, ".time_limit_s"),
                        absl::StrCat(t, " is outside (0, ", kMaxTimeLimitS, "] seconds"));
    }
    options.time_limit_s = t;
  }
  if (proto.has_robust_loss_scale_m()) {
    const double s = proto.robust_loss_scale_m();
    if (!(s > 0.0 && s <= kMaxRobustLossScaleM)) {
      return FieldError(absl::StrCat(field, ".robust_loss_scale_m"),
                        absl::StrCat(s, " is outside (0, ", kMaxRobustLossScaleM, "] metres"));
    }
    options.robust_loss_scale_m = s;
  }
  if (proto.has_return_registration()) options.return_registration = proto.return_registration();
  if (proto.has_remove_planes()) options.remove_planes = proto.remove_planes();
  return options;
}

absl::StatusOr<FitJob> DecodeFitRequest(const v1::FitRequest& request, const BodyModel& model,
                                        const RequestLimits& limits) {
  FitJob job;
  Units units = Units::kAuto;
  UpAxis up_axis = UpAxis::kAuto;
  // Options first: they are cheap, the cloud may be large.
  SYMSCAPE_ASSIGN_OR_RETURN(job.options, DecodeFitOptions(request.options(), model, "options"));
  SYMSCAPE_RETURN_IF_ERROR(
      DecodePointCloud(request.scan(), limits.max_points, "scan", &job.scan, &units, &up_axis));
  job.options.units = units;
  job.options.up_axis = up_axis;
  job.options.max_points = limits.max_points;
  job.options.num_threads = std::max(1, limits.fit_threads);
  // The library's own rules (cross-field ones included) come last, named by its field names.
  if (absl::Status s = job.options.Validate(model); !s.ok()) {
    return FieldError("options", s.message());
  }
  return job;
}

absl::StatusOr<ShapeParams> DecodeShape(const v1::ShapeParams& proto, const BodyModel& model,
                                        absl::string_view field) {
  ShapeParams shape;
  SYMSCAPE_RETURN_IF_ERROR(DecodeCoefficients(
      proto.coefficients(), model.num_shape_components(), model.data().shape_variances,
      absl::StrCat(field, ".coefficients"), "shape components", &shape.coefficients));
  SYMSCAPE_RETURN_IF_ERROR(
      DecodeCoefficients(proto.asym_coefficients(), model.num_asym_components(),
                         model.data().asym_variances, absl::StrCat(field, ".asym_coefficients"),
                         "antisymmetric components", &shape.asym_coefficients));
  return shape;
}

absl::Status DecodePoseInto(const v1::Pose& proto, int num_parts, absl::string_view field,
                            Pose* pose) {
  const auto& r = proto.rotations();
  if (!r.empty() && r.size() != 3 * num_parts) {
    return absl::InvalidArgumentError(absl::StrCat(field, ".rotations: ", r.size(),
                                                   " values, need 3 * ", num_parts,
                                                   " parts = ", 3 * num_parts));
  }
  pose->rotations.resize(static_cast<size_t>(num_parts));
  if (r.empty()) {
    for (Eigen::Vector3d& w : pose->rotations) w.setZero();
  } else {
    for (int i = 0; i < r.size(); ++i) {
      if (!(std::abs(r[i]) <= kMaxRotationRad)) {  // also NaN
        return absl::InvalidArgumentError(
            absl::StrCat(field, ".rotations: value ", i, " (part ", i / 3, ") = ", r[i],
                         " is not a finite angle within ±", kMaxRotationRad, " rad"));
      }
    }
    for (int b = 0; b < num_parts; ++b) {
      pose->rotations[static_cast<size_t>(b)] =
          Eigen::Vector3d(r[3 * b], r[3 * b + 1], r[3 * b + 2]);
    }
  }
  const v1::Vec3& t = proto.translation();
  if (!(std::abs(t.x()) <= kMaxTranslationM && std::abs(t.y()) <= kMaxTranslationM &&
        std::abs(t.z()) <= kMaxTranslationM)) {
    return absl::InvalidArgumentError(
        absl::StrCat(field, ".translation: not finite within ±", kMaxTranslationM, " m"));
  }
  pose->translation = Eigen::Vector3d(t.x(), t.y(), t.z());
  return absl::OkStatus();
}

absl::StatusOr<SynthesizeJob> DecodeSynthesizeRequest(const v1::SynthesizeRequest& request,
                                                      const BodyModel& model) {
  SynthesizeJob job;
  SYMSCAPE_ASSIGN_OR_RETURN(job.shape, DecodeShape(request.shape(), model, "shape"));
  SYMSCAPE_RETURN_IF_ERROR(DecodePoseInto(request.pose(), model.num_parts(), "pose", &job.pose));
  SYMSCAPE_RETURN_IF_ERROR(model.ValidateParams(job.shape, job.pose));
  return job;
}

absl::StatusOr<AnimateSetup> DecodeAnimateStart(const v1::AnimateStart& start,
                                                const BodyModel& model) {
  AnimateSetup setup;
  SYMSCAPE_ASSIGN_OR_RETURN(setup.shape, DecodeShape(start.shape(), model, "start.shape"));
  switch (start.encoding()) {
    case v1::VERTEX_ENCODING_UNSPECIFIED:
    case v1::VERTEX_ENCODING_FLOAT32:
      setup.encoding = v1::VERTEX_ENCODING_FLOAT32;
      break;
    case v1::VERTEX_ENCODING_INT16:
      setup.encoding = v1::VERTEX_ENCODING_INT16;
      break;
    default:
      return FieldError("start.encoding",
                        absl::StrCat("unknown value ", static_cast<int>(start.encoding())));
  }
  if (setup.encoding == v1::VERTEX_ENCODING_INT16) {
    setup.quantization_step_m = kDefaultQuantizationStepM;
    if (start.has_quantization_step_m()) {
      const double step = start.quantization_step_m();
      if (!(step >= kMinQuantizationStepM && step <= kMaxQuantizationStepM)) {
        return FieldError("start.quantization_step_m",
                          absl::StrCat(step, " is outside [", kMinQuantizationStepM, ", ",
                                       kMaxQuantizationStepM, "] metres"));
      }
      setup.quantization_step_m = step;
    }
  } else if (start.has_quantization_step_m()) {
    return FieldError("start.quantization_step_m", "applies to VERTEX_ENCODING_INT16 only");
  }
  return setup;
}

absl::StatusOr<BenchmarkPlan> DecodeBenchmarkRequest(const v1::BenchmarkRequest& request,
                                                     const RequestLimits& limits) {
  BenchmarkPlan plan;
  auto take = [](bool has, int32_t value, int lo, int hi, absl::string_view field,
                 int* out) -> absl::Status {
    if (!has) return absl::OkStatus();
    if (value < lo || value > hi) {
      return FieldError(field, absl::StrCat(value, " is outside ", lo, "..", hi));
    }
    *out = value;
    return absl::OkStatus();
  };
  SYMSCAPE_RETURN_IF_ERROR(take(request.has_synthesize_runs(), request.synthesize_runs(), 0, 1000,
                                "synthesize_runs", &plan.synthesize_runs));
  SYMSCAPE_RETURN_IF_ERROR(
      take(request.has_rig_runs(), request.rig_runs(), 0, 1000, "rig_runs", &plan.rig_runs));
  SYMSCAPE_RETURN_IF_ERROR(
      take(request.has_skin_runs(), request.skin_runs(), 0, 100000, "skin_runs", &plan.skin_runs));
  SYMSCAPE_RETURN_IF_ERROR(
      take(request.has_fit_runs(), request.fit_runs(), 0, 50, "fit_runs", &plan.fit_runs));
  plan.fit_points = std::min(plan.fit_points, limits.max_points);
  SYMSCAPE_RETURN_IF_ERROR(take(request.has_fit_points(), request.fit_points(),
                                std::min(100, limits.max_points), limits.max_points, "fit_points",
                                &plan.fit_points));
  if (request.has_seed()) plan.seed = request.seed();
  return plan;
}

void EncodeVertices(const Vertices& vertices, v1::Mesh* mesh) {
  const Eigen::Index n = vertices.rows();
  mesh->set_num_vertices(static_cast<uint32_t>(n));
  std::string* bytes = mesh->mutable_xyz();
  bytes->resize(static_cast<size_t>(n) * kBytesPerPoint);
  char* p = bytes->data();
  for (Eigen::Index i = 0; i < n; ++i) {
    const float v[3] = {static_cast<float>(vertices(i, 0)), static_cast<float>(vertices(i, 1)),
                        static_cast<float>(vertices(i, 2))};
    std::memcpy(p + i * kBytesPerPoint, v, kBytesPerPoint);
  }
}

void EncodeShape(const ShapeParams& shape, v1::ShapeParams* proto) {
  proto->mutable_coefficients()->Assign(shape.coefficients.data(),
                                        shape.coefficients.data() + shape.coefficients.size());
  proto->mutable_asym_coefficients()->Assign(
      shape.asym_coefficients.data(),
      shape.asym_coefficients.data() + shape.asym_coefficients.size());
}

void EncodePose(const Pose& pose, v1::Pose* proto) {
  auto* r = proto->mutable_rotations();
  r->Clear();
  r->Reserve(static_cast<int>(3 * pose.rotations.size()));
  for (const Eigen::Vector3d& w : pose.rotations) {
    r->Add(w.x());
    r->Add(w.y());
    r->Add(w.z());
  }
  proto->mutable_translation()->set_x(pose.translation.x());
  proto->mutable_translation()->set_y(pose.translation.y());
  proto->mutable_translation()->set_z(pose.translation.z());
}

void EncodeFitSummary(const FitSummary& summary, v1::FitSummary* proto) {
  proto->set_termination(FromTermination(summary.termination));
  proto->set_message(summary.message);
  for (const StageTiming& st : summary.stages) {
    v1::StageTiming* out = proto->add_stages();
    out->set_stage(st.stage);
    out->set_iterations(st.iterations);
    out->set_seconds(st.seconds);
  }
  EncodeDistances(summary.scan_to_model, proto->mutable_scan_to_model());
  EncodeDistances(summary.model_to_scan, proto->mutable_model_to_scan());
  proto->set_outlier_fraction(summary.outlier_fraction);
  proto->set_planes_removed(summary.planes_removed);
  proto->set_plane_points_removed(summary.plane_points_removed);
  proto->set_seconds(summary.seconds);
  proto->set_scale(summary.scale);
  for (int r = 0; r < 3; ++r) {
    for (int c = 0; c < 3; ++c) proto->add_rotation(summary.rotation(r, c));
  }
  proto->mutable_translation()->set_x(summary.translation.x());
  proto->mutable_translation()->set_y(summary.translation.y());
  proto->mutable_translation()->set_z(summary.translation.z());
  proto->set_units_used(FromUnits(summary.units_used));
  proto->set_up_axis_used(FromUpAxis(summary.up_axis_used));
}

void EncodeFitResult(const FitResult& result, v1::FitResponse* response) {
  EncodeShape(result.shape, response->mutable_shape());
  EncodePose(result.pose, response->mutable_pose());
  EncodeVertices(result.mesh, response->mutable_mesh());
  if (result.registration.rows() > 0) {
    EncodeVertices(result.registration, response->mutable_registration());
  }
  EncodeVertices(result.neutral, response->mutable_neutral());
  EncodeFitSummary(result.summary, response->mutable_summary());
}

void EncodeProgress(const FitProgress& progress, double elapsed_s, v1::FitProgress* proto) {
  proto->set_stage(progress.stage);
  proto->set_iteration(progress.iteration);
  proto->set_scan_to_model_mm(progress.scan_to_model_mm);
  proto->set_elapsed_s(elapsed_s);
}

void EncodeModelInfo(const BodyModel& model, const ServerOptions& options,
                     v1::GetModelInfoResponse* info) {
  const ModelData& data = model.data();
  const BodyTemplate& body = model.body();
  info->set_variant(VariantName(model.variant()));
  info->set_num_vertices(static_cast<uint32_t>(model.num_vertices()));
  info->set_num_faces(static_cast<uint32_t>(model.num_faces()));
  info->set_num_parts(static_cast<uint32_t>(model.num_parts()));
  info->set_num_shape_components(static_cast<uint32_t>(model.num_shape_components()));
  info->set_num_asym_components(static_cast<uint32_t>(model.num_asym_components()));
  const PartTree& tree = body.parts;
  for (int b = 0; b < tree.size(); ++b) {
    v1::Part* part = info->add_parts();
    part->set_name(tree.names[static_cast<size_t>(b)]);
    part->set_parent(tree.parent[static_cast<size_t>(b)]);
    part->set_mirror(b < static_cast<int>(tree.mirror.size()) ? tree.mirror[static_cast<size_t>(b)]
                                                              : b);
  }
  v1::Mesh joints;
  EncodeVertices(body.joints, &joints);
  info->set_joints_xyz(std::move(*joints.mutable_xyz()));
  auto* triangles = info->mutable_triangles();
  triangles->Reserve(3 * model.num_faces());
  for (int f = 0; f < body.num_faces(); ++f) {
    for (int k = 0; k < 3; ++k) triangles->Add(static_cast<uint32_t>(body.faces(f, k)));
  }
  EncodeVertices(body.vertices, info->mutable_template_mesh());
  for (Eigen::Index i = 0; i < data.shape_variances.size(); ++i) {
    info->add_shape_stddev(std::sqrt(std::max(0.0f, data.shape_variances[i])));
  }
  for (Eigen::Index i = 0; i < data.asym_variances.size(); ++i) {
    info->add_asym_stddev(std::sqrt(std::max(0.0f, data.asym_variances[i])));
  }
  info->set_model_digest(options.model_digest);
  info->set_manifest_digest(data.manifest_digest);
  info->set_training_info(data.training_info);
  v1::ServerLimits* limits = info->mutable_limits();
  limits->set_max_points(static_cast<uint32_t>(options.max_points));
  limits->set_max_message_bytes(static_cast<uint64_t>(options.max_message_bytes));
  limits->set_workers(static_cast<uint32_t>(options.workers));
  limits->set_queue_capacity(static_cast<uint32_t>(options.queue_capacity));
  limits->set_max_streams(static_cast<uint32_t>(options.max_streams));
}

uint32_t QuantizeInt16(const float* xyz, int n, double step_m, char* out, Eigen::Vector3f* origin) {
  if (n <= 0) {
    origin->setZero();
    return 0;
  }
  // Pass 1: bounding box, over blocks of four vertices (12 floats: three SSE lanes whose element
  // j of lane k holds coordinate (4k + j) % 3), then the scalar tail.
  float lo[3] = {xyz[0], xyz[1], xyz[2]};
  float hi[3] = {xyz[0], xyz[1], xyz[2]};
  int first = 1;
#if defined(__SSE2__)
  if (n >= 4) {
    __m128 lo_v[3], hi_v[3];
    for (int k = 0; k < 3; ++k) lo_v[k] = hi_v[k] = _mm_loadu_ps(xyz + 4 * k);
    const int blocks = (3 * n) / 12;
    for (int b = 1; b < blocks; ++b) {
      for (int k = 0; k < 3; ++k) {
        const __m128 v = _mm_loadu_ps(xyz + 12 * b + 4 * k);
        // The accumulator is the second operand, which wins when v is NaN.
        lo_v[k] = _mm_min_ps(v, lo_v[k]);
        hi_v[k] = _mm_max_ps(v, hi_v[k]);
      }
    }
    float l[12], h[12];
    for (int k = 0; k < 3; ++k) {
      _mm_storeu_ps(l + 4 * k, lo_v[k]);
      _mm_storeu_ps(h + 4 * k, hi_v[k]);
    }
    for (int j = 0; j < 12; ++j) {
      lo[j % 3] = std::min(lo[j % 3], l[j]);
      hi[j % 3] = std::max(hi[j % 3], h[j]);
    }
    first = 4 * blocks;
  }
#endif
  for (int i = first; i < n; ++i) {
    const float* p = xyz + 3 * i;
    for (int c = 0; c < 3; ++c) {
      lo[c] = std::min(lo[c], p[c]);
      hi[c] = std::max(hi[c], p[c]);
    }
  }
  const float o[3] = {0.5f * (lo[0] + hi[0]), 0.5f * (lo[1] + hi[1]), 0.5f * (lo[2] + hi[2])};
  *origin = Eigen::Vector3f(o[0], o[1], o[2]);
  // Pass 2: q = round((x - origin) / step), clamped to ±32767 (NaN to -32767), counting clamps.
  // Four vertices are 12 floats, so over blocks of 12 the origin repeats in a fixed pattern;
  // with SSE2 (every x86-64) a block is three vector lanes: subtract, scale, clamp, convert, pack.
  const float inv_step = static_cast<float>(1.0 / step_m);
  constexpr float kMax = 32767.0f;
  float pattern[12];
  for (int k = 0; k < 12; ++k) pattern[k] = o[k % 3];
  const int total = 3 * n;
  int done = 0;
  uint32_t clamped = 0;
#if defined(__SSE2__)
  {
    const __m128 inv = _mm_set1_ps(inv_step);
    const __m128 hi_v = _mm_set1_ps(kMax);
    const __m128 lo_v = _mm_set1_ps(-kMax);
    const __m128 pat[3] = {_mm_loadu_ps(pattern), _mm_loadu_ps(pattern + 4),
                           _mm_loadu_ps(pattern + 8)};
    const int blocks = total / 12;
    for (int b = 0; b < blocks; ++b) {
      __m128i q[3];
      for (int k = 0; k < 3; ++k) {
        const __m128 raw = _mm_mul_ps(_mm_sub_ps(_mm_loadu_ps(xyz + 12 * b + 4 * k), pat[k]), inv);
        const __m128 in_range = _mm_and_ps(_mm_cmpge_ps(raw, lo_v), _mm_cmple_ps(raw, hi_v));
        clamped += kOutOfRangeLanes[_mm_movemask_ps(in_range)];
        // max(raw, lo) returns lo for a NaN raw (the second operand wins on unordered).
        const __m128 v = _mm_min_ps(_mm_max_ps(raw, lo_v), hi_v);
        q[k] = _mm_cvtps_epi32(v);  // round to nearest
      }
      char* w = out + 24 * b;
      _mm_storeu_si128(reinterpret_cast<__m128i*>(w), _mm_packs_epi32(q[0], q[1]));
      _mm_storel_epi64(reinterpret_cast<__m128i*>(w + 16), _mm_packs_epi32(q[2], q[2]));
    }
    done = 12 * blocks;
  }
#endif
  for (int j = done; j < total; ++j) {
    const float raw = (xyz[j] - pattern[j % 12]) * inv_step;
    clamped += static_cast<uint32_t>(!(raw >= -kMax && raw <= kMax));
    float v = raw >= -kMax ? raw : -kMax;
    v = v <= kMax ? v : kMax;
    // Round half up by truncating a positive value (std::nearbyint is a libm call here).
    const int16_t q = static_cast<int16_t>(static_cast<int>(v + 32768.5f) - 32768);
    std::memcpy(out + 2 * j, &q, sizeof(q));
  }
  return clamped;
}

}  // namespace symscape::server
