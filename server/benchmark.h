// The Benchmark rpc's work: timed synthesis, rig building, skinning and fits on synthetic data.
#ifndef SYMSCAPE_SERVER_BENCHMARK_H_
#define SYMSCAPE_SERVER_BENCHMARK_H_

#include <vector>

#include "absl/status/status.h"
#include "server/body_model_service.h"
#include "server/proto_conversions.h"
#include "symscape/body_model.h"
#include "symscape/v1/body_model_service.pb.h"

namespace symscape::server {

// Count, mean and nearest-rank percentiles of `ms` (sorted in place).
void SummarizeTimings(std::vector<double>* ms, v1::TimingStats* stats);

// Runs `plan` against `model`; `fit` is the fitting entry point. Stops early with
// Cancelled/DeadlineExceeded when `stop` says so; other errors come from the model library.
absl::Status RunBenchmark(const BodyModel& model, const BenchmarkPlan& plan, const FitFunction& fit,
                          const StopCondition& stop, v1::BenchmarkResponse* response);

}  // namespace symscape::server

#endif  // SYMSCAPE_SERVER_BENCHMARK_H_
