#include "client/bench.h"

#include <atomic>
#include <chrono>
#include <mutex>
#include <random>
#include <thread>
#include <vector>

#include "absl/strings/numbers.h"
#include "absl/strings/str_cat.h"
#include "absl/strings/str_split.h"
#include "client/animate.h"
#include "symscape/scan_synth.h"

namespace symscape::client {
namespace {

using Clock = std::chrono::steady_clock;

enum class Op { kFit, kAnimate, kSynth };
const char* OpName(Op op) {
  switch (op) {
    case Op::kFit:
      return "fit";
    case Op::kAnimate:
      return "animate";
    case Op::kSynth:
      return "synth";
  }
  return "?";
}

// The Fit request every fit operation sends: a scan sampled from a synthesized body.
absl::StatusOr<v1::FitRequest> MakeFitRequest(BodyModelClient& client,
                                              const v1::GetModelInfoResponse& info,
                                              const BenchConfig& config) {
  v1::SynthesizeRequest synth;
  for (int i = 0; i < std::min(4, info.shape_stddev_size()); ++i) {
    synth.mutable_shape()->add_coefficients(0.5 * info.shape_stddev(i) * (i % 2 ? -1 : 1));
  }
  absl::StatusOr<v1::SynthesizeResponse> body = client.Synthesize(synth, config.timeout_s);
  if (!body.ok()) return body.status();
  absl::StatusOr<Vertices> vertices = UnpackMesh(body->mesh());
  if (!vertices.ok()) return vertices.status();
  absl::StatusOr<Faces> faces = FacesFromInfo(info);
  if (!faces.ok()) return faces.status();
  ScanSynthOptions options;
  options.num_points = config.fit_points;
  options.seed = config.seed;
  absl::StatusOr<SyntheticScan> scan = SynthesizeScan(*vertices, *faces, options);
  if (!scan.ok()) return scan.status();
  v1::FitRequest request;
  PackPoints(scan->cloud.points, request.mutable_scan()->mutable_xyz());
  request.mutable_scan()->set_units(v1::UNITS_METRES);
  request.mutable_scan()->set_up_axis(v1::UP_AXIS_Y);
  return request;
}

}  // namespace

absl::Status ParseMix(const std::string& mix, BenchConfig* config) {
  config->fit_weight = config->animate_weight = config->synth_weight = 0;
  for (absl::string_view entry : absl::StrSplit(mix, ',', absl::SkipWhitespace())) {
    std::vector<std::string> kv = absl::StrSplit(entry, '=');
    double w = 0;
    if (kv.size() != 2 || !absl::SimpleAtod(kv[1], &w) || !(w >= 0) || !std::isfinite(w)) {
      return absl::InvalidArgumentError(
          absl::StrCat("mix: '", entry, "' is not name=weight with a weight >= 0"));
    }
    if (kv[0] == "fit") {
      config->fit_weight = w;
    } else if (kv[0] == "animate") {
      config->animate_weight = w;
    } else if (kv[0] == "synth") {
      config->synth_weight = w;
    } else {
      return absl::InvalidArgumentError(
          absl::StrCat("mix: unknown operation '", kv[0], "' (fit, animate, synth)"));
    }
  }
  if (config->fit_weight + config->animate_weight + config->synth_weight <= 0) {
    return absl::InvalidArgumentError("mix: every weight is zero");
  }
  return absl::OkStatus();
}

absl::StatusOr<BenchReport> RunBench(BodyModelClient& client, const BenchConfig& config) {
  if (config.concurrency < 1) return absl::InvalidArgumentError("concurrency: must be >= 1");
  if (!(config.duration_s > 0)) return absl::InvalidArgumentError("duration: must be > 0");
  const double total_weight = config.fit_weight + config.animate_weight + config.synth_weight;
  if (!(total_weight > 0)) return absl::InvalidArgumentError("mix: every weight is zero");

  absl::StatusOr<v1::GetModelInfoResponse> info = client.GetModelInfo(config.timeout_s);
  if (!info.ok()) return info.status();
  v1::FitRequest fit_request;
  if (config.fit_weight > 0) {
    absl::StatusOr<v1::FitRequest> r = MakeFitRequest(client, *info, config);
    if (!r.ok()) return r.status();
    fit_request = std::move(*r);
  }
  const PoseSource poses = BuiltInPoses(*info, 60);

  std::mutex mu;
  BenchReport report;
  std::map<std::string, std::vector<double>> op_ms;
  std::vector<double> all_ms;
  const Clock::time_point t0 = Clock::now();
  const Clock::time_point end = t0 + std::chrono::duration_cast<Clock::duration>(
                                         std::chrono::duration<double>(config.duration_s));

  auto worker = [&](int index) {
    std::mt19937 rng(config.seed * 7919u + static_cast<uint32_t>(index));
    std::uniform_real_distribution<double> pick(0, total_weight);
    std::normal_distribution<double> normal(0, 1);
    while (Clock::now() < end) {
      const double u = pick(rng);
      const Op op = u < config.fit_weight                           ? Op::kFit
                    : u < config.fit_weight + config.animate_weight ? Op::kAnimate
                                                                    : Op::kSynth;
      const Clock::time_point start = Clock::now();
      absl::Status status;
      if (op == Op::kFit) {
        status = client.Fit(fit_request, config.timeout_s).status();
      } else if (op == Op::kAnimate) {
        AnimateConfig ac;
        ac.frames = config.animate_frames;
        ac.window = 2;
        ac.timeout_s = config.timeout_s;
        status = RunAnimate(client, ac, poses).status();
      } else {
        v1::SynthesizeRequest synth;
        for (int i = 0; i < std::min(4, info->shape_stddev_size()); ++i) {
          synth.mutable_shape()->add_coefficients(0.5 * info->shape_stddev(i) * normal(rng));
        }
        poses(static_cast<int64_t>(rng() % 72), synth.mutable_pose());
        status = client.Synthesize(synth, config.timeout_s).status();
      }
      const double ms = std::chrono::duration<double, std::milli>(Clock::now() - start).count();
      std::lock_guard<std::mutex> lock(mu);
      OpStats& stats = report.ops[OpName(op)];
      ++stats.requests;
      ++report.requests;
      if (status.ok()) {
        op_ms[OpName(op)].push_back(ms);
        all_ms.push_back(ms);
      } else {
        ++stats.errors;
        ++report.errors[absl::StatusCodeToString(status.code())];
      }
    }
  };
  std::vector<std::thread> threads;
  for (int i = 0; i < config.concurrency; ++i) threads.emplace_back(worker, i);
  for (std::thread& t : threads) t.join();

  report.seconds = std::chrono::duration<double>(Clock::now() - t0).count();
  report.throughput_rps = static_cast<double>(all_ms.size()) / report.seconds;
  report.latency_ms = Summarize(&all_ms);
  for (auto& [name, ms] : op_ms) report.ops[name].latency_ms = Summarize(&ms);
  return report;
}

nlohmann::json ToJson(const LatencyStats& stats) {
  return {{"count", stats.count}, {"mean", stats.mean}, {"p50", stats.p50},
          {"p90", stats.p90},     {"p99", stats.p99},   {"max", stats.max}};
}

nlohmann::json ToJson(const BenchReport& report) {
  nlohmann::json j;
  j["requests"] = report.requests;
  j["seconds"] = report.seconds;
  j["throughput_rps"] = report.throughput_rps;
  j["p50_ms"] = report.latency_ms.p50;
  j["p90_ms"] = report.latency_ms.p90;
  j["p99_ms"] = report.latency_ms.p99;
  j["max_ms"] = report.latency_ms.max;
  j["errors"] = nlohmann::json::object();
  for (const auto& [code, n] : report.errors) j["errors"][code] = n;
  for (const auto& [name, op] : report.ops) {
    j["ops"][name] = {
        {"requests", op.requests}, {"errors", op.errors}, {"latency_ms", ToJson(op.latency_ms)}};
  }
  return j;
}

}  // namespace symscape::client
