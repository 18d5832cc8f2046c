// The bench command: a closed-loop load generator over a mix of Fit, Animate and Synthesize.
#ifndef SYMSCAPE_CLIENT_BENCH_H_
#define SYMSCAPE_CLIENT_BENCH_H_

#include <cstdint>
#include <map>
#include <string>

#include <nlohmann/json.hpp>

#include "absl/status/statusor.h"
#include "client/body_model_client.h"
#include "client/stats.h"

namespace symscape::client {

struct BenchConfig {
  int concurrency = 4;     // closed-loop workers, each with one request outstanding, >= 1
  double duration_s = 10;  // > 0
  // Relative weights of the operations, >= 0, not all zero.
  double fit_weight = 1, animate_weight = 1, synth_weight = 1;
  int animate_frames = 30;  // frames per Animate stream (one request)
  int fit_points = 5000;    // points of the synthetic scan fitted
  double timeout_s = 120;   // per request
  uint32_t seed = 1;
};

// "fit=1,animate=2,synth=1" (missing names get weight 0). InvalidArgument naming the entry.
absl::Status ParseMix(const std::string& mix, BenchConfig* config);

struct OpStats {
  int64_t requests = 0;
  int64_t errors = 0;
  LatencyStats latency_ms;  // successful requests
};

struct BenchReport {
  int64_t requests = 0;  // finished requests, failed ones included
  double seconds = 0;
  double throughput_rps = 0;              // successful requests per second
  LatencyStats latency_ms;                // successful requests
  std::map<std::string, int64_t> errors;  // by status code name, e.g. "RESOURCE_EXHAUSTED"
  std::map<std::string, OpStats> ops;     // "fit", "animate", "synth"
};

// Runs the load against `client`'s server. Setup failures (model info, making the scan) are
// returned; request failures are counted in the report.
absl::StatusOr<BenchReport> RunBench(BodyModelClient& client, const BenchConfig& config);

nlohmann::json ToJson(const LatencyStats& stats);
nlohmann::json ToJson(const BenchReport& report);

}  // namespace symscape::client

#endif  // SYMSCAPE_CLIENT_BENCH_H_
