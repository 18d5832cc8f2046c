// The request fuzz target (see request_fuzz.h). Every request goes through the same decoding and
// validation functions the service calls, then through the model work the service would do with
// it, cut short where that work is a long solve (a fit is stopped at its first poll, after the
// scan checks, unit inference and the first synthesis). The model is the toy body with both shape
// spaces, so shape, asym and pose paths all run.
#include "request_fuzz.h"

#include <algorithm>
#include <cmath>
#include <cstdio>
#include <cstdlib>
#include <cstring>
#include <memory>
#include <string>
#include <vector>

#include <google/protobuf/io/coded_stream.h>

#include "absl/status/status.h"
#include "absl/strings/string_view.h"
#include "server/proto_conversions.h"
#include "server/server_options.h"
#include "symscape/body_model.h"
#include "symscape/fit.h"
#include "testutil/toy_body.h"

namespace symscape::fuzz {
namespace {

// A broken contract: report it and abort, so libFuzzer saves the input and the replay test fails.
[[noreturn]] void Fail(absl::string_view what, const absl::Status& status = absl::OkStatus()) {
  std::fprintf(stderr, "request fuzz: contract broken: %.*s", static_cast<int>(what.size()),
               what.data());
  if (!status.ok()) std::fprintf(stderr, " (status: %s)", status.ToString().c_str());
  std::fprintf(stderr, "\n");
  std::abort();
}

void Require(bool condition, absl::string_view what) {
  if (!condition) Fail(what);
}

// The contract of every decoder: InvalidArgument whose message starts with a field path
// ("scan.xyz: ...", "options: ...", "fit_points: ..."), i.e. a non-empty run of identifier
// characters and dots before the first ": ".
void RequireFieldError(const absl::Status& status, absl::string_view rpc) {
  if (status.code() != absl::StatusCode::kInvalidArgument) {
    Fail(std::string(rpc) + ": rejection is not INVALID_ARGUMENT", status);
  }
  const absl::string_view message = status.message();
  const size_t colon = message.find(": ");
  bool path = colon != absl::string_view::npos && colon > 0;
  for (size_t i = 0; path && i < colon; ++i) {
    const char c = message[i];
    path = (c >= 'a' && c <= 'z') || (c >= 'A' && c <= 'Z') || (c >= '0' && c <= '9') || c == '_' ||
           c == '.';
  }
  if (!path) Fail(std::string(rpc) + ": error message does not start with a field path", status);
}

struct Fixture {
  std::shared_ptr<const BodyModel> model;
  SkinningRig rest_rig;  // MakeRig of the mean shape, reused by streams that send an empty shape
  server::ServerOptions options;
  server::RequestLimits limits;
};

const Fixture& GetFixture() {
  static const Fixture* const fixture = [] {
    auto* f = new Fixture;
    testutil::ToyModelOptions toy;
    toy.num_shape_components = 4;
    toy.num_asym_components = 2;
    toy.seed = 11;
    absl::StatusOr<std::shared_ptr<const BodyModel>> model =
        BodyModel::Create(testutil::MakeToyModelData(toy));
    if (!model.ok()) Fail("the toy model does not build", model.status());
    f->model = *std::move(model);
    absl::StatusOr<SkinningRig> rig = f->model->MakeRig(ShapeParams{});
    if (!rig.ok()) Fail("the toy model's rest rig does not build", rig.status());
    f->rest_rig = *std::move(rig);
    f->options.max_points = kFuzzMaxPoints;
    f->options.fit_threads = 1;
    f->limits = server::LimitsFrom(f->options);
    return f;
  }();
  return *fixture;
}

bool AllFinite(const float* values, size_t n) {
  for (size_t i = 0; i < n; ++i) {
    if (!std::isfinite(values[i])) return false;
  }
  return true;
}

// QuantizeInt16 against its contract, recomputed in scalar code: the origin is the centre of the
// bounding box (when every value is finite), a coordinate whose scaled offset is outside ±32767
// (or NaN) is clamped and counted, and every other one decodes to within half a step.
void CheckQuantize(const float* xyz, int n, double step_m) {
  std::vector<char> out(static_cast<size_t>(6) * std::max(n, 0) + 1);
  Eigen::Vector3f origin(1e30f, 1e30f, 1e30f);
  const uint32_t clamped = server::QuantizeInt16(xyz, n, step_m, out.data(), &origin);
  if (n <= 0) {
    Require(clamped == 0 && origin.isZero(), "QuantizeInt16 of no points: origin 0, none clamped");
    return;
  }
  const size_t total = static_cast<size_t>(3) * n;
  if (AllFinite(xyz, total)) {
    for (int c = 0; c < 3; ++c) {
      float lo = xyz[c], hi = xyz[c];
      for (int i = 1; i < n; ++i) {
        lo = std::min(lo, xyz[3 * i + c]);
        hi = std::max(hi, xyz[3 * i + c]);
      }
      Require(origin[c] == 0.5f * (lo + hi),
              "QuantizeInt16: origin is not the bounding-box centre");
    }
  }
  const float inv_step = static_cast<float>(1.0 / step_m);
  uint32_t expected_clamped = 0;
  for (size_t j = 0; j < total; ++j) {
    int16_t q;
    std::memcpy(&q, out.data() + 2 * j, sizeof(q));
    const float raw = (xyz[j] - origin[static_cast<int>(j % 3)]) * inv_step;
    const bool in_range = raw >= -32767.0f && raw <= 32767.0f;
    if (!in_range) {
      ++expected_clamped;
      // Above the range: +32767; below it or NaN: -32767.
      Require(raw > 0 ? q == 32767 : q == -32767,
              "QuantizeInt16: a clamped coordinate is not the range end it passed");
      continue;
    }
    const double decoded = static_cast<double>(origin[static_cast<int>(j % 3)]) + q * step_m;
    if (!(std::abs(decoded - static_cast<double>(xyz[j])) <= 0.52 * step_m)) {
      Fail("QuantizeInt16: an in-range coordinate does not decode to within half a step");
    }
  }
  Require(clamped == expected_clamped, "QuantizeInt16: clamped count is wrong");
}

void FuzzGetModelInfo(const uint8_t* data, size_t size) {
  // The request has no fields; unknown ones must parse (and be ignored) or fail cleanly.
  v1::GetModelInfoRequest request;
  if (!request.ParseFromArray(data, static_cast<int>(size))) return;
  (void)request.ByteSizeLong();
}

void FuzzFit(const uint8_t* data, size_t size) {
  const Fixture& f = GetFixture();
  v1::FitRequest request;
  if (!request.ParseFromArray(data, static_cast<int>(size))) return;
  absl::StatusOr<server::FitJob> job = server::DecodeFitRequest(request, *f.model, f.limits);
  if (!job.ok()) return RequireFieldError(job.status(), "Fit");
  const PointCloud& scan = job->scan;
  Require(scan.points.rows() >= 1 && scan.points.rows() <= kFuzzMaxPoints,
          "Fit: decoded scan size outside 1..max_points");
  Require(scan.points.allFinite() && scan.normals.allFinite(), "Fit: decoded scan not finite");
  Require(scan.normals.rows() == 0 || scan.normals.rows() == scan.points.rows(),
          "Fit: normals neither empty nor one per point");
  Require(job->options.Validate(*f.model).ok(), "Fit: decoded options fail FitOptions::Validate");
  // The fit itself, stopped at its first poll: the scan checks, unit inference, spatial index and
  // first synthesis run on the fuzzed cloud; the solve does not.
  job->options.should_stop = [] { return true; };
  const absl::StatusOr<FitResult> result = Fit(*f.model, scan, job->options);
  if (!result.ok()) {
    // The service passes these through: a degenerate cloud is the client's fault.
    if (result.status().code() != absl::StatusCode::kInvalidArgument) {
      Fail("Fit: a decoded request failed with a code other than INVALID_ARGUMENT",
           result.status());
    }
    return;
  }
  Require(result->summary.termination == FitSummary::Termination::kCancelled,
          "Fit: a fit stopped at its first poll did not report kCancelled");
}

void FuzzSynthesize(const uint8_t* data, size_t size) {
  const Fixture& f = GetFixture();
  v1::SynthesizeRequest request;
  if (!request.ParseFromArray(data, static_cast<int>(size))) return;
  absl::StatusOr<server::SynthesizeJob> job = server::DecodeSynthesizeRequest(request, *f.model);
  if (!job.ok()) return RequireFieldError(job.status(), "Synthesize");
  // Decoded parameters are within ±50 sd, ±100 rad and ±1000 m: the mesh must be a real one.
  absl::StatusOr<Vertices> mesh = f.model->Synthesize(job->shape, job->pose);
  if (!mesh.ok()) Fail("Synthesize: validated parameters failed to synthesize", mesh.status());
  Require(mesh->rows() == f.model->num_vertices(), "Synthesize: wrong vertex count");
  Require(mesh->allFinite(), "Synthesize: non-finite vertices from validated parameters");
  v1::Mesh encoded;
  server::EncodeVertices(*mesh, &encoded);
  Require(encoded.xyz().size() == static_cast<size_t>(12 * f.model->num_vertices()),
          "Synthesize: encoded mesh has the wrong length");
}

// An Animate stream as the reactor handles it: the first message must be `start`, every later
// one a `frame`; a frame is decoded into a reused Pose, skinned, and encoded.
void FuzzAnimate(const uint8_t* data, size_t size) {
  const Fixture& f = GetFixture();
  google::protobuf::io::CodedInputStream in(data, static_cast<int>(size));
  bool started = false;
  server::AnimateSetup setup;
  SkinningRig shaped_rig;
  const SkinningRig* rig = &f.rest_rig;
  Pose pose;
  std::vector<float> vertices(static_cast<size_t>(3) * f.model->num_vertices());
  std::vector<char> packed(static_cast<size_t>(6) * f.model->num_vertices());
  int frames = 0;
  uint32_t length = 0;
  while (in.ReadVarint32(&length)) {
    if (length > size) return;  // truncated stream: the transport would fail it, not the service
    const auto limit = in.PushLimit(static_cast<int>(length));
    v1::AnimateRequest request;
    const bool parsed = request.ParseFromCodedStream(&in) && in.ConsumedEntireMessage();
    in.PopLimit(limit);
    if (!parsed) return;
    if (!started) {
      if (request.message_case() != v1::AnimateRequest::kStart) return;  // the reactor refuses
      absl::StatusOr<server::AnimateSetup> s =
          server::DecodeAnimateStart(request.start(), *f.model);
      if (!s.ok()) return RequireFieldError(s.status(), "Animate start");
      setup = *std::move(s);
      Require(setup.encoding == v1::VERTEX_ENCODING_FLOAT32 ||
                  setup.encoding == v1::VERTEX_ENCODING_INT16,
              "Animate: decoded encoding is UNSPECIFIED or unknown");
      Require(setup.encoding == v1::VERTEX_ENCODING_INT16
                  ? setup.quantization_step_m >= server::kMinQuantizationStepM &&
                        setup.quantization_step_m <= server::kMaxQuantizationStepM
                  : setup.quantization_step_m == 0,
              "Animate: decoded quantization step outside its range");
      if (setup.shape.coefficients.size() > 0 || setup.shape.asym_coefficients.size() > 0) {
        absl::StatusOr<SkinningRig> r = f.model->MakeRig(setup.shape);
        if (!r.ok()) Fail("Animate: a validated shape failed to build a rig", r.status());
        shaped_rig = *std::move(r);
        rig = &shaped_rig;
      }
      pose = Pose::Rest(f.model->num_parts());
      started = true;
      continue;
    }
    if (request.message_case() != v1::AnimateRequest::kFrame) return;  // the reactor refuses
    if (frames++ >= kMaxFuzzFrames) continue;
    const absl::Status s =
        server::DecodePoseInto(request.frame().pose(), f.model->num_parts(), "frame.pose", &pose);
    if (!s.ok()) return RequireFieldError(s, "Animate frame");
    Require(pose.rotations.size() == static_cast<size_t>(f.model->num_parts()),
            "Animate: decoded pose has the wrong part count");
    f.model->Skin(*rig, pose, vertices.data());
    Require(AllFinite(vertices.data(), vertices.size()),
            "Animate: non-finite skinned vertices from a validated pose");
    if (setup.encoding == v1::VERTEX_ENCODING_INT16) {
      CheckQuantize(vertices.data(), f.model->num_vertices(), setup.quantization_step_m);
    }
  }
}

void FuzzBenchmark(const uint8_t* data, size_t size) {
  const Fixture& f = GetFixture();
  v1::BenchmarkRequest request;
  if (!request.ParseFromArray(data, static_cast<int>(size))) return;
  absl::StatusOr<server::BenchmarkPlan> plan = server::DecodeBenchmarkRequest(request, f.limits);
  if (!plan.ok()) return RequireFieldError(plan.status(), "Benchmark");
  Require(plan->synthesize_runs >= 0 && plan->synthesize_runs <= 1000 && plan->rig_runs >= 0 &&
              plan->rig_runs <= 1000 && plan->skin_runs >= 0 && plan->skin_runs <= 100000 &&
              plan->fit_runs >= 0 && plan->fit_runs <= 50,
          "Benchmark: a decoded run count is outside its documented range");
  Require(plan->fit_points >= 1 && plan->fit_points <= f.limits.max_points,
          "Benchmark: decoded fit_points outside 1..max_points");
}

void FuzzQuantize(const uint8_t* data, size_t size) {
  double step = server::kDefaultQuantizationStepM;
  if (size >= sizeof(double)) {
    std::memcpy(&step, data, sizeof(double));
    data += sizeof(double);
    size -= sizeof(double);
  }
  // Only steps the decoder lets through reach QuantizeInt16.
  if (!(step >= server::kMinQuantizationStepM && step <= server::kMaxQuantizationStepM)) {
    step = server::kDefaultQuantizationStepM;
  }
  const int n = static_cast<int>(size / 12);
  std::vector<float> xyz(static_cast<size_t>(3) * n);
  if (n > 0) std::memcpy(xyz.data(), data, xyz.size() * sizeof(float));
  CheckQuantize(xyz.data(), n, step);
}

}  // namespace

void RunOneInput(const uint8_t* data, size_t size) {
  if (size == 0) return;
  const uint8_t* payload = data + 1;
  const size_t payload_size = size - 1;
  switch (data[0] % kNumTargets) {
    case kGetModelInfo:
      return FuzzGetModelInfo(payload, payload_size);
    case kFit:
      return FuzzFit(payload, payload_size);
    case kSynthesize:
      return FuzzSynthesize(payload, payload_size);
    case kAnimate:
      return FuzzAnimate(payload, payload_size);
    case kBenchmark:
      return FuzzBenchmark(payload, payload_size);
    case kQuantize:
      return FuzzQuantize(payload, payload_size);
  }
}

}  // namespace symscape::fuzz
