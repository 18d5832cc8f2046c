#include "client/commands.h"

#include <chrono>
#include <filesystem>

#include <nlohmann/json.hpp>

#include "absl/strings/str_cat.h"
#include "absl/strings/str_format.h"
#include "symscape/array_file.h"
#include "symscape/scan_io.h"

namespace symscape::client {
namespace {

using Clock = std::chrono::steady_clock;
constexpr char kServiceName[] = "symscape.v1.BodyModelService";

absl::StatusOr<v1::Units> ParseUnitsFlag(const std::string& s) {
  if (s == "auto") return v1::UNITS_AUTO;
  if (s == "m") return v1::UNITS_METRES;
  if (s == "mm") return v1::UNITS_MILLIMETRES;
  if (s == "cm") return v1::UNITS_CENTIMETRES;
  return absl::InvalidArgumentError(absl::StrCat("--units: '", s, "' is not auto, m, mm or cm"));
}

absl::StatusOr<v1::UpAxis> ParseUpAxisFlag(const std::string& s) {
  if (s == "auto") return v1::UP_AXIS_AUTO;
  if (s == "x") return v1::UP_AXIS_X;
  if (s == "y") return v1::UP_AXIS_Y;
  if (s == "z") return v1::UP_AXIS_Z;
  if (s == "-x") return v1::UP_AXIS_MINUS_X;
  if (s == "-y") return v1::UP_AXIS_MINUS_Y;
  if (s == "-z") return v1::UP_AXIS_MINUS_Z;
  return absl::InvalidArgumentError(
      absl::StrCat("--up-axis: '", s, "' is not auto, x, y, z, -x, -y or -z"));
}

nlohmann::json DistancesJson(const v1::DistanceStats& d) {
  return {{"mean_mm", d.mean_mm()}, {"median_mm", d.median_mm()}, {"p95_mm", d.p95_mm()}};
}

}  // namespace

nlohmann::json FitReportJson(const std::string& scan, int num_points, const v1::FitResponse& r,
                             double round_trip_ms) {
  nlohmann::json j;
  j["scan"] = scan;
  j["points"] = num_points;
  j["shape"]["coefficients"] =
      std::vector<double>(r.shape().coefficients().begin(), r.shape().coefficients().end());
  j["shape"]["asym_coefficients"] = std::vector<double>(r.shape().asym_coefficients().begin(),
                                                        r.shape().asym_coefficients().end());
  j["pose"]["rotations"] =
      std::vector<double>(r.pose().rotations().begin(), r.pose().rotations().end());
  j["pose"]["translation"] = {r.pose().translation().x(), r.pose().translation().y(),
                              r.pose().translation().z()};
  const v1::FitSummary& s = r.summary();
  nlohmann::json& js = j["summary"];
  js["termination"] = v1::Termination_Name(s.termination());
  js["message"] = s.message();
  js["scan_to_model"] = DistancesJson(s.scan_to_model());
  js["model_to_scan"] = DistancesJson(s.model_to_scan());
  js["outlier_fraction"] = s.outlier_fraction();
  js["planes_removed"] = s.planes_removed();
  js["plane_points_removed"] = s.plane_points_removed();
  js["seconds"] = s.seconds();
  js["scale"] = s.scale();
  js["rotation"] = std::vector<double>(s.rotation().begin(), s.rotation().end());
  js["translation"] = {s.translation().x(), s.translation().y(), s.translation().z()};
  js["units_used"] = v1::Units_Name(s.units_used());
  js["up_axis_used"] = v1::UpAxis_Name(s.up_axis_used());
  for (const v1::StageTiming& st : s.stages()) {
    js["stages"].push_back(
        {{"stage", st.stage()}, {"iterations", st.iterations()}, {"seconds", st.seconds()}});
  }
  j["server_timing_ms"] = {{"queue", r.timing().queue_ms()},
                           {"decode", r.timing().decode_ms()},
                           {"compute", r.timing().compute_ms()},
                           {"encode", r.timing().encode_ms()}};
  j["round_trip_ms"] = round_trip_ms;
  return j;
}

absl::StatusOr<v1::FitRequest> MakeFitRequest(const FitCommand& command, const PointCloud& cloud) {
  absl::StatusOr<v1::Units> units = ParseUnitsFlag(command.units);
  if (!units.ok()) return units.status();
  absl::StatusOr<v1::UpAxis> up_axis = ParseUpAxisFlag(command.up_axis);
  if (!up_axis.ok()) return up_axis.status();
  v1::FitRequest request;
  PackPoints(cloud.points, request.mutable_scan()->mutable_xyz());
  if (cloud.has_normals()) PackPoints(cloud.normals, request.mutable_scan()->mutable_normals());
  request.mutable_scan()->set_units(*units);
  request.mutable_scan()->set_up_axis(*up_axis);
  v1::FitOptions* options = request.mutable_options();
  if (command.shape_components >= 0) options->set_shape_components(command.shape_components);
  if (command.max_iterations >= 0) options->set_max_iterations(command.max_iterations);
  if (command.time_limit_s >= 0) options->set_time_limit_s(command.time_limit_s);
  if (command.partial) options->set_partial(true);
  if (command.registration) options->set_return_registration(true);
  if (command.keep_planes) options->set_remove_planes(false);
  return request;
}

absl::Status RunHealth(BodyModelClient& client, double timeout_s, std::ostream& out) {
  absl::Status first_error;
  for (const std::string& service : {std::string(), std::string(kServiceName)}) {
    absl::StatusOr<grpc::health::v1::HealthCheckResponse::ServingStatus> status =
        client.Health(service, timeout_s);
    const std::string name = service.empty() ? "(server)" : service;
    if (!status.ok()) {
      out << name << ": " << absl::StatusCodeToString(status.status().code()) << " "
          << status.status().message() << "\n";
      if (first_error.ok()) first_error = status.status();
      continue;
    }
    out << name << ": " << grpc::health::v1::HealthCheckResponse::ServingStatus_Name(*status)
        << "\n";
    if (*status != grpc::health::v1::HealthCheckResponse::SERVING && first_error.ok()) {
      first_error = absl::UnavailableError(absl::StrCat(name, " is not SERVING"));
    }
  }
  return first_error;
}

absl::Status RunInfo(BodyModelClient& client, double timeout_s, std::ostream& out) {
  absl::StatusOr<v1::GetModelInfoResponse> info = client.GetModelInfo(timeout_s);
  if (!info.ok()) return info.status();
  out << "variant:          " << info->variant() << "\n"
      << "vertices / faces: " << info->num_vertices() << " / " << info->num_faces() << "\n"
      << "shape components: " << info->num_shape_components() << " (+"
      << info->num_asym_components() << " antisymmetric)\n"
      << "parts (" << info->num_parts() << "):\n";
  for (int b = 0; b < info->parts_size(); ++b) {
    const v1::Part& p = info->parts(b);
    out << absl::StrFormat(
        "  %2d %-12s parent %-12s mirror %s\n", b, p.name(),
        p.parent() >= 0 && p.parent() < info->parts_size() ? info->parts(p.parent()).name() : "-",
        p.mirror() >= 0 && p.mirror() < info->parts_size() ? info->parts(p.mirror()).name() : "?");
  }
  out << "model digest:     " << info->model_digest() << "\n"
      << "manifest digest:  " << info->manifest_digest() << "\n"
      << "limits:           max_points " << info->limits().max_points() << ", max_message "
      << (info->limits().max_message_bytes() >> 20) << " MiB, workers " << info->limits().workers()
      << ", queue " << info->limits().queue_capacity() << ", streams "
      << info->limits().max_streams() << "\n";
  if (!info->training_info().empty()) out << "training:         " << info->training_info() << "\n";
  return absl::OkStatus();
}

absl::Status RunFit(BodyModelClient& client, const FitCommand& command, std::ostream& out,
                    std::ostream& progress_out) {
  // Flags first: a typo should not cost a scan read.
  if (absl::Status st = MakeFitRequest(command, PointCloud()).status(); !st.ok()) return st;
  absl::StatusOr<PointCloud> cloud = ReadPointCloud(command.scan);
  if (!cloud.ok()) return cloud.status();
  absl::StatusOr<v1::FitRequest> request_or = MakeFitRequest(command, *cloud);
  if (!request_or.ok()) return request_or.status();
  const v1::FitRequest& request = *request_or;

  Faces faces;
  if (!command.out_mesh.empty()) {  // fail before the fit, not after it
    absl::StatusOr<v1::GetModelInfoResponse> info = client.GetModelInfo(30);
    if (!info.ok()) return info.status();
    absl::StatusOr<Faces> f = FacesFromInfo(*info);
    if (!f.ok()) return f.status();
    faces = std::move(*f);
  }

  const Clock::time_point t0 = Clock::now();
  absl::StatusOr<v1::FitResponse> result;
  if (command.progress) {
    result = client.FitStream(request, command.timeout_s, [&](const v1::FitProgress& p) {
      progress_out << absl::StrFormat("\r%-12s iteration %3d  scan-to-model %8.2f mm  %6.2f s",
                                      p.stage(), p.iteration(), p.scan_to_model_mm(), p.elapsed_s())
                   << std::flush;
    });
    progress_out << "\n";
  } else {
    result = client.Fit(request, command.timeout_s);
  }
  if (!result.ok()) return result.status();
  const double round_trip_ms = std::chrono::duration<double, std::milli>(Clock::now() - t0).count();

  const v1::FitSummary& s = result->summary();
  out << absl::StrFormat(
      "fit %s: %d points, %s (%s)\n"
      "  scan-to-model mean %.2f mm, median %.2f mm, p95 %.2f mm; model-to-scan mean %.2f mm\n"
      "  units %s, up %s, scale %.4g, outliers %.1f%%\n"
      "  planes %d removed (%d points)\n"
      "  solver %.3f s; server queue %.1f ms, decode %.1f ms, compute %.1f ms, encode %.1f ms; "
      "round trip %.1f ms\n",
      command.scan, cloud->size(), v1::Termination_Name(s.termination()), s.message(),
      s.scan_to_model().mean_mm(), s.scan_to_model().median_mm(), s.scan_to_model().p95_mm(),
      s.model_to_scan().mean_mm(), v1::Units_Name(s.units_used()),
      v1::UpAxis_Name(s.up_axis_used()), s.scale(), 100 * s.outlier_fraction(), s.planes_removed(),
      s.plane_points_removed(), s.seconds(), result->timing().queue_ms(),
      result->timing().decode_ms(), result->timing().compute_ms(), result->timing().encode_ms(),
      round_trip_ms);

  if (!command.out_mesh.empty()) {
    absl::StatusOr<Vertices> mesh = UnpackMesh(result->mesh());
    if (!mesh.ok()) return mesh.status();
    if (absl::Status st = WriteMesh(command.out_mesh, *mesh, faces); !st.ok()) return st;
    out << "  mesh written to " << command.out_mesh << "\n";
  }
  if (!command.report_json.empty()) {
    const nlohmann::json report =
        FitReportJson(command.scan, cloud->size(), *result, round_trip_ms);
    if (absl::Status st = WriteFileAtomically(command.report_json, report.dump(2) + "\n");
        !st.ok()) {
      return st;
    }
    out << "  report written to " << command.report_json << "\n";
  }
  return absl::OkStatus();
}

absl::Status RunAnimateCommand(BodyModelClient& client, const AnimateCommand& command,
                               std::ostream& out) {
  AnimateConfig config;
  if (command.encoding == "f32") {
    config.encoding = v1::VERTEX_ENCODING_FLOAT32;
  } else if (command.encoding == "i16") {
    config.encoding = v1::VERTEX_ENCODING_INT16;
  } else {
    return absl::InvalidArgumentError(
        absl::StrCat("--encoding: '", command.encoding, "' is not f32 or i16"));
  }
  config.frames = command.frames;
  config.fps = command.fps;
  config.window = command.window;
  config.timeout_s = command.timeout_s;

  absl::StatusOr<v1::GetModelInfoResponse> info = client.GetModelInfo(30);
  if (!info.ok()) return info.status();
  PoseSource poses;
  if (command.poses_file.empty()) {
    poses = BuiltInPoses(*info, command.fps > 0 ? command.fps : 60);
  } else {
    absl::StatusOr<PoseSource> file = PoseFile(command.poses_file, info->parts_size());
    if (!file.ok()) return file.status();
    poses = std::move(*file);
  }
  FrameSink sink;
  Faces faces;
  if (!command.out_dir.empty()) {
    std::error_code ec;
    std::filesystem::create_directories(command.out_dir, ec);
    if (ec) {
      return absl::PermissionDeniedError(
          absl::StrCat("--out: cannot create '", command.out_dir, "': ", ec.message()));
    }
    absl::StatusOr<Faces> f = FacesFromInfo(*info);
    if (!f.ok()) return f.status();
    faces = std::move(*f);
    sink = [&](const v1::AnimateFrameResult& frame, const v1::AnimateReady& ready) {
      absl::StatusOr<Vertices> v = DecodeFrame(frame, ready.encoding(), ready.quantization_step_m(),
                                               static_cast<int>(ready.num_vertices()));
      if (!v.ok()) return v.status();
      return WriteMesh(absl::StrFormat("%s/frame_%06d.ply", command.out_dir, frame.frame_id()), *v,
                       faces);
    };
  }
  absl::StatusOr<AnimateReport> report = RunAnimate(client, config, poses, sink);
  if (!report.ok()) return report.status();
  out << absl::StrFormat(
      "animate: %d frames of %d vertices (%s, %d bytes each) in %.3f s: %.1f frames/s\n"
      "  latency p50 %.3f ms, p90 %.3f ms, p99 %.3f ms, max %.3f ms (window %d)\n"
      "  server per frame mean %.1f us, p99 %.1f us, max %.1f us; rig %.1f ms",
      report->frames, report->num_vertices, command.encoding, report->bytes_per_frame,
      report->seconds, report->fps, report->latency_ms.p50, report->latency_ms.p90,
      report->latency_ms.p99, report->latency_ms.max, config.window, report->server_us.mean,
      report->server_us.p99, report->server_us.max, report->rig_ms);
  if (report->encoding == v1::VERTEX_ENCODING_INT16) {
    out << absl::StrFormat("; int16 step %.3g mm, %d clamped", 1e3 * report->quantization_step_m,
                           report->clamped);
  }
  out << "\n";
  if (!command.json.empty()) {
    nlohmann::json j = {{"frames", report->frames},
                        {"seconds", report->seconds},
                        {"fps", report->fps},
                        {"p50_ms", report->latency_ms.p50},
                        {"p90_ms", report->latency_ms.p90},
                        {"p99_ms", report->latency_ms.p99},
                        {"max_ms", report->latency_ms.max},
                        {"server_mean_us", report->server_us.mean},
                        {"server_p99_us", report->server_us.p99},
                        {"server_max_us", report->server_us.max},
                        {"encoding", command.encoding},
                        {"num_vertices", report->num_vertices},
                        {"bytes_per_frame", report->bytes_per_frame},
                        {"quantization_step_m", report->quantization_step_m},
                        {"clamped", report->clamped},
                        {"rig_ms", report->rig_ms},
                        {"window", config.window},
                        {"target_fps", command.fps}};
    if (absl::Status st = WriteFileAtomically(command.json, j.dump(2) + "\n"); !st.ok()) return st;
  }
  return absl::OkStatus();
}

absl::Status RunBenchCommand(BodyModelClient& client, const BenchCommand& command,
                             std::ostream& out) {
  BenchConfig config = command.config;
  if (absl::Status st = ParseMix(command.mix, &config); !st.ok()) return st;
  absl::StatusOr<BenchReport> report = RunBench(client, config);
  if (!report.ok()) return report.status();
  out << absl::StrFormat(
      "bench: %d requests in %.2f s (concurrency %d, mix %s): %.1f ok/s\n"
      "  latency p50 %.2f ms, p90 %.2f ms, p99 %.2f ms, max %.2f ms\n",
      report->requests, report->seconds, config.concurrency, command.mix, report->throughput_rps,
      report->latency_ms.p50, report->latency_ms.p90, report->latency_ms.p99,
      report->latency_ms.max);
  for (const auto& [name, op] : report->ops) {
    out << absl::StrFormat("  %-8s %6d requests, %d errors, p50 %.2f ms, p99 %.2f ms\n", name,
                           op.requests, op.errors, op.latency_ms.p50, op.latency_ms.p99);
  }
  if (report->errors.empty()) {
    out << "  errors: none\n";
  } else {
    for (const auto& [code, n] : report->errors) out << "  errors " << code << ": " << n << "\n";
  }
  if (!command.json.empty()) {
    if (absl::Status st = WriteFileAtomically(command.json, ToJson(*report).dump(2) + "\n");
        !st.ok()) {
      return st;
    }
  }
  return absl::OkStatus();
}

}  // namespace symscape::client
