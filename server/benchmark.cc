#include "server/benchmark.h"

#include <algorithm>
#include <cmath>
#include <numeric>
#include <random>
#include <thread>

#include "symscape/scan_synth.h"
#include "symscape/status_macros.h"

namespace symscape::server {
namespace {

constexpr int kRandomShapeComponents = 10;
constexpr double kShapeScale = 0.5;     // of each component's standard deviation
constexpr double kPoseSigmaRad = 0.15;  // per axis, non-root parts
constexpr int kSkinPoses = 64;          // distinct poses cycled through by the skinning runs

class RandomBodies {
 public:
  RandomBodies(const BodyModel& model, uint32_t seed) : model_(model), rng_(seed) {}

  ShapeParams Shape() {
    ShapeParams shape;
    const ModelData& data = model_.data();
    const int k = std::min(kRandomShapeComponents, model_.num_shape_components());
    shape.coefficients.resize(k);
    for (int i = 0; i < k; ++i) {
      const double sd = i < data.shape_variances.size()
                            ? std::sqrt(std::max(0.0f, data.shape_variances[i]))
                            : 0.0;
      shape.coefficients[i] = kShapeScale * sd * normal_(rng_);
    }
    return shape;
  }

  Pose RandomPose() {
    Pose pose = Pose::Rest(model_.num_parts());
    for (size_t b = 1; b < pose.rotations.size(); ++b) {
      pose.rotations[b] =
          kPoseSigmaRad * Eigen::Vector3d(normal_(rng_), normal_(rng_), normal_(rng_));
    }
    return pose;
  }

  uint32_t NextSeed() { return static_cast<uint32_t>(rng_()); }

 private:
  const BodyModel& model_;
  std::mt19937 rng_;
  std::normal_distribution<double> normal_{0.0, 1.0};
};

}  // namespace

void SummarizeTimings(std::vector<double>* ms, v1::TimingStats* stats) {
  stats->set_count(static_cast<int32_t>(ms->size()));
  if (ms->empty()) return;
  std::sort(ms->begin(), ms->end());
  const double n = static_cast<double>(ms->size());
  auto rank = [&](double p) {
    const size_t i = static_cast<size_t>(std::max(1.0, std::ceil(p / 100.0 * n))) - 1;
    return (*ms)[std::min(i, ms->size() - 1)];
  };
  stats->set_mean_ms(std::accumulate(ms->begin(), ms->end(), 0.0) / n);
  stats->set_p50_ms(rank(50));
  stats->set_p90_ms(rank(90));
  stats->set_p99_ms(rank(99));
  stats->set_max_ms(ms->back());
}

absl::Status RunBenchmark(const BodyModel& model, const BenchmarkPlan& plan, const FitFunction& fit,
                          const StopCondition& stop, v1::BenchmarkResponse* response) {
  const Clock::time_point start = Clock::now();
  RandomBodies random(model, plan.seed);
  std::vector<double> ms;

  for (int i = 0; i < plan.synthesize_runs; ++i) {
    if (stop.ShouldStop()) return stop.StoppedStatus("benchmark");
    const ShapeParams shape = random.Shape();
    const Pose pose = random.RandomPose();
    const Clock::time_point t0 = Clock::now();
    SYMSCAPE_RETURN_IF_ERROR(model.Synthesize(shape, pose).status());
    ms.push_back(MillisecondsSince(t0));
  }
  SummarizeTimings(&ms, response->mutable_synthesize());

  ms.clear();
  for (int i = 0; i < plan.rig_runs; ++i) {
    if (stop.ShouldStop()) return stop.StoppedStatus("benchmark");
    const ShapeParams shape = random.Shape();
    const Clock::time_point t0 = Clock::now();
    SYMSCAPE_RETURN_IF_ERROR(model.MakeRig(shape).status());
    ms.push_back(MillisecondsSince(t0));
  }
  SummarizeTimings(&ms, response->mutable_make_rig());

  ms.clear();
  if (plan.skin_runs > 0) {
    SYMSCAPE_ASSIGN_OR_RETURN(const SkinningRig rig, model.MakeRig(random.Shape()));
    std::vector<Pose> poses;
    for (int i = 0; i < kSkinPoses; ++i) poses.push_back(random.RandomPose());
    std::vector<float> out(static_cast<size_t>(3 * rig.rest.rows()));
    for (int i = 0; i < plan.skin_runs; ++i) {
      if (i % 64 == 0 && stop.ShouldStop()) return stop.StoppedStatus("benchmark");
      const Clock::time_point t0 = Clock::now();
      model.Skin(rig, poses[static_cast<size_t>(i % kSkinPoses)], out.data());
      ms.push_back(MillisecondsSince(t0));
    }
  }
  SummarizeTimings(&ms, response->mutable_skin());

  ms.clear();
  for (int i = 0; i < plan.fit_runs; ++i) {
    if (stop.ShouldStop()) return stop.StoppedStatus("benchmark");
    SYMSCAPE_ASSIGN_OR_RETURN(const Vertices body,
                              model.Synthesize(random.Shape(), random.RandomPose()));
    ScanSynthOptions scan_options;
    scan_options.num_points = plan.fit_points;
    scan_options.seed = random.NextSeed();
    SYMSCAPE_ASSIGN_OR_RETURN(const SyntheticScan scan,
                              SynthesizeScan(body, model.body().faces, scan_options));
    FitOptions options;
    options.shape_components = DefaultShapeComponents(model);
    options.units = Units::kMetres;
    options.up_axis = UpAxis::kY;
    options.time_limit_s = std::min(options.time_limit_s, std::max(1e-3, stop.RemainingS()));
    options.should_stop = [&stop] { return stop.ShouldStop(); };
    const Clock::time_point t0 = Clock::now();
    SYMSCAPE_ASSIGN_OR_RETURN(const FitResult result, fit(model, scan.cloud, options));
    if (result.summary.termination == FitSummary::Termination::kCancelled || stop.ShouldStop()) {
      return stop.StoppedStatus("benchmark");
    }
    ms.push_back(MillisecondsSince(t0));
  }
  SummarizeTimings(&ms, response->mutable_fit());

  response->set_num_vertices(static_cast<uint32_t>(model.num_vertices()));
  response->set_hardware_threads(std::thread::hardware_concurrency());
  response->set_total_s(MillisecondsSince(start) / 1000.0);
  return absl::OkStatus();
}

}  // namespace symscape::server
