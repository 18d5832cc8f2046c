#include "client/body_model_client.h"

#include <chrono>
#include <cstring>

#include "absl/strings/str_cat.h"

namespace symscape::client {

static_assert(__BYTE_ORDER__ == __ORDER_LITTLE_ENDIAN__,
              "packed arrays assume a little-endian host");

absl::Status FromGrpcStatus(const grpc::Status& status) {
  if (status.ok()) return absl::OkStatus();
  return absl::Status(static_cast<absl::StatusCode>(status.error_code()), status.error_message());
}

void SetTimeout(grpc::ClientContext* context, double timeout_s) {
  if (timeout_s > 0) {
    context->set_deadline(std::chrono::system_clock::now() +
                          std::chrono::microseconds(static_cast<int64_t>(timeout_s * 1e6)));
  }
}

namespace {

// One unary call of `method` on `stub` under the timeout: the response, or the call's status.
template <typename Stub, typename Request, typename Response>
absl::StatusOr<Response> CallUnary(Stub& stub,
                                   grpc::Status (Stub::*method)(grpc::ClientContext*,
                                                                const Request&, Response*),
                                   const Request& request, double timeout_s) {
  grpc::ClientContext context;
  SetTimeout(&context, timeout_s);
  Response response;
  const grpc::Status status = (stub.*method)(&context, request, &response);
  if (!status.ok()) return FromGrpcStatus(status);
  return response;
}

}  // namespace

BodyModelClient::BodyModelClient(std::shared_ptr<grpc::Channel> channel)
    : channel_(std::move(channel)),
      stub_(v1::BodyModelService::NewStub(channel_)),
      health_(grpc::health::v1::Health::NewStub(channel_)) {}

absl::StatusOr<grpc::health::v1::HealthCheckResponse::ServingStatus> BodyModelClient::Health(
    const std::string& service, double timeout_s) {
  grpc::health::v1::HealthCheckRequest request;
  request.set_service(service);
  const absl::StatusOr<grpc::health::v1::HealthCheckResponse> response =
      CallUnary(*health_, &grpc::health::v1::Health::Stub::Check, request, timeout_s);
  if (!response.ok()) return response.status();
  return response->status();
}

absl::StatusOr<v1::GetModelInfoResponse> BodyModelClient::GetModelInfo(double timeout_s) {
  return CallUnary(*stub_, &v1::BodyModelService::Stub::GetModelInfo, v1::GetModelInfoRequest(),
                   timeout_s);
}

absl::StatusOr<v1::FitResponse> BodyModelClient::Fit(const v1::FitRequest& request,
                                                     double timeout_s) {
  return CallUnary(*stub_, &v1::BodyModelService::Stub::Fit, request, timeout_s);
}

absl::StatusOr<v1::FitResponse> BodyModelClient::FitStream(
    const v1::FitRequest& request, double timeout_s,
    const std::function<void(const v1::FitProgress&)>& on_progress) {
  grpc::ClientContext context;
  SetTimeout(&context, timeout_s);
  std::unique_ptr<grpc::ClientReader<v1::FitStreamResponse>> reader =
      stub_->FitStream(&context, request);
  v1::FitStreamResponse message;
  v1::FitResponse result;
  bool have_result = false;
  while (reader->Read(&message)) {
    if (message.has_progress()) {
      if (on_progress) on_progress(message.progress());
    } else if (message.has_result()) {
      result = std::move(*message.mutable_result());
      have_result = true;
    }
  }
  const grpc::Status status = reader->Finish();
  if (!status.ok()) return FromGrpcStatus(status);
  if (!have_result) return absl::InternalError("FitStream ended without a result");
  return result;
}

absl::StatusOr<v1::SynthesizeResponse> BodyModelClient::Synthesize(
    const v1::SynthesizeRequest& request, double timeout_s) {
  return CallUnary(*stub_, &v1::BodyModelService::Stub::Synthesize, request, timeout_s);
}

absl::StatusOr<v1::BenchmarkResponse> BodyModelClient::Benchmark(
    const v1::BenchmarkRequest& request, double timeout_s) {
  return CallUnary(*stub_, &v1::BodyModelService::Stub::Benchmark, request, timeout_s);
}

void PackPoints(const Vertices& points, std::string* bytes) {
  const Eigen::Index n = points.rows();
  bytes->resize(static_cast<size_t>(n) * 12);
  char* p = bytes->data();
  for (Eigen::Index i = 0; i < n; ++i) {
    const float v[3] = {static_cast<float>(points(i, 0)), static_cast<float>(points(i, 1)),
                        static_cast<float>(points(i, 2))};
    std::memcpy(p + 12 * i, v, 12);
  }
}

absl::StatusOr<Vertices> UnpackMesh(const v1::Mesh& mesh) {
  const size_t n = mesh.num_vertices();
  if (mesh.xyz().size() != 12 * n) {
    return absl::InvalidArgumentError(
        absl::StrCat("mesh: ", mesh.xyz().size(), " bytes for ", n, " vertices"));
  }
  Vertices v(static_cast<Eigen::Index>(n), 3);
  const char* p = mesh.xyz().data();
  for (size_t i = 0; i < n; ++i) {
    float f[3];
    std::memcpy(f, p + 12 * i, 12);
    for (int c = 0; c < 3; ++c) v(static_cast<Eigen::Index>(i), c) = f[c];
  }
  return v;
}

absl::StatusOr<Faces> FacesFromInfo(const v1::GetModelInfoResponse& info) {
  const int n = info.triangles_size();
  if (n % 3 != 0 || static_cast<uint32_t>(n / 3) != info.num_faces()) {
    return absl::InvalidArgumentError(
        absl::StrCat("model info: ", n, " triangle indices for ", info.num_faces(), " faces"));
  }
  Faces faces(n / 3, 3);
  for (int i = 0; i < n; ++i) {
    const uint32_t index = info.triangles(i);
    if (index >= info.num_vertices()) {
      return absl::InvalidArgumentError(
          absl::StrCat("model info: triangle index ", index, " out of range"));
    }
    faces(i / 3, i % 3) = static_cast<int>(index);
  }
  return faces;
}

absl::StatusOr<Vertices> DecodeFrame(const v1::AnimateFrameResult& frame,
                                     v1::VertexEncoding encoding, double step_m, int num_vertices) {
  const std::string& bytes = frame.vertices();
  const size_t n = static_cast<size_t>(num_vertices);
  Vertices v(num_vertices, 3);
  if (encoding == v1::VERTEX_ENCODING_INT16) {
    if (bytes.size() != 6 * n) {
      return absl::InvalidArgumentError(absl::StrCat("frame ", frame.frame_id(), ": ", bytes.size(),
                                                     " bytes for ", n, " int16 vertices"));
    }
    const double origin[3] = {frame.origin().x(), frame.origin().y(), frame.origin().z()};
    for (size_t i = 0; i < n; ++i) {
      int16_t q[3];
      std::memcpy(q, bytes.data() + 6 * i, 6);
      for (int c = 0; c < 3; ++c) {
        v(static_cast<Eigen::Index>(i), c) = origin[c] + step_m * q[c];
      }
    }
    return v;
  }
  if (bytes.size() != 12 * n) {
    return absl::InvalidArgumentError(absl::StrCat("frame ", frame.frame_id(), ": ", bytes.size(),
                                                   " bytes for ", n, " float32 vertices"));
  }
  for (size_t i = 0; i < n; ++i) {
    float f[3];
    std::memcpy(f, bytes.data() + 12 * i, 12);
    for (int c = 0; c < 3; ++c) v(static_cast<Eigen::Index>(i), c) = f[c];
  }
  return v;
}

}  // namespace symscape::client
