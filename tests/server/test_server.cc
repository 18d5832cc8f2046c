#include "test_server.h"

#include <cstdlib>
#include <thread>

#include <gtest/gtest.h>
#include <spdlog/spdlog.h>

#include "client/body_model_client.h"
#include "client/channel.h"
#include "testutil/toy_body.h"

namespace symscape::server {
namespace {

// One log line per request is the server's contract, but thousands of them drown test output:
// tests show warnings and errors only (SYMSCAPE_TEST_LOG=info shows everything).
const bool kLogLevelSet = [] {
  const char* level = std::getenv("SYMSCAPE_TEST_LOG");
  spdlog::set_level(level != nullptr ? spdlog::level::from_str(level) : spdlog::level::warn);
  return true;
}();

}  // namespace

std::shared_ptr<const BodyModel> ToyModel() {
  static const std::shared_ptr<const BodyModel> model = [] {
    absl::StatusOr<std::shared_ptr<const BodyModel>> m =
        BodyModel::Create(testutil::MakeToyModelData(/*num_shape_components=*/4, /*seed=*/7));
    if (!m.ok()) {
      ADD_FAILURE() << "toy model: " << m.status();
      return std::shared_ptr<const BodyModel>();
    }
    return *m;
  }();
  return model;
}

v1::FitRequest ToyFitRequest(int num_points, uint32_t seed) {
  const std::shared_ptr<const BodyModel> model = ToyModel();
  Pose pose = Pose::Rest(model->num_parts());
  for (size_t b = 1; b < pose.rotations.size(); ++b) {
    pose.rotations[b] = Eigen::Vector3d(0.05 * std::sin(b), 0.0, 0.05 * std::cos(b));
  }
  ShapeParams shape;
  shape.coefficients = Eigen::VectorXd::Zero(2);
  shape.coefficients[0] = 0.5 * std::sqrt(model->data().shape_variances[0]);
  absl::StatusOr<Vertices> mesh = model->Synthesize(shape, pose);
  EXPECT_TRUE(mesh.ok()) << mesh.status();
  v1::FitRequest request;
  if (!mesh.ok()) return request;
  const Vertices points = testutil::SampleSurface(*mesh, model->body().faces, num_points,
                                                  /*noise_sigma_m=*/0.001, seed);
  client::PackPoints(points, request.mutable_scan()->mutable_xyz());
  request.mutable_scan()->set_units(v1::UNITS_METRES);
  request.mutable_scan()->set_up_axis(v1::UP_AXIS_Y);
  return request;
}

FitFunction ControlledFit::Function() {
  return [this](const BodyModel& model, const PointCloud& scan,
                const FitOptions& options) -> absl::StatusOr<FitResult> {
    started_.fetch_add(1);
    last_time_limit_s_.store(options.time_limit_s);
    while (!released_.load()) {
      if (options.should_stop && options.should_stop()) {
        stopped_.fetch_add(1);
        FitResult result;
        result.summary.termination = FitSummary::Termination::kCancelled;
        return result;
      }
      std::this_thread::sleep_for(std::chrono::milliseconds(1));
    }
    return symscape::Fit(model, scan, options);
  };
}

bool WaitFor(const std::function<bool()>& condition, std::chrono::milliseconds timeout) {
  const auto end = std::chrono::steady_clock::now() + timeout;
  while (std::chrono::steady_clock::now() < end) {
    if (condition()) return true;
    std::this_thread::sleep_for(std::chrono::milliseconds(1));
  }
  return condition();
}

ServerOptions TestOptions(const std::string& listen_address) {
  ServerOptions options;
  options.listen_address = listen_address;
  options.workers = 2;
  options.queue_capacity = 4;
  options.max_message_bytes = 8 << 20;
  options.max_points = 50000;
  options.max_streams = 8;
  options.shutdown_grace_s = 5;
  return options;
}

std::unique_ptr<Server> StartLoopbackServer(ServerOptions options) {
  absl::StatusOr<std::unique_ptr<Server>> s = Server::Start(ToyModel(), std::move(options));
  EXPECT_TRUE(s.ok()) << s.status();
  return s.ok() ? std::move(*s) : nullptr;
}

client::BodyModelClient ConnectClient(const std::string& servers) {
  client::ChannelConfig config;
  config.server = servers;
  absl::StatusOr<std::shared_ptr<grpc::Channel>> channel = client::MakeChannel(config);
  EXPECT_TRUE(channel.ok()) << channel.status();
  return client::BodyModelClient(*channel);
}

}  // namespace symscape::server
