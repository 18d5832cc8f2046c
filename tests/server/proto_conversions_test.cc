#include "server/proto_conversions.h"

#include <cmath>
#include <cstring>
#include <limits>
#include <random>

#include <gmock/gmock.h>
#include <gtest/gtest.h>

#include "client/body_model_client.h"
#include "server/grpc_status.h"
#include "test_server.h"

namespace symscape::server {
namespace {

using ::testing::HasSubstr;
using ::testing::StartsWith;

std::string PackedFloats(const std::vector<float>& values) {
  std::string bytes(values.size() * sizeof(float), '\0');
  std::memcpy(bytes.data(), values.data(), bytes.size());
  return bytes;
}

v1::FitRequest ThreePointRequest() {
  v1::FitRequest request;
  request.mutable_scan()->set_xyz(PackedFloats({0, 0, 0, 1, 0, 0, 0, 1, 0}));
  return request;
}

// Decoding must fail with InvalidArgument whose message starts with `field`.
void ExpectFieldError(const absl::Status& status, const std::string& field) {
  EXPECT_EQ(status.code(), absl::StatusCode::kInvalidArgument) << status;
  EXPECT_THAT(std::string(status.message()), StartsWith(field + ":")) << status;
}

class ConversionsTest : public ::testing::Test {
 protected:
  void SetUp() override {
    model_ = ToyModel();
    ASSERT_NE(model_, nullptr);
  }
  absl::Status DecodeFit(const v1::FitRequest& request) {
    RequestLimits limits;
    limits.max_points = 100;
    return DecodeFitRequest(request, *model_, limits).status();
  }
  std::shared_ptr<const BodyModel> model_;
};

TEST_F(ConversionsTest, DecodesAValidFitRequest) {
  v1::FitRequest request = ThreePointRequest();
  request.mutable_scan()->set_units(v1::UNITS_MILLIMETRES);
  request.mutable_scan()->set_up_axis(v1::UP_AXIS_MINUS_Z);
  request.mutable_options()->set_max_iterations(7);
  request.mutable_options()->set_time_limit_s(2.5);
  RequestLimits limits;
  absl::StatusOr<FitJob> job = DecodeFitRequest(request, *model_, limits);
  ASSERT_TRUE(job.ok()) << job.status();
  ASSERT_EQ(job->scan.points.rows(), 3);
  EXPECT_EQ(job->scan.points(1, 0), 1.0);
  EXPECT_EQ(job->scan.points(2, 1), 1.0);
  EXPECT_EQ(job->scan.normals.rows(), 0);
  EXPECT_EQ(job->options.units, Units::kMillimetres);
  EXPECT_EQ(job->options.up_axis, UpAxis::kMinusZ);
  EXPECT_EQ(job->options.max_iterations, 7);
  EXPECT_EQ(job->options.time_limit_s, 2.5);
  // Unset options keep the library defaults, capped to the model's components.
  EXPECT_EQ(job->options.shape_components,
            std::min(kDefaultShapeComponents, model_->num_shape_components()));
  EXPECT_EQ(job->options.robust_loss_scale_m, FitOptions().robust_loss_scale_m);
  EXPECT_TRUE(job->options.remove_planes);
}

// remove_planes unset keeps plane removal on; set, it is taken as given.
TEST_F(ConversionsTest, RemovePlanesOptionReachesTheFitOptions) {
  v1::FitRequest request = ThreePointRequest();
  request.mutable_options()->set_remove_planes(false);
  absl::StatusOr<FitJob> job = DecodeFitRequest(request, *model_, RequestLimits());
  ASSERT_TRUE(job.ok()) << job.status();
  EXPECT_FALSE(job->options.remove_planes);
  request.mutable_options()->set_remove_planes(true);
  job = DecodeFitRequest(request, *model_, RequestLimits());
  ASSERT_TRUE(job.ok()) << job.status();
  EXPECT_TRUE(job->options.remove_planes);
}

TEST_F(ConversionsTest, FitSummaryCarriesTheStatisticsAndThePlanesRemoved) {
  FitSummary summary;
  summary.termination = FitSummary::Termination::kConverged;
  summary.message = "converged";
  summary.scan_to_model = {3.5, 2.5, 9.0};
  summary.outlier_fraction = 0.031;
  summary.planes_removed = 2;
  summary.plane_points_removed = 10500;
  summary.seconds = 4.25;
  summary.units_used = Units::kMillimetres;
  v1::FitSummary proto;
  EncodeFitSummary(summary, &proto);
  EXPECT_EQ(proto.termination(), v1::TERMINATION_CONVERGED);
  EXPECT_EQ(proto.scan_to_model().median_mm(), 2.5);
  EXPECT_EQ(proto.outlier_fraction(), 0.031);
  EXPECT_EQ(proto.planes_removed(), 2);
  EXPECT_EQ(proto.plane_points_removed(), 10500);
  EXPECT_EQ(proto.seconds(), 4.25);
  EXPECT_EQ(proto.units_used(), v1::UNITS_MILLIMETRES);
  // Through the wire format as well.
  v1::FitSummary parsed;
  ASSERT_TRUE(parsed.ParseFromString(proto.SerializeAsString()));
  EXPECT_EQ(parsed.planes_removed(), 2);
  EXPECT_EQ(parsed.plane_points_removed(), 10500);
}

TEST_F(ConversionsTest, RejectsEveryMalformedScan) {
  v1::FitRequest request;
  ExpectFieldError(DecodeFit(request), "scan.xyz");  // empty

  request.mutable_scan()->set_xyz(std::string(13, '\0'));
  ExpectFieldError(DecodeFit(request), "scan.xyz");  // not a multiple of 12

  request.mutable_scan()->set_xyz(PackedFloats(std::vector<float>(3 * 101, 0.5f)));
  ExpectFieldError(DecodeFit(request), "scan.xyz");  // over max_points
  EXPECT_THAT(std::string(DecodeFit(request).message()), HasSubstr("limit of 100"));

  request = ThreePointRequest();
  request.mutable_scan()->set_xyz(
      PackedFloats({0, 0, 0, 1, std::numeric_limits<float>::quiet_NaN(), 0}));
  ExpectFieldError(DecodeFit(request), "scan.xyz");
  EXPECT_THAT(std::string(DecodeFit(request).message()), HasSubstr("point 1"));

  request = ThreePointRequest();
  request.mutable_scan()->set_xyz(
      PackedFloats({0, 0, 0, 1, 0, std::numeric_limits<float>::infinity()}));
  ExpectFieldError(DecodeFit(request), "scan.xyz");

  request = ThreePointRequest();
  request.mutable_scan()->set_normals(PackedFloats({0, 1, 0}));
  ExpectFieldError(DecodeFit(request), "scan.normals");  // one normal for three points

  request = ThreePointRequest();
  request.mutable_scan()->set_units(static_cast<v1::Units>(42));
  ExpectFieldError(DecodeFit(request), "scan.units");

  request = ThreePointRequest();
  request.mutable_scan()->set_up_axis(static_cast<v1::UpAxis>(-3));
  ExpectFieldError(DecodeFit(request), "scan.up_axis");
}

TEST_F(ConversionsTest, RejectsEveryOutOfRangeOption) {
  struct Case {
    std::function<void(v1::FitOptions*)> set;
    std::string field;
  };
  const std::vector<Case> cases = {
      {[](v1::FitOptions* o) { o->set_shape_components(-1); }, "options.shape_components"},
      {[&](v1::FitOptions* o) { o->set_shape_components(model_->num_shape_components() + 1); },
       "options.shape_components"},
      {[](v1::FitOptions* o) { o->set_symmetry(static_cast<v1::SymmetryMode>(9)); },
       "options.symmetry"},
      {[](v1::FitOptions* o) { o->set_max_iterations(0); }, "options.max_iterations"},
      {[](v1::FitOptions* o) { o->set_max_iterations(1001); }, "options.max_iterations"},
      {[](v1::FitOptions* o) { o->set_time_limit_s(0); }, "options.time_limit_s"},
      {[](v1::FitOptions* o) { o->set_time_limit_s(std::nan("")); }, "options.time_limit_s"},
      {[](v1::FitOptions* o) { o->set_time_limit_s(601); }, "options.time_limit_s"},
      {[](v1::FitOptions* o) { o->set_robust_loss_scale_m(-0.01); }, "options.robust_loss_scale_m"},
      {[](v1::FitOptions* o) { o->set_robust_loss_scale_m(INFINITY); },
       "options.robust_loss_scale_m"},
  };
  for (const Case& c : cases) {
    v1::FitRequest request = ThreePointRequest();
    c.set(request.mutable_options());
    ExpectFieldError(DecodeFit(request), c.field);
  }
}

TEST_F(ConversionsTest, PoseNeedsThreeValuesPerPartAndFiniteTranslation) {
  const int parts = model_->num_parts();
  Pose pose;
  v1::Pose proto;
  ASSERT_TRUE(DecodePoseInto(proto, parts, "pose", &pose).ok());  // empty = rest
  EXPECT_EQ(static_cast<int>(pose.rotations.size()), parts);

  for (int i = 0; i < 3 * parts - 1; ++i) proto.add_rotations(0.1);
  ExpectFieldError(DecodePoseInto(proto, parts, "pose", &pose), "pose.rotations");
  proto.add_rotations(0.2);
  ASSERT_TRUE(DecodePoseInto(proto, parts, "pose", &pose).ok());
  EXPECT_EQ(pose.rotations[static_cast<size_t>(parts - 1)].z(), 0.2);

  proto.set_rotations(4, std::nan(""));
  ExpectFieldError(DecodePoseInto(proto, parts, "frame.pose", &pose), "frame.pose.rotations");
  proto.set_rotations(4, 1e5);
  ExpectFieldError(DecodePoseInto(proto, parts, "pose", &pose), "pose.rotations");
  proto.set_rotations(4, 0);
  proto.mutable_translation()->set_y(-INFINITY);
  ExpectFieldError(DecodePoseInto(proto, parts, "pose", &pose), "pose.translation");
  proto.mutable_translation()->set_y(2e3);
  ExpectFieldError(DecodePoseInto(proto, parts, "pose", &pose), "pose.translation");
  proto.mutable_translation()->set_y(-999);
  EXPECT_TRUE(DecodePoseInto(proto, parts, "pose", &pose).ok());
}

TEST_F(ConversionsTest, ShapeCoefficientsBoundedByTheModel) {
  v1::ShapeParams proto;
  for (int i = 0; i < model_->num_shape_components(); ++i) proto.add_coefficients(0.01 * i);
  absl::StatusOr<ShapeParams> shape = DecodeShape(proto, *model_, "shape");
  ASSERT_TRUE(shape.ok()) << shape.status();
  EXPECT_EQ(shape->coefficients.size(), model_->num_shape_components());
  proto.add_coefficients(0);
  ExpectFieldError(DecodeShape(proto, *model_, "shape").status(), "shape.coefficients");
  proto.clear_coefficients();
  proto.add_coefficients(std::nan(""));
  ExpectFieldError(DecodeShape(proto, *model_, "shape").status(), "shape.coefficients");
  proto.clear_coefficients();
  const double sd0 = std::sqrt(model_->data().shape_variances[0]);
  proto.add_coefficients(49 * sd0);
  EXPECT_TRUE(DecodeShape(proto, *model_, "shape").ok());
  proto.set_coefficients(0, -51 * sd0);  // no body is 51 standard deviations from the mean
  ExpectFieldError(DecodeShape(proto, *model_, "shape").status(), "shape.coefficients");
  proto.clear_coefficients();
  for (int i = 0; i <= model_->num_asym_components(); ++i) proto.add_asym_coefficients(0);
  ExpectFieldError(DecodeShape(proto, *model_, "shape").status(), "shape.asym_coefficients");
}

TEST_F(ConversionsTest, AnimateStartEncodingAndStep) {
  v1::AnimateStart start;
  absl::StatusOr<AnimateSetup> setup = DecodeAnimateStart(start, *model_);
  ASSERT_TRUE(setup.ok());
  EXPECT_EQ(setup->encoding, v1::VERTEX_ENCODING_FLOAT32);
  EXPECT_EQ(setup->quantization_step_m, 0);

  start.set_encoding(v1::VERTEX_ENCODING_INT16);
  setup = DecodeAnimateStart(start, *model_);
  ASSERT_TRUE(setup.ok());
  EXPECT_EQ(setup->quantization_step_m, kDefaultQuantizationStepM);
  // The default step covers a body's ±1.6 m around the frame's centre.
  EXPECT_GE(32767 * kDefaultQuantizationStepM, 1.6);

  start.set_quantization_step_m(1e-7);
  ExpectFieldError(DecodeAnimateStart(start, *model_).status(), "start.quantization_step_m");
  start.set_encoding(static_cast<v1::VertexEncoding>(5));
  ExpectFieldError(DecodeAnimateStart(start, *model_).status(), "start.encoding");
  start.set_encoding(v1::VERTEX_ENCODING_FLOAT32);
  start.set_quantization_step_m(1e-4);
  ExpectFieldError(DecodeAnimateStart(start, *model_).status(), "start.quantization_step_m");
}

TEST_F(ConversionsTest, BenchmarkRunCountsInRange) {
  RequestLimits limits;
  v1::BenchmarkRequest request;
  ASSERT_TRUE(DecodeBenchmarkRequest(request, limits).ok());
  request.set_fit_runs(51);
  ExpectFieldError(DecodeBenchmarkRequest(request, limits).status(), "fit_runs");
  request.clear_fit_runs();
  request.set_skin_runs(-1);
  ExpectFieldError(DecodeBenchmarkRequest(request, limits).status(), "skin_runs");
  request.clear_skin_runs();
  request.set_fit_points(limits.max_points + 1);
  ExpectFieldError(DecodeBenchmarkRequest(request, limits).status(), "fit_points");
}

TEST(QuantizeTest, RoundTripsWithinHalfAStep) {
  const double step = kDefaultQuantizationStepM;
  const std::vector<float> xyz = {0.1f, 1.9f, -0.3f, -0.7f, 0.0f, 0.25f, 0.6f, 0.9f, 0.0f};
  std::string out(xyz.size() * 2, '\0');
  Eigen::Vector3f origin;
  EXPECT_EQ(QuantizeInt16(xyz.data(), 3, step, out.data(), &origin), 0u);
  EXPECT_NEAR(origin.x(), -0.05f, 1e-6);  // centre of the bounding box
  EXPECT_NEAR(origin.y(), 0.95f, 1e-6);
  for (size_t i = 0; i < xyz.size(); ++i) {
    int16_t q;
    std::memcpy(&q, out.data() + 2 * i, 2);
    EXPECT_NEAR(origin[static_cast<int>(i % 3)] + q * step, xyz[i], 0.5 * step + 1e-6);
  }
}

TEST(QuantizeTest, VectorBlocksAndScalarTailAgreeWithTheDefinition) {
  const int n = 1003;  // 250 blocks of four vertices and a tail of three
  std::vector<float> xyz(3 * n);
  std::mt19937 rng(5);
  std::uniform_real_distribution<float> u(-1.5f, 1.5f);
  for (float& x : xyz) x = 0.2f + u(rng);
  xyz[3 * 1001 + 1] = 1.75f;  // the maximum of y lies in the tail
  std::string out(6 * n, '\0');
  Eigen::Vector3f origin;
  const double step = kDefaultQuantizationStepM;
  ASSERT_EQ(QuantizeInt16(xyz.data(), n, step, out.data(), &origin), 0u);
  for (int c = 0; c < 3; ++c) {
    float lo = xyz[c], hi = xyz[c];
    for (int i = 0; i < n; ++i) {
      lo = std::min(lo, xyz[3 * i + c]);
      hi = std::max(hi, xyz[3 * i + c]);
    }
    EXPECT_FLOAT_EQ(origin[c], 0.5f * (lo + hi)) << c;
  }
  for (int j = 0; j < 3 * n; ++j) {
    int16_t q;
    std::memcpy(&q, out.data() + 2 * j, 2);
    ASSERT_NEAR(origin[j % 3] + q * step, xyz[j], 0.5 * step + 1e-6) << j;
  }
  // A NaN neither moves the box nor passes as a value: it is clamped and counted.
  const Eigen::Vector3f clean_origin = origin;
  xyz[3 * 500 + 2] = std::numeric_limits<float>::quiet_NaN();
  xyz[3 * 1002 + 2] = std::numeric_limits<float>::quiet_NaN();
  EXPECT_EQ(QuantizeInt16(xyz.data(), n, step, out.data(), &origin), 2u);
  EXPECT_TRUE(origin.isApprox(clean_origin, 1e-3f)) << origin.transpose();
}

TEST(QuantizeTest, CountsClampedCoordinates) {
  const std::vector<float> xyz = {-2.0f, 0, 0, 2.0f, 0, 0};  // 4 m apart: ±2 m from the centre
  std::string out(xyz.size() * 2, '\0');
  Eigen::Vector3f origin;
  EXPECT_EQ(QuantizeInt16(xyz.data(), 2, kDefaultQuantizationStepM, out.data(), &origin), 2u);
  int16_t q;
  std::memcpy(&q, out.data(), 2);
  EXPECT_EQ(q, -32767);
}

TEST_F(ConversionsTest, VerticesRoundTripThroughPackedFloats) {
  Vertices v(2, 3);
  v << 1, 2, 3, -4.5, 0.25, 1e-3;
  v1::Mesh mesh;
  EncodeVertices(v, &mesh);
  EXPECT_EQ(mesh.num_vertices(), 2u);
  EXPECT_EQ(mesh.xyz().size(), 24u);
  absl::StatusOr<Vertices> back = client::UnpackMesh(mesh);
  ASSERT_TRUE(back.ok());
  EXPECT_TRUE(back->isApprox(v, 1e-6));
  mesh.set_num_vertices(3);
  EXPECT_FALSE(client::UnpackMesh(mesh).ok());
}

TEST_F(ConversionsTest, ModelInfoDescribesTheModel) {
  v1::GetModelInfoResponse info;
  ServerOptions options;
  options.model_digest = "digest";
  EncodeModelInfo(*model_, options, &info);
  EXPECT_EQ(info.num_vertices(), static_cast<uint32_t>(model_->num_vertices()));
  EXPECT_EQ(info.triangles_size(), 3 * model_->num_faces());
  EXPECT_EQ(info.parts_size(), model_->num_parts());
  EXPECT_EQ(info.parts(0).parent(), -1);
  EXPECT_EQ(info.joints_xyz().size(), 12u * model_->num_parts());
  EXPECT_EQ(info.shape_stddev_size(), model_->num_shape_components());
  EXPECT_EQ(info.template_mesh().num_vertices(), info.num_vertices());
  EXPECT_EQ(info.model_digest(), "digest");
  EXPECT_EQ(info.limits().max_points(), static_cast<uint32_t>(options.max_points));
  absl::StatusOr<Faces> faces = client::FacesFromInfo(info);
  ASSERT_TRUE(faces.ok()) << faces.status();
  EXPECT_EQ(*faces, model_->body().faces);
}

TEST(GrpcStatusTest, CodesAndMessagesSurviveTheBoundary) {
  const absl::Status s = absl::InvalidArgumentError("scan.xyz: is empty");
  const grpc::Status g = ToGrpcStatus(s);
  EXPECT_EQ(g.error_code(), grpc::StatusCode::INVALID_ARGUMENT);
  EXPECT_EQ(g.error_message(), "scan.xyz: is empty");
  EXPECT_EQ(FromGrpcStatus(g), s);
  EXPECT_TRUE(ToGrpcStatus(absl::OkStatus()).ok());
}

TEST(GrpcStatusTest, GuardedCallTurnsExceptionsIntoStatuses) {
  EXPECT_EQ(GuardedCall([]() -> absl::Status { throw std::bad_alloc(); }).code(),
            absl::StatusCode::kResourceExhausted);
  EXPECT_EQ(GuardedCall([]() -> absl::Status { throw std::runtime_error("x"); }).code(),
            absl::StatusCode::kInternal);
  EXPECT_EQ(GuardedCall([]() -> absl::Status { throw 3; }).code(), absl::StatusCode::kInternal);
  EXPECT_TRUE(GuardedCall([] { return absl::OkStatus(); }).ok());
}

}  // namespace
}  // namespace symscape::server
