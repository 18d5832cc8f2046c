// BodyModelService over in-process channels and loopback ports: happy paths, bad input, queue,
// cancellation, deadlines, streams, shutdown and health.
#include <array>
#include <chrono>
#include <cstring>
#include <functional>
#include <future>
#include <thread>

#include <gmock/gmock.h>
#include <grpcpp/generic/generic_stub.h>
#include <gtest/gtest.h>

#include "client/body_model_client.h"
#include "client/channel.h"
#include "grpc/health/v1/health.grpc.pb.h"
#include "server/body_model_service.h"
#include "server/server.h"
#include "server_process.h"
#include "test_server.h"

namespace symscape::server {
namespace {

using ::testing::HasSubstr;
using ::testing::StartsWith;
using HealthStatus = grpc::health::v1::HealthCheckResponse;

struct Harness {
  std::unique_ptr<Server> server;
  std::shared_ptr<grpc::Channel> channel;
  std::unique_ptr<v1::BodyModelService::Stub> stub;
};

Harness StartServer(const ServerOptions& options, FitFunction fit = nullptr) {
  Harness h;
  absl::StatusOr<std::unique_ptr<Server>> server = Server::Start(ToyModel(), options, fit);
  EXPECT_TRUE(server.ok()) << server.status();
  if (!server.ok()) return h;
  h.server = std::move(*server);
  if (options.listen_address.empty()) {
    grpc::ChannelArguments args;
    args.SetMaxReceiveMessageSize(64 << 20);
    args.SetMaxSendMessageSize(64 << 20);
    h.channel = h.server->InProcessChannel(args);
  } else {
    client::ChannelConfig config;
    config.server = "127.0.0.1:" + std::to_string(h.server->port());
    config.lb_health_check = false;
    absl::StatusOr<std::shared_ptr<grpc::Channel>> channel = client::MakeChannel(config);
    EXPECT_TRUE(channel.ok());
    h.channel = *channel;
  }
  h.stub = v1::BodyModelService::NewStub(h.channel);
  return h;
}

void SetDeadline(grpc::ClientContext* context, std::chrono::milliseconds ms) {
  context->set_deadline(std::chrono::system_clock::now() + ms);
}

void ExpectStatus(const grpc::Status& status, grpc::StatusCode code, const std::string& prefix) {
  EXPECT_EQ(status.error_code(), code) << status.error_message();
  EXPECT_THAT(status.error_message(), StartsWith(prefix));
}

// ---------------------------------------------------------------------------------------------
// Happy paths, in-process and over loopback.

class ServiceTest : public ::testing::TestWithParam<bool> {  // param: loopback port
 protected:
  void SetUp() override {
    ASSERT_NE(ToyModel(), nullptr);
    h_ = StartServer(TestOptions(GetParam() ? "127.0.0.1:0" : ""));
    ASSERT_NE(h_.server, nullptr);
    model_ = ToyModel();
  }
  Harness h_;
  std::shared_ptr<const BodyModel> model_;
};

TEST_P(ServiceTest, GetModelInfoDescribesTheToyModel) {
  grpc::ClientContext context;
  v1::GetModelInfoResponse info;
  ASSERT_TRUE(h_.stub->GetModelInfo(&context, v1::GetModelInfoRequest(), &info).ok());
  EXPECT_EQ(info.variant(), "symmetric");
  EXPECT_EQ(info.num_vertices(), static_cast<uint32_t>(model_->num_vertices()));
  EXPECT_EQ(info.num_faces(), static_cast<uint32_t>(model_->num_faces()));
  EXPECT_EQ(info.num_shape_components(), 4u);
  ASSERT_EQ(info.parts_size(), model_->num_parts());
  EXPECT_EQ(info.parts(0).name(), "pelvis");
  EXPECT_EQ(info.triangles_size(), 3 * model_->num_faces());
  EXPECT_EQ(info.limits().workers(), 2u);
  EXPECT_EQ(info.limits().max_points(), 50000u);
  // Every response names its request id for the log.
  EXPECT_EQ(context.GetServerTrailingMetadata().count("symscape-request-id"), 1u);
}

TEST_P(ServiceTest, SynthesizeReturnsTheModelsMesh) {
  v1::SynthesizeRequest request;
  request.mutable_shape()->add_coefficients(0.3 * std::sqrt(model_->data().shape_variances[0]));
  for (int b = 0; b < model_->num_parts(); ++b) {
    request.mutable_pose()->add_rotations(b == 6 ? 0.4 : 0.0);
    request.mutable_pose()->add_rotations(0.0);
    request.mutable_pose()->add_rotations(b == 12 ? -0.3 : 0.0);
  }
  request.mutable_pose()->mutable_translation()->set_z(0.5);
  grpc::ClientContext context;
  v1::SynthesizeResponse response;
  const grpc::Status status = h_.stub->Synthesize(&context, request, &response);
  ASSERT_TRUE(status.ok()) << status.error_message();

  ShapeParams shape;
  shape.coefficients = Eigen::VectorXd::Constant(1, request.shape().coefficients(0));
  Pose pose = Pose::Rest(model_->num_parts());
  pose.rotations[6].x() = 0.4;
  pose.rotations[12].z() = -0.3;
  pose.translation.z() = 0.5;
  absl::StatusOr<Vertices> expected = model_->Synthesize(shape, pose);
  ASSERT_TRUE(expected.ok());
  absl::StatusOr<Vertices> got = client::UnpackMesh(response.mesh());
  ASSERT_TRUE(got.ok()) << got.status();
  ASSERT_EQ(got->rows(), expected->rows());
  EXPECT_LT((*got - *expected).cwiseAbs().maxCoeff(), 1e-5);
  EXPECT_GE(response.timing().compute_ms(), 0.0);
}

TEST_P(ServiceTest, FitRecoversTheBody) {
  const v1::FitRequest request = ToyFitRequest(3000, 11);
  grpc::ClientContext context;
  SetDeadline(&context, std::chrono::seconds(120));
  v1::FitResponse response;
  const grpc::Status status = h_.stub->Fit(&context, request, &response);
  ASSERT_TRUE(status.ok()) << status.error_message();
  EXPECT_EQ(response.mesh().num_vertices(), static_cast<uint32_t>(model_->num_vertices()));
  EXPECT_EQ(response.neutral().num_vertices(), static_cast<uint32_t>(model_->num_vertices()));
  EXPECT_EQ(response.pose().rotations_size(), 3 * model_->num_parts());
  EXPECT_NE(response.summary().termination(), v1::TERMINATION_UNSPECIFIED);
  EXPECT_NE(response.summary().termination(), v1::TERMINATION_CANCELLED);
  EXPECT_EQ(response.summary().units_used(), v1::UNITS_METRES);
  // A noiseless-ish toy scan of the model itself: the fit lands on it (centimetre scale).
  EXPECT_GE(response.summary().scan_to_model().mean_mm(), 0.0);
  EXPECT_LT(response.summary().scan_to_model().mean_mm(), 20.0);
  EXPECT_GE(response.timing().compute_ms(), 0.0);
  EXPECT_GE(response.timing().queue_ms(), 0.0);
}

TEST_P(ServiceTest, FitStreamReportsProgressThenTheResult) {
  const v1::FitRequest request = ToyFitRequest(2000, 12);
  grpc::ClientContext context;
  SetDeadline(&context, std::chrono::seconds(120));
  auto reader = h_.stub->FitStream(&context, request);
  v1::FitStreamResponse message;
  int progress = 0, results = 0;
  bool result_last = false;
  while (reader->Read(&message)) {
    if (message.has_progress()) {
      ++progress;
      result_last = false;
      EXPECT_FALSE(message.progress().stage().empty());
    } else if (message.has_result()) {
      ++results;
      result_last = true;
      EXPECT_EQ(message.result().mesh().num_vertices(),
                static_cast<uint32_t>(model_->num_vertices()));
    }
  }
  const grpc::Status status = reader->Finish();
  ASSERT_TRUE(status.ok()) << status.error_message();
  EXPECT_EQ(results, 1);
  EXPECT_TRUE(result_last);
  EXPECT_GE(progress, 1);  // the first report always goes out
}

TEST_P(ServiceTest, BenchmarkTimesEveryOperation) {
  v1::BenchmarkRequest request;
  request.set_synthesize_runs(3);
  request.set_rig_runs(2);
  request.set_skin_runs(50);
  request.set_fit_runs(1);
  request.set_fit_points(800);
  grpc::ClientContext context;
  SetDeadline(&context, std::chrono::seconds(120));
  v1::BenchmarkResponse response;
  const grpc::Status status = h_.stub->Benchmark(&context, request, &response);
  ASSERT_TRUE(status.ok()) << status.error_message();
  EXPECT_EQ(response.synthesize().count(), 3);
  EXPECT_EQ(response.make_rig().count(), 2);
  EXPECT_EQ(response.skin().count(), 50);
  EXPECT_EQ(response.fit().count(), 1);
  EXPECT_LE(response.skin().p50_ms(), response.skin().p99_ms());
  EXPECT_LE(response.skin().p99_ms(), response.skin().max_ms());
  EXPECT_GT(response.fit().max_ms(), 0.0);
  EXPECT_EQ(response.num_vertices(), static_cast<uint32_t>(model_->num_vertices()));
}

// Drives one Animate stream: start, `frames` poses, checking every answer against BodyModel::Skin.
void AnimateAndCheck(v1::BodyModelService::Stub* stub, const BodyModel& model,
                     v1::VertexEncoding encoding, int frames) {
  grpc::ClientContext context;
  SetDeadline(&context, std::chrono::seconds(120));
  auto stream = stub->Animate(&context);
  v1::AnimateRequest request;
  request.mutable_start()->mutable_shape()->add_coefficients(
      0.5 * std::sqrt(model.data().shape_variances[1]));
  request.mutable_start()->set_encoding(encoding);
  ASSERT_TRUE(stream->Write(request));
  v1::AnimateResponse response;
  ASSERT_TRUE(stream->Read(&response));
  ASSERT_TRUE(response.has_ready());
  const v1::AnimateReady ready = response.ready();
  ASSERT_EQ(ready.num_vertices(), static_cast<uint32_t>(model.num_vertices()));
  EXPECT_EQ(ready.encoding(), encoding);

  ShapeParams shape;
  shape.coefficients = Eigen::VectorXd::Constant(1, request.start().shape().coefficients(0));
  absl::StatusOr<SkinningRig> rig = model.MakeRig(shape);
  ASSERT_TRUE(rig.ok());
  std::vector<float> expected(static_cast<size_t>(3 * model.num_vertices()));

  // The writer runs ahead of the reader (the server bounds what it buffers).
  std::thread writer([&] {
    v1::AnimateRequest frame;
    for (int i = 0; i < frames; ++i) {
      frame.mutable_frame()->set_frame_id(static_cast<uint64_t>(1000 + i));
      v1::Pose* pose = frame.mutable_frame()->mutable_pose();
      pose->clear_rotations();
      for (int b = 0; b < model.num_parts(); ++b) {
        pose->add_rotations(0.3 * std::sin(0.01 * i + b));
        pose->add_rotations(0.0);
        pose->add_rotations(0.2 * std::cos(0.02 * i));
      }
      if (!stream->Write(frame)) break;
    }
    stream->WritesDone();
  });
  int received = 0;
  Pose pose = Pose::Rest(model.num_parts());
  while (stream->Read(&response)) {
    ASSERT_TRUE(response.has_frame());
    const v1::AnimateFrameResult& frame = response.frame();
    ASSERT_EQ(frame.frame_id(), static_cast<uint64_t>(1000 + received));  // in order
    EXPECT_GT(frame.server_time_ns(), 0);
    if (received % 97 == 0) {  // spot-check the vertices against the library
      for (int b = 0; b < model.num_parts(); ++b) {
        pose.rotations[static_cast<size_t>(b)] = Eigen::Vector3d(
            0.3 * std::sin(0.01 * received + b), 0.0, 0.2 * std::cos(0.02 * received));
      }
      model.Skin(*rig, pose, expected.data());
      absl::StatusOr<Vertices> got = client::DecodeFrame(
          frame, ready.encoding(), ready.quantization_step_m(), model.num_vertices());
      ASSERT_TRUE(got.ok()) << got.status();
      const double tolerance =
          encoding == v1::VERTEX_ENCODING_INT16 ? 0.5 * ready.quantization_step_m() + 1e-6 : 0.0;
      double worst = 0;
      for (int v = 0; v < model.num_vertices(); ++v) {
        for (int c = 0; c < 3; ++c) {
          worst =
              std::max(worst, std::abs((*got)(v, c) - expected[static_cast<size_t>(3 * v + c)]));
        }
      }
      EXPECT_LE(worst, tolerance) << "frame " << received;
      if (encoding == v1::VERTEX_ENCODING_INT16) {
        EXPECT_EQ(frame.clamped(), 0u);
      }
    }
    ++received;
  }
  writer.join();
  const grpc::Status status = stream->Finish();
  ASSERT_TRUE(status.ok()) << status.error_message();
  EXPECT_EQ(received, frames);
}

TEST_P(ServiceTest, AnimateThousandsOfFloat32Frames) {
  AnimateAndCheck(h_.stub.get(), *model_, v1::VERTEX_ENCODING_FLOAT32, 3000);
}

TEST_P(ServiceTest, AnimateThousandsOfInt16Frames) {
  AnimateAndCheck(h_.stub.get(), *model_, v1::VERTEX_ENCODING_INT16, 3000);
}

INSTANTIATE_TEST_SUITE_P(InProcessAndLoopback, ServiceTest, ::testing::Bool(),
                         [](const ::testing::TestParamInfo<bool>& param_info) {
                           return param_info.param ? "Loopback" : "InProcess";
                         });

// ---------------------------------------------------------------------------------------------
// Bad input: each class gets INVALID_ARGUMENT naming the field.

class BadInputTest : public ::testing::Test {
 protected:
  void SetUp() override {
    ASSERT_NE(ToyModel(), nullptr);
    h_ = StartServer(TestOptions());
    ASSERT_NE(h_.server, nullptr);
  }
  grpc::Status Fit(const v1::FitRequest& request) {
    grpc::ClientContext context;
    v1::FitResponse response;
    return h_.stub->Fit(&context, request, &response);
  }
  grpc::Status Synthesize(const v1::SynthesizeRequest& request) {
    grpc::ClientContext context;
    v1::SynthesizeResponse response;
    return h_.stub->Synthesize(&context, request, &response);
  }
  // Sends `messages` on an Animate stream (without reading ahead) and returns its status.
  grpc::Status Animate(const std::vector<v1::AnimateRequest>& messages) {
    grpc::ClientContext context;
    SetDeadline(&context, std::chrono::seconds(30));
    auto stream = h_.stub->Animate(&context);
    std::thread writer([&] {
      for (const v1::AnimateRequest& m : messages) {
        if (!stream->Write(m)) break;
      }
      stream->WritesDone();
    });
    v1::AnimateResponse response;
    while (stream->Read(&response)) {
    }
    writer.join();
    return stream->Finish();
  }
  Harness h_;
};

TEST_F(BadInputTest, FitScanProblemsNameTheField) {
  v1::FitRequest request;
  ExpectStatus(Fit(request), grpc::StatusCode::INVALID_ARGUMENT, "scan.xyz");
  request.mutable_scan()->set_xyz(std::string(25, '\0'));
  ExpectStatus(Fit(request), grpc::StatusCode::INVALID_ARGUMENT, "scan.xyz");
  request.mutable_scan()->set_xyz(std::string(12 * 50001, '\0'));  // over --max-points
  ExpectStatus(Fit(request), grpc::StatusCode::INVALID_ARGUMENT, "scan.xyz");
  float nan_point[3] = {0, std::numeric_limits<float>::quiet_NaN(), 0};
  std::string xyz(12 * 10, '\0');
  std::memcpy(xyz.data() + 12 * 4, nan_point, 12);
  request.mutable_scan()->set_xyz(xyz);
  const grpc::Status nan_status = Fit(request);
  ExpectStatus(nan_status, grpc::StatusCode::INVALID_ARGUMENT, "scan.xyz");
  EXPECT_THAT(nan_status.error_message(), HasSubstr("point 4"));
  request = ToyFitRequest(200, 3);
  request.mutable_scan()->set_normals(std::string(12, '\0'));
  ExpectStatus(Fit(request), grpc::StatusCode::INVALID_ARGUMENT, "scan.normals");
}

TEST_F(BadInputTest, DegenerateCloudsAreRejectedNotCrashedOn) {
  // Valid encodings of clouds no body could produce: the library's checks answer, the server
  // stays up.
  auto cloud = [](int n, const std::function<std::array<float, 3>(int)>& point) {
    v1::FitRequest request;
    std::string xyz(12 * static_cast<size_t>(n), '\0');
    for (int i = 0; i < n; ++i) std::memcpy(xyz.data() + 12 * i, point(i).data(), 12);
    request.mutable_scan()->set_xyz(xyz);
    return request;
  };
  const std::vector<v1::FitRequest> requests = {
      cloud(1,
            [](int) {
              return std::array<float, 3>{0, 1, 0};
            }),
      cloud(500,
            [](int) {
              return std::array<float, 3>{0.1f, 1, 0.2f};
            }),  // one point
      cloud(500,
            [](int i) {
              return std::array<float, 3>{0.001f * i, 0, 0};
            }),  // a line
      cloud(500,
            [](int i) {
              return std::array<float, 3>{1e30f, -1e30f, 1e29f * i};
            }),
  };
  for (const v1::FitRequest& request : requests) {
    const grpc::Status status = Fit(request);
    EXPECT_FALSE(status.ok());
    EXPECT_EQ(status.error_code(), grpc::StatusCode::INVALID_ARGUMENT) << status.error_message();
  }
  grpc::ClientContext context;
  v1::GetModelInfoResponse info;
  EXPECT_TRUE(h_.stub->GetModelInfo(&context, v1::GetModelInfoRequest(), &info).ok());
}

TEST_F(BadInputTest, FitOptionProblemsNameTheField) {
  v1::FitRequest request = ToyFitRequest(200, 3);
  request.mutable_options()->set_shape_components(5);  // the toy model has 4
  ExpectStatus(Fit(request), grpc::StatusCode::INVALID_ARGUMENT, "options.shape_components");
  request.mutable_options()->clear_shape_components();
  request.mutable_options()->set_max_iterations(-2);
  ExpectStatus(Fit(request), grpc::StatusCode::INVALID_ARGUMENT, "options.max_iterations");
  request.mutable_options()->clear_max_iterations();
  request.mutable_options()->set_time_limit_s(-1);
  ExpectStatus(Fit(request), grpc::StatusCode::INVALID_ARGUMENT, "options.time_limit_s");
  // The same validation guards FitStream.
  grpc::ClientContext context;
  auto reader = h_.stub->FitStream(&context, request);
  v1::FitStreamResponse message;
  EXPECT_FALSE(reader->Read(&message));
  ExpectStatus(reader->Finish(), grpc::StatusCode::INVALID_ARGUMENT, "options.time_limit_s");
}

TEST_F(BadInputTest, SynthesizeParameterProblemsNameTheField) {
  const int parts = ToyModel()->num_parts();
  v1::SynthesizeRequest request;
  for (int i = 0; i < 5; ++i) request.mutable_shape()->add_coefficients(0.0);
  ExpectStatus(Synthesize(request), grpc::StatusCode::INVALID_ARGUMENT, "shape.coefficients");
  request.mutable_shape()->clear_coefficients();
  request.mutable_shape()->add_asym_coefficients(0.1);  // the toy has no antisymmetric space
  ExpectStatus(Synthesize(request), grpc::StatusCode::INVALID_ARGUMENT, "shape.asym_coefficients");
  request.mutable_shape()->clear_asym_coefficients();
  for (int i = 0; i < 3 * parts + 1; ++i) request.mutable_pose()->add_rotations(0.0);
  const grpc::Status length = Synthesize(request);
  ExpectStatus(length, grpc::StatusCode::INVALID_ARGUMENT, "pose.rotations");
  EXPECT_THAT(length.error_message(), HasSubstr(std::to_string(3 * parts)));
  request.mutable_pose()->mutable_rotations()->RemoveLast();
  request.mutable_pose()->set_rotations(7, std::numeric_limits<double>::infinity());
  ExpectStatus(Synthesize(request), grpc::StatusCode::INVALID_ARGUMENT, "pose.rotations");
  request.mutable_pose()->set_rotations(7, 0.0);
  EXPECT_TRUE(Synthesize(request).ok());
}

TEST_F(BadInputTest, BenchmarkOutOfRangeRuns) {
  v1::BenchmarkRequest request;
  request.set_skin_runs(100001);
  grpc::ClientContext context;
  v1::BenchmarkResponse response;
  ExpectStatus(h_.stub->Benchmark(&context, request, &response), grpc::StatusCode::INVALID_ARGUMENT,
               "skin_runs");
}

TEST_F(BadInputTest, AnimateMustStartWithStart) {
  v1::AnimateRequest frame;
  frame.mutable_frame()->set_frame_id(1);
  ExpectStatus(Animate({frame}), grpc::StatusCode::INVALID_ARGUMENT, "start");
}

TEST_F(BadInputTest, AnimateRejectsASecondStartAndBadFrames) {
  v1::AnimateRequest start;
  start.mutable_start()->set_encoding(v1::VERTEX_ENCODING_INT16);
  v1::AnimateRequest good;
  good.mutable_frame()->set_frame_id(1);
  ExpectStatus(Animate({start, good, start}), grpc::StatusCode::INVALID_ARGUMENT, "frame");

  v1::AnimateRequest bad;
  bad.mutable_frame()->set_frame_id(77);
  bad.mutable_frame()->mutable_pose()->add_rotations(0.1);  // one value, not 3 per part
  const grpc::Status status = Animate({start, good, good, bad, good});
  ExpectStatus(status, grpc::StatusCode::INVALID_ARGUMENT, "frame.pose.rotations");
  EXPECT_THAT(status.error_message(), HasSubstr("frame_id 77"));

  v1::AnimateRequest bad_start;
  bad_start.mutable_start()->mutable_shape()->add_coefficients(std::nan(""));
  ExpectStatus(Animate({bad_start}), grpc::StatusCode::INVALID_ARGUMENT,
               "start.shape.coefficients");
  bad_start.mutable_start()->mutable_shape()->clear_coefficients();
  bad_start.mutable_start()->set_encoding(static_cast<v1::VertexEncoding>(3));
  ExpectStatus(Animate({bad_start}), grpc::StatusCode::INVALID_ARGUMENT, "start.encoding");
}

TEST_F(BadInputTest, AnimateWithoutFramesEndsOk) {
  v1::AnimateRequest start;
  start.mutable_start();
  EXPECT_TRUE(Animate({start}).ok());
  EXPECT_TRUE(Animate({}).ok());
}

TEST(MessageLimitTest, OversizedRequestIsResourceExhausted) {
  ServerOptions options = TestOptions("127.0.0.1:0");
  options.max_message_bytes = 1 << 20;
  options.max_points = 1000000;
  Harness h = StartServer(options);
  ASSERT_NE(h.server, nullptr);
  v1::FitRequest request;
  request.mutable_scan()->set_xyz(std::string(12 * 100000, '\0'));  // 1.2 MB > 1 MiB
  grpc::ClientContext context;
  v1::FitResponse response;
  const grpc::Status status = h.stub->Fit(&context, request, &response);
  EXPECT_EQ(status.error_code(), grpc::StatusCode::RESOURCE_EXHAUSTED) << status.error_message();
}

// ---------------------------------------------------------------------------------------------
// Scheduling: queue full, cancellation, deadlines.

struct AsyncFit {
  grpc::ClientContext context;
  v1::FitResponse response;
  std::promise<grpc::Status> done;
};

// Starts a Fit with the callback client API; the status arrives in `call->done`.
void StartAsyncFit(v1::BodyModelService::Stub* stub, const v1::FitRequest& request,
                   AsyncFit* call) {
  stub->async()->Fit(&call->context, &request, &call->response,
                     [call](grpc::Status s) { call->done.set_value(std::move(s)); });
}

// An in-process server with one worker and room for `queue_capacity` waiting calls, whose fits are
// `fit`'s (the real symscape::Fit when empty).
Harness StartOneWorker(FitFunction fit, int queue_capacity = TestOptions().queue_capacity) {
  ServerOptions options = TestOptions();
  options.workers = 1;
  options.queue_capacity = queue_capacity;
  return StartServer(options, std::move(fit));
}

TEST(SchedulingTest, FullQueueIsRefusedAtOnce) {
  ControlledFit fit;
  Harness h = StartOneWorker(fit.Function(), /*queue_capacity=*/1);
  ASSERT_NE(h.server, nullptr);
  const v1::FitRequest request = ToyFitRequest(500, 5);
  AsyncFit running, waiting;
  StartAsyncFit(h.stub.get(), request, &running);
  ASSERT_TRUE(WaitFor([&] { return fit.started() == 1; }));
  StartAsyncFit(h.stub.get(), request, &waiting);
  ASSERT_TRUE(WaitFor([&] { return h.server->service().queued_tasks() == 1; }));

  const auto t0 = std::chrono::steady_clock::now();
  grpc::ClientContext context;
  v1::FitResponse response;
  const grpc::Status refused = h.stub->Fit(&context, request, &response);
  const double refused_ms =
      std::chrono::duration<double, std::milli>(std::chrono::steady_clock::now() - t0).count();
  ExpectStatus(refused, grpc::StatusCode::RESOURCE_EXHAUSTED, "work queue is full");
  EXPECT_LT(refused_ms, 2000.0);  // not queued: the waiting fit never finishes on its own
  // Synthesize shares the pool.
  grpc::ClientContext synth_context;
  v1::SynthesizeResponse synth;
  EXPECT_EQ(h.stub->Synthesize(&synth_context, v1::SynthesizeRequest(), &synth).error_code(),
            grpc::StatusCode::RESOURCE_EXHAUSTED);

  fit.Release();
  auto first = running.done.get_future();
  auto second = waiting.done.get_future();
  EXPECT_TRUE(first.get().ok());
  EXPECT_TRUE(second.get().ok());
}

TEST(SchedulingTest, CancellationMidFitFreesTheWorker) {
  ControlledFit fit;
  Harness h = StartOneWorker(fit.Function(), /*queue_capacity=*/0);
  ASSERT_NE(h.server, nullptr);
  const v1::FitRequest request = ToyFitRequest(500, 5);
  AsyncFit call;
  StartAsyncFit(h.stub.get(), request, &call);
  ASSERT_TRUE(WaitFor([&] { return fit.started() == 1; }));
  EXPECT_EQ(h.server->service().busy_workers(), 1);
  call.context.TryCancel();
  EXPECT_EQ(call.done.get_future().get().error_code(), grpc::StatusCode::CANCELLED);
  ASSERT_TRUE(WaitFor([&] { return h.server->service().busy_workers() == 0; }));
  EXPECT_EQ(fit.stopped(), 1);  // the solver loop itself saw should_stop

  fit.Release();  // the freed worker serves the next fit
  grpc::ClientContext context;
  v1::FitResponse response;
  EXPECT_TRUE(h.stub->Fit(&context, request, &response).ok());
}

TEST(SchedulingTest, RealFitStopsSoonAfterCancellation) {
  Harness h = StartOneWorker(nullptr);  // the real symscape::Fit
  ASSERT_NE(h.server, nullptr);
  v1::FitRequest request = ToyFitRequest(20000, 8);
  request.mutable_options()->set_max_iterations(1000);
  request.mutable_options()->set_time_limit_s(600);
  AsyncFit call;
  StartAsyncFit(h.stub.get(), request, &call);
  ASSERT_TRUE(WaitFor([&] { return h.server->service().busy_workers() == 1; }));
  std::this_thread::sleep_for(std::chrono::milliseconds(150));  // well inside the solve
  const auto t0 = std::chrono::steady_clock::now();
  call.context.TryCancel();
  EXPECT_EQ(call.done.get_future().get().error_code(), grpc::StatusCode::CANCELLED);
  ASSERT_TRUE(
      WaitFor([&] { return h.server->service().busy_workers() == 0; }, std::chrono::seconds(10)));
  const double stop_ms =
      std::chrono::duration<double, std::milli>(std::chrono::steady_clock::now() - t0).count();
  std::printf("[ measure  ] real fit (20000 points) freed its worker %.0f ms after cancel\n",
              stop_ms);
  EXPECT_LT(stop_ms, 3000.0);  // one solver iteration on the toy, with slack for a loaded machine
}

TEST(SchedulingTest, FitStreamCancellationFreesTheWorker) {
  ControlledFit fit;
  Harness h = StartOneWorker(fit.Function());
  ASSERT_NE(h.server, nullptr);
  grpc::ClientContext context;
  auto reader = h.stub->FitStream(&context, ToyFitRequest(500, 5));
  ASSERT_TRUE(WaitFor([&] { return fit.started() == 1; }));
  context.TryCancel();
  v1::FitStreamResponse message;
  while (reader->Read(&message)) {
  }
  EXPECT_EQ(reader->Finish().error_code(), grpc::StatusCode::CANCELLED);
  ASSERT_TRUE(WaitFor([&] { return h.server->service().busy_workers() == 0; }));
  EXPECT_EQ(fit.stopped(), 1);
}

TEST(SchedulingTest, DeadlineStopsTheFitAndBoundsItsBudget) {
  ControlledFit fit;
  Harness h = StartOneWorker(fit.Function());
  ASSERT_NE(h.server, nullptr);
  grpc::ClientContext context;
  SetDeadline(&context, std::chrono::milliseconds(300));
  v1::FitResponse response;
  const auto t0 = std::chrono::steady_clock::now();
  const grpc::Status status = h.stub->Fit(&context, ToyFitRequest(500, 5), &response);
  EXPECT_EQ(status.error_code(), grpc::StatusCode::DEADLINE_EXCEEDED);
  EXPECT_LT(std::chrono::steady_clock::now() - t0, std::chrono::seconds(3));
  ASSERT_TRUE(WaitFor([&] { return h.server->service().busy_workers() == 0; }));
  EXPECT_EQ(fit.stopped(), 1);
  EXPECT_GT(fit.last_time_limit_s(), 0.0);
  EXPECT_LE(fit.last_time_limit_s(), 0.3);  // the solver's budget never outlives the call
}

TEST(SchedulingTest, ExpiredDeadlineOnARealFit) {
  Harness h = StartServer(TestOptions());
  ASSERT_NE(h.server, nullptr);
  grpc::ClientContext context;
  SetDeadline(&context, std::chrono::milliseconds(1));
  v1::FitResponse response;
  EXPECT_EQ(h.stub->Fit(&context, ToyFitRequest(5000, 9), &response).error_code(),
            grpc::StatusCode::DEADLINE_EXCEEDED);
  ASSERT_TRUE(
      WaitFor([&] { return h.server->service().busy_workers() == 0; }, std::chrono::seconds(30)));
}

// ---------------------------------------------------------------------------------------------
// Animate: a client that vanishes, and the stream limit.

TEST(AnimateLifetimeTest, ClientVanishingMidStreamReleasesTheStream) {
  Harness h = StartServer(TestOptions("127.0.0.1:0"));
  ASSERT_NE(h.server, nullptr);
  const std::shared_ptr<const BodyModel> model = ToyModel();
  for (int round = 0; round < 3; ++round) {
    auto context = std::make_unique<grpc::ClientContext>();
    auto stream = h.stub->Animate(context.get());
    v1::AnimateRequest start;
    start.mutable_start()->set_encoding(round % 2 ? v1::VERTEX_ENCODING_INT16
                                                  : v1::VERTEX_ENCODING_FLOAT32);
    ASSERT_TRUE(stream->Write(start));
    v1::AnimateResponse response;
    ASSERT_TRUE(stream->Read(&response));
    v1::AnimateRequest frame;
    frame.mutable_frame()->mutable_pose()->mutable_rotations()->Resize(3 * model->num_parts(), 0.1);
    // Many frames written, only some read: the server has answers in flight when we vanish.
    for (int i = 0; i < 200; ++i) {
      frame.mutable_frame()->set_frame_id(static_cast<uint64_t>(i));
      if (!stream->Write(frame)) break;
      if (i % 10 == 0) {
        ASSERT_TRUE(stream->Read(&response));
      }
    }
    EXPECT_EQ(h.server->service().open_streams(), 1);
    context->TryCancel();
    stream->Finish();
    ASSERT_TRUE(WaitFor([&] { return h.server->service().open_streams() == 0; }))
        << "round " << round;
  }
  // The server is still fine.
  grpc::ClientContext context;
  v1::GetModelInfoResponse info;
  EXPECT_TRUE(h.stub->GetModelInfo(&context, v1::GetModelInfoRequest(), &info).ok());
}

TEST(AnimateLifetimeTest, ChannelDroppedMidStreamReleasesTheStream) {
  Harness h = StartServer(TestOptions("127.0.0.1:0"));
  ASSERT_NE(h.server, nullptr);
  {
    // A channel of its own, destroyed with the stream open (like a killed process).
    grpc::ChannelArguments args;
    args.SetInt(GRPC_ARG_USE_LOCAL_SUBCHANNEL_POOL, 1);
    auto channel = grpc::CreateCustomChannel("127.0.0.1:" + std::to_string(h.server->port()),
                                             grpc::InsecureChannelCredentials(), args);
    auto stub = v1::BodyModelService::NewStub(channel);
    grpc::ClientContext context;
    auto stream = stub->Animate(&context);
    v1::AnimateRequest start;
    start.mutable_start();
    ASSERT_TRUE(stream->Write(start));
    v1::AnimateResponse response;
    ASSERT_TRUE(stream->Read(&response));
    v1::AnimateRequest frame;
    frame.mutable_frame()->set_frame_id(1);
    ASSERT_TRUE(stream->Write(frame));
    ASSERT_TRUE(WaitFor([&] { return h.server->service().open_streams() == 1; }));
    context.TryCancel();
  }
  EXPECT_TRUE(WaitFor([&] { return h.server->service().open_streams() == 0; }));
}

TEST(AnimateLifetimeTest, TooManyStreamsIsResourceExhausted) {
  ServerOptions options = TestOptions();
  options.max_streams = 2;
  Harness h = StartServer(options);
  ASSERT_NE(h.server, nullptr);
  std::vector<std::unique_ptr<grpc::ClientContext>> contexts;
  std::vector<std::unique_ptr<grpc::ClientReaderWriter<v1::AnimateRequest, v1::AnimateResponse>>>
      streams;
  for (int i = 0; i < 2; ++i) {
    contexts.push_back(std::make_unique<grpc::ClientContext>());
    streams.push_back(h.stub->Animate(contexts.back().get()));
    v1::AnimateRequest start;
    start.mutable_start();
    ASSERT_TRUE(streams.back()->Write(start));
    v1::AnimateResponse ready;
    ASSERT_TRUE(streams.back()->Read(&ready));
  }
  grpc::ClientContext context;
  auto third = h.stub->Animate(&context);
  v1::AnimateResponse response;
  EXPECT_FALSE(third->Read(&response));
  ExpectStatus(third->Finish(), grpc::StatusCode::RESOURCE_EXHAUSTED, "too many open");
  for (auto& s : streams) {
    s->WritesDone();
    EXPECT_TRUE(s->Finish().ok());
  }
  EXPECT_TRUE(WaitFor([&] { return h.server->service().open_streams() == 0; }));
}

// A stream's slot is free by the time its client has the final status, so a client that opens
// the next stream at once is admitted (the count used to drop only in OnDone, after the status).
TEST(AnimateLifetimeTest, SlotIsFreeWhenTheClientSeesTheStatus) {
  ServerOptions options = TestOptions();
  options.max_streams = 1;
  Harness h = StartServer(options);
  ASSERT_NE(h.server, nullptr);
  for (int i = 0; i < 40; ++i) {
    {  // a stream that ends normally
      grpc::ClientContext context;
      auto stream = h.stub->Animate(&context);
      v1::AnimateRequest start;
      start.mutable_start();
      ASSERT_TRUE(stream->Write(start)) << "round " << i;
      v1::AnimateResponse ready;
      ASSERT_TRUE(stream->Read(&ready)) << "round " << i;
      stream->WritesDone();
      ASSERT_TRUE(stream->Finish().ok()) << "round " << i;
    }
    {  // one refused by validation: its first message is a frame
      grpc::ClientContext context;
      auto stream = h.stub->Animate(&context);
      v1::AnimateRequest frame;
      frame.mutable_frame()->set_frame_id(1);
      stream->Write(frame);
      stream->WritesDone();
      v1::AnimateResponse response;
      EXPECT_FALSE(stream->Read(&response));
      ExpectStatus(stream->Finish(), grpc::StatusCode::INVALID_ARGUMENT, "start");
    }
  }
  EXPECT_TRUE(WaitFor([&] { return h.server->service().open_streams() == 0; }));
}

// ---------------------------------------------------------------------------------------------
// Health and graceful shutdown.

grpc::Status CheckHealth(grpc::Channel* channel, const std::string& service, HealthStatus* out) {
  auto stub = grpc::health::v1::Health::NewStub(
      std::shared_ptr<grpc::Channel>(channel, [](grpc::Channel*) {}));
  grpc::ClientContext context;
  SetDeadline(&context, std::chrono::seconds(5));
  grpc::health::v1::HealthCheckRequest request;
  request.set_service(service);
  return stub->Check(&context, request, out);
}

TEST(HealthTest, ServingOnceStartedAndNotServingWhenShuttingDown) {
  Harness h = StartServer(TestOptions("127.0.0.1:0"));
  ASSERT_NE(h.server, nullptr);
  HealthStatus health;
  ASSERT_TRUE(CheckHealth(h.channel.get(), "", &health).ok());
  EXPECT_EQ(health.status(), HealthStatus::SERVING);
  ASSERT_TRUE(CheckHealth(h.channel.get(), kServiceName, &health).ok());
  EXPECT_EQ(health.status(), HealthStatus::SERVING);
  EXPECT_EQ(CheckHealth(h.channel.get(), "no.such.Service", &health).error_code(),
            grpc::StatusCode::NOT_FOUND);

  // Watch sees the transition to NOT_SERVING when shutdown starts.
  auto stub = grpc::health::v1::Health::NewStub(h.channel);
  grpc::ClientContext watch_context;
  grpc::health::v1::HealthCheckRequest request;
  request.set_service(kServiceName);
  auto watch = stub->Watch(&watch_context, request);
  ASSERT_TRUE(watch->Read(&health));
  EXPECT_EQ(health.status(), HealthStatus::SERVING);
  std::thread stopper([&] { h.server->Shutdown(std::chrono::seconds(2)); });
  ASSERT_TRUE(watch->Read(&health));
  EXPECT_EQ(health.status(), HealthStatus::NOT_SERVING);
  watch_context.TryCancel();
  watch->Finish();
  stopper.join();
}

// Waits for the next event of `cq` and checks it is `tag`, completed successfully.
bool Await(grpc::CompletionQueue* cq, void* tag) {
  void* got = nullptr;
  bool ok = false;
  return cq->Next(&got, &ok) && got == tag && ok;
}

TEST(ReflectionTest, ListsTheServiceForGrpcurlStyleTools) {
  Harness h = StartServer(TestOptions("127.0.0.1:0"));
  ASSERT_NE(h.server, nullptr);
  // grpc.reflection.v1alpha.ServerReflectionInfo with a raw ServerReflectionRequest
  // {list_services: ""} (field 7, length-delimited): no generated reflection stubs needed.
  grpc::GenericStub stub(h.channel);
  grpc::CompletionQueue cq;
  grpc::ClientContext context;
  SetDeadline(&context, std::chrono::seconds(10));
  auto call = stub.PrepareCall(
      &context, "/grpc.reflection.v1alpha.ServerReflection/ServerReflectionInfo", &cq);
  int tags[5];
  call->StartCall(&tags[0]);
  ASSERT_TRUE(Await(&cq, &tags[0]));
  const char request_bytes[] = {0x3a, 0x00};
  grpc::Slice slice(request_bytes, sizeof(request_bytes));
  grpc::ByteBuffer request(&slice, 1);
  call->Write(request, &tags[1]);
  ASSERT_TRUE(Await(&cq, &tags[1]));
  grpc::ByteBuffer response;
  call->Read(&response, &tags[2]);
  ASSERT_TRUE(Await(&cq, &tags[2]));
  call->WritesDone(&tags[3]);
  ASSERT_TRUE(Await(&cq, &tags[3]));
  grpc::Status status;
  call->Finish(&status, &tags[4]);
  ASSERT_TRUE(Await(&cq, &tags[4]));
  EXPECT_TRUE(status.ok()) << status.error_message();
  std::vector<grpc::Slice> slices;
  ASSERT_TRUE(response.Dump(&slices).ok());
  std::string bytes;
  for (const grpc::Slice& s : slices)
    bytes.append(reinterpret_cast<const char*>(s.begin()), s.size());
  EXPECT_THAT(bytes, HasSubstr(kServiceName));
  EXPECT_THAT(bytes, HasSubstr("grpc.health.v1.Health"));
  cq.Shutdown();
  void* tag;
  bool ok;
  while (cq.Next(&tag, &ok)) {
  }
}

TEST(ShutdownTest, InFlightFitFinishesAndNewCallsAreRefused) {
  ControlledFit fit;
  ServerOptions options = TestOptions("127.0.0.1:0");
  Harness h = StartServer(options, fit.Function());
  ASSERT_NE(h.server, nullptr);
  const v1::FitRequest request = ToyFitRequest(1000, 21);
  AsyncFit in_flight;
  StartAsyncFit(h.stub.get(), request, &in_flight);
  ASSERT_TRUE(WaitFor([&] { return fit.started() == 1; }));

  // The grace window is far longer than the fit; the bound at the end shows Shutdown returned
  // when the fit was done, not at the window's end. A sanitizer slows the fit, so both scale.
  const double slowdown = SanitizerSlowdown();
  const auto t0 = std::chrono::steady_clock::now();
  std::thread stopper([&] { h.server->Shutdown(std::chrono::duration<double>(20 * slowdown)); });
  ASSERT_TRUE(WaitFor([&] { return h.server->service().draining(); }));
  // A call arriving now is refused (by the drain flag or by the closed listener).
  grpc::ClientContext late_context;
  SetDeadline(&late_context, std::chrono::seconds(5));
  v1::GetModelInfoResponse info;
  // UNAVAILABLE from the drain flag; CANCELLED when the call races gRPC's own shutdown of the
  // listener (the drain race noted in the README). Either way it is refused, never served.
  const grpc::StatusCode late =
      h.stub->GetModelInfo(&late_context, v1::GetModelInfoRequest(), &info).error_code();
  EXPECT_TRUE(late == grpc::StatusCode::UNAVAILABLE || late == grpc::StatusCode::CANCELLED)
      << "late call answered with code " << late;

  std::this_thread::sleep_for(std::chrono::milliseconds(100));
  fit.Release();  // the in-flight fit completes normally within the grace period
  const grpc::Status status = in_flight.done.get_future().get();
  EXPECT_TRUE(status.ok()) << status.error_message();
  EXPECT_EQ(in_flight.response.mesh().num_vertices(),
            static_cast<uint32_t>(ToyModel()->num_vertices()));
  stopper.join();
  EXPECT_LT(std::chrono::steady_clock::now() - t0, std::chrono::duration<double>(15 * slowdown));
  EXPECT_EQ(fit.stopped(), 0);
}

TEST(ShutdownTest, GracePeriodExpiryCancelsWhatIsLeft) {
  ControlledFit fit;  // never released
  Harness h = StartServer(TestOptions("127.0.0.1:0"), fit.Function());
  ASSERT_NE(h.server, nullptr);
  AsyncFit in_flight;
  StartAsyncFit(h.stub.get(), ToyFitRequest(500, 2), &in_flight);
  ASSERT_TRUE(WaitFor([&] { return fit.started() == 1; }));
  const auto t0 = std::chrono::steady_clock::now();
  h.server->Shutdown(std::chrono::milliseconds(200));
  EXPECT_LT(std::chrono::steady_clock::now() - t0, std::chrono::seconds(3));
  EXPECT_FALSE(in_flight.done.get_future().get().ok());
  EXPECT_EQ(fit.stopped(), 1);
  h.server->Shutdown(std::chrono::seconds(1));  // idempotent
}

TEST(ShutdownTest, DrainingServiceRefusesEveryMethod) {
  Harness h = StartServer(TestOptions());
  ASSERT_NE(h.server, nullptr);
  h.server->service().StartDraining();
  grpc::ClientContext c1, c2, c3;
  v1::FitResponse fit;
  ExpectStatus(h.stub->Fit(&c1, ToyFitRequest(100, 1), &fit), grpc::StatusCode::UNAVAILABLE,
               "the server is shutting down");
  v1::SynthesizeResponse synth;
  EXPECT_EQ(h.stub->Synthesize(&c2, v1::SynthesizeRequest(), &synth).error_code(),
            grpc::StatusCode::UNAVAILABLE);
  auto stream = h.stub->Animate(&c3);
  v1::AnimateResponse response;
  EXPECT_FALSE(stream->Read(&response));
  EXPECT_EQ(stream->Finish().error_code(), grpc::StatusCode::UNAVAILABLE);
}

TEST(ServerStartTest, BadOptionsAndBusyPortAreErrors) {
  ServerOptions options = TestOptions();
  options.workers = 0;
  EXPECT_EQ(Server::Start(ToyModel(), options).status().code(), absl::StatusCode::kInvalidArgument);
  Harness h = StartServer(TestOptions("127.0.0.1:0"));
  ASSERT_NE(h.server, nullptr);
  const absl::StatusOr<std::unique_ptr<Server>> second =
      Server::Start(ToyModel(), TestOptions("127.0.0.1:" + std::to_string(h.server->port())));
  EXPECT_EQ(second.status().code(), absl::StatusCode::kUnavailable);
}

}  // namespace
}  // namespace symscape::server
