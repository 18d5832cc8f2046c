// A thin synchronous client of symscape.v1.BodyModelService, plus the array conversions the
// command-line tool needs. Errors are the server's gRPC status as absl::Status (same code).
#ifndef SYMSCAPE_CLIENT_BODY_MODEL_CLIENT_H_
#define SYMSCAPE_CLIENT_BODY_MODEL_CLIENT_H_

#include <functional>
#include <memory>
#include <string>

#include <grpcpp/grpcpp.h>

#include "absl/status/status.h"
#include "absl/status/statusor.h"
#include "grpc/health/v1/health.grpc.pb.h"
#include "symscape/types.h"
#include "symscape/v1/body_model_service.grpc.pb.h"

namespace symscape::client {

// Same code and message (absl and gRPC codes both follow google.rpc.Code).
absl::Status FromGrpcStatus(const grpc::Status& status);

// Sets `timeout_s` (> 0; otherwise no deadline) on `context`.
void SetTimeout(grpc::ClientContext* context, double timeout_s);

class BodyModelClient {
 public:
  explicit BodyModelClient(std::shared_ptr<grpc::Channel> channel);

  // grpc.health.v1.Health/Check for `service` ("" = the whole server).
  absl::StatusOr<grpc::health::v1::HealthCheckResponse::ServingStatus> Health(
      const std::string& service, double timeout_s);
  absl::StatusOr<v1::GetModelInfoResponse> GetModelInfo(double timeout_s);
  absl::StatusOr<v1::FitResponse> Fit(const v1::FitRequest& request, double timeout_s);
  // FitStream: `on_progress` (may be empty) sees every progress message; returns the result.
  absl::StatusOr<v1::FitResponse> FitStream(
      const v1::FitRequest& request, double timeout_s,
      const std::function<void(const v1::FitProgress&)>& on_progress);
  absl::StatusOr<v1::SynthesizeResponse> Synthesize(const v1::SynthesizeRequest& request,
                                                    double timeout_s);
  absl::StatusOr<v1::BenchmarkResponse> Benchmark(const v1::BenchmarkRequest& request,
                                                  double timeout_s);

  v1::BodyModelService::Stub& stub() { return *stub_; }
  const std::shared_ptr<grpc::Channel>& channel() const { return channel_; }

 private:
  std::shared_ptr<grpc::Channel> channel_;
  std::unique_ptr<v1::BodyModelService::Stub> stub_;
  std::unique_ptr<grpc::health::v1::Health::Stub> health_;
};

// Rows of `points` as packed little-endian float32 xyz.
void PackPoints(const Vertices& points, std::string* bytes);
// A packed float32 mesh back to rows; InvalidArgument when sizes disagree.
absl::StatusOr<Vertices> UnpackMesh(const v1::Mesh& mesh);
// Triangles of GetModelInfo as a Faces matrix; InvalidArgument for a bad count or index.
absl::StatusOr<Faces> FacesFromInfo(const v1::GetModelInfoResponse& info);
// Posed vertices of one Animate frame (float32 or int16 with `step_m`), metres.
absl::StatusOr<Vertices> DecodeFrame(const v1::AnimateFrameResult& frame,
                                     v1::VertexEncoding encoding, double step_m, int num_vertices);

}  // namespace symscape::client

#endif  // SYMSCAPE_CLIENT_BODY_MODEL_CLIENT_H_
