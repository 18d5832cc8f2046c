// Shared fixtures of the server tests: the toy model, servers on it, and a fit of controlled
// length for scheduling tests.
#ifndef SYMSCAPE_TESTS_SERVER_TEST_SERVER_H_
#define SYMSCAPE_TESTS_SERVER_TEST_SERVER_H_

#include <atomic>
#include <chrono>
#include <functional>
#include <memory>
#include <string>

#include "client/body_model_client.h"
#include "server/server.h"
#include "symscape/body_model.h"
#include "symscape/fit.h"
#include "symscape/v1/body_model_service.grpc.pb.h"

namespace symscape::server {

// The toy model (4 shape components, seed 7), built once per process.
std::shared_ptr<const BodyModel> ToyModel();

// A fit request for a scan sampled from the toy body in a mild pose, metres, y up.
v1::FitRequest ToyFitRequest(int num_points, uint32_t seed);

// Stand-in for symscape::Fit honouring its contract (should_stop polled every millisecond): it
// waits until released, then runs the real Fit; stopped, it returns termination kCancelled.
class ControlledFit {
 public:
  FitFunction Function();
  void Release() { released_.store(true); }
  int started() const { return started_.load(); }
  int stopped() const { return stopped_.load(); }
  double last_time_limit_s() const { return last_time_limit_s_.load(); }

 private:
  std::atomic<bool> released_{false};
  std::atomic<int> started_{0}, stopped_{0};
  std::atomic<double> last_time_limit_s_{0};
};

// Polls `condition` every millisecond up to `timeout`; true once it holds.
bool WaitFor(const std::function<bool()>& condition,
             std::chrono::milliseconds timeout = std::chrono::milliseconds(5000));

ServerOptions TestOptions(const std::string& listen_address = "");

// A server on the toy model on a free loopback port; null (with a test failure) if it cannot
// start.
std::unique_ptr<Server> StartLoopbackServer(ServerOptions options = TestOptions("127.0.0.1:0"));

// A client over `servers` (one address or a comma-separated list) with the default channel
// settings.
client::BodyModelClient ConnectClient(const std::string& servers);

}  // namespace symscape::server

#endif  // SYMSCAPE_TESTS_SERVER_TEST_SERVER_H_
