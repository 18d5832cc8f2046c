#include "client/animate.h"

#include <algorithm>
#include <chrono>
#include <cmath>
#include <condition_variable>
#include <fstream>
#include <map>
#include <memory>
#include <mutex>
#include <sstream>
#include <thread>

#include "absl/strings/numbers.h"
#include "absl/strings/str_cat.h"
#include "absl/strings/str_split.h"

namespace symscape::client {
namespace {

using Clock = std::chrono::steady_clock;
constexpr double kPi = 3.14159265358979323846;
constexpr double kWalkPeriodS = 1.2;

// One sinusoidal channel of a part's axis-angle rotation:
// value = bias + amplitude * sin(frequency * phase + offset).
struct Channel {
  int axis;
  double bias, amplitude, frequency, offset;
};

// A walk-like cycle in the model frame (x = left, y = up, z = forward): legs swing about x in
// antiphase, knees bend in the back half of each swing, arms are lowered from the T-pose (about z)
// and swing opposite to the legs, the torso counter-rotates about y, the head nods.
const std::map<std::string, std::vector<Channel>>& WalkChannels() {
  static const auto* channels = new std::map<std::string, std::vector<Channel>>{
      {"pelvis", {{1, 0, -0.08, 1, 0}}},
      {"abdomen", {{1, 0, -0.04, 1, 0}}},
      {"chest", {{1, 0, 0.12, 1, 0}}},
      {"neck", {{0, 0, 0.03, 2, 0}}},
      {"head", {{0, 0, 0.05, 2, 0.5}}},
      {"upperarm.L", {{2, -1.2, 0, 1, 0}, {0, 0, -0.35, 1, 0}}},
      {"upperarm.R", {{2, 1.2, 0, 1, 0}, {0, 0, 0.35, 1, 0}}},
      {"forearm.L", {{0, -0.3, -0.15, 1, 0}}},
      {"forearm.R", {{0, -0.3, 0.15, 1, 0}}},
      {"hand.L", {{2, 0, 0.05, 1, 0}}},
      {"hand.R", {{2, 0, -0.05, 1, 0}}},
      {"thigh.L", {{0, 0, 0.45, 1, 0}}},
      {"thigh.R", {{0, 0, -0.45, 1, 0}}},
      {"shin.L", {{0, 0.25, 0.25, 1, -kPi / 2}}},
      {"shin.R", {{0, 0.25, -0.25, 1, -kPi / 2}}},
      {"foot.L", {{0, 0, 0.1, 1, 0}}},
      {"foot.R", {{0, 0, -0.1, 1, 0}}},
  };
  return *channels;
}

}  // namespace

PoseSource BuiltInPoses(const v1::GetModelInfoResponse& info, double motion_fps) {
  const double fps = motion_fps > 0 ? motion_fps : 60.0;
  std::vector<std::vector<Channel>> per_part;
  for (int b = 0; b < info.parts_size(); ++b) {
    const auto it = WalkChannels().find(info.parts(b).name());
    if (it != WalkChannels().end()) {
      per_part.push_back(it->second);
    } else if (b == 0) {
      per_part.push_back({});
    } else {  // unknown part tree: a gentle swing per part, phases spread out
      per_part.push_back({{b % 3, 0, 0.2, 1, 0.7 * b}});
    }
  }
  return [per_part, fps](int64_t index, v1::Pose* pose) {
    const double phase = 2 * kPi * static_cast<double>(index) / (kWalkPeriodS * fps);
    auto* r = pose->mutable_rotations();
    r->Resize(static_cast<int>(3 * per_part.size()), 0.0);
    for (size_t b = 0; b < per_part.size(); ++b) {
      double w[3] = {0, 0, 0};
      for (const Channel& c : per_part[b]) {
        w[c.axis] += c.bias + c.amplitude * std::sin(c.frequency * phase + c.offset);
      }
      for (int k = 0; k < 3; ++k) r->Set(static_cast<int>(3 * b) + k, w[k]);
    }
    v1::Vec3* t = pose->mutable_translation();
    t->set_x(0);
    t->set_y(0.01 * std::cos(2 * phase));  // the body bobs twice per cycle
    t->set_z(0);
  };
}

absl::StatusOr<PoseSource> PoseFile(const std::string& path, int num_parts) {
  std::ifstream in(path);
  if (!in) return absl::NotFoundError(absl::StrCat("poses: cannot open '", path, "'"));
  auto frames = std::make_shared<std::vector<std::vector<double>>>();
  const size_t want = static_cast<size_t>(3 * num_parts + 3);
  std::string line;
  int line_number = 0;
  while (std::getline(in, line)) {
    ++line_number;
    const size_t hash = line.find('#');
    if (hash != std::string::npos) line.resize(hash);
    std::vector<double> values;
    for (absl::string_view token :
         absl::StrSplit(line, absl::ByAnyChar(" \t,\r"), absl::SkipEmpty())) {
      double v;
      if (!absl::SimpleAtod(token, &v) || !std::isfinite(v)) {
        return absl::InvalidArgumentError(
            absl::StrCat(path, ":", line_number, ": '", token, "' is not a finite number"));
      }
      values.push_back(v);
    }
    if (values.empty()) continue;
    if (values.size() != want) {
      return absl::InvalidArgumentError(absl::StrCat(path, ":", line_number, ": ", values.size(),
                                                     " values, need 3 * ", num_parts,
                                                     " rotations + 3 translation = ", want));
    }
    frames->push_back(std::move(values));
  }
  if (frames->empty()) return absl::InvalidArgumentError(absl::StrCat(path, ": no poses"));
  return PoseSource([frames, num_parts](int64_t index, v1::Pose* pose) {
    const std::vector<double>& v = (*frames)[static_cast<size_t>(index) % frames->size()];
    pose->mutable_rotations()->Assign(v.begin(), v.begin() + 3 * num_parts);
    pose->mutable_translation()->set_x(v[3 * num_parts]);
    pose->mutable_translation()->set_y(v[3 * num_parts + 1]);
    pose->mutable_translation()->set_z(v[3 * num_parts + 2]);
  });
}

namespace {

// What the streams of one RunAnimate have achieved so far; a resumed stream continues it.
struct AnimateProgress {
  int64_t next_frame = 0;  // first frame not yet received
  bool have_ready = false;
  v1::AnimateReady ready;  // of the first stream
  AnimateReport report;
  std::vector<double> latency_ms, server_us;
  Clock::time_point last;
};

// A stream ended by the server side rather than by us: the replica went away (UNAVAILABLE) or
// cancelled the stream at the end of its shutdown grace (CANCELLED, which we never cause
// ourselves without also having an error of our own to return).
bool Resumable(const grpc::Status& status) {
  return status.error_code() == grpc::StatusCode::UNAVAILABLE ||
         status.error_code() == grpc::StatusCode::CANCELLED;
}

// One Animate stream: sends the shape, then frames from progress->next_frame on, and records what
// comes back. Returns the stream's final status; `local` gets an error of our own (a frame the
// sink rejected, a malformed reply), which is never resumed.
grpc::Status RunOneStream(BodyModelClient& client, const AnimateConfig& config,
                          const PoseSource& poses, const FrameSink& sink, Clock::time_point t0,
                          std::chrono::system_clock::time_point deadline, AnimateProgress* progress,
                          absl::Status* local) {
  grpc::ClientContext context;
  if (config.timeout_s > 0) context.set_deadline(deadline);
  auto stream = client.stub().Animate(&context);

  v1::AnimateRequest start;
  *start.mutable_start()->mutable_shape() = config.shape;
  start.mutable_start()->set_encoding(config.encoding);
  v1::AnimateResponse response;
  if (!stream->Write(start) || !stream->Read(&response) || !response.has_ready()) {
    stream->WritesDone();
    grpc::Status status = stream->Finish();
    if (status.ok()) {
      *local = absl::InternalError("Animate: the server did not answer 'start' with 'ready'");
    }
    return status;
  }
  if (!progress->have_ready) {
    progress->ready = response.ready();
    progress->have_ready = true;
  } else if (response.ready().num_vertices() != progress->ready.num_vertices() ||
             response.ready().encoding() != progress->ready.encoding() ||
             response.ready().quantization_step_m() != progress->ready.quantization_step_m()) {
    // Frames from before and after would not belong to one sequence.
    *local = absl::FailedPreconditionError(
        "Animate: the replica the stream resumed on serves a different model or encoding");
    context.TryCancel();
    stream->Finish();
    return grpc::Status::OK;
  }
  const v1::AnimateReady& ready = progress->ready;

  // Send times by frame id; at most `window` frames are in flight, so a ring of that size holds
  // every outstanding one.
  const size_t ring = static_cast<size_t>(config.window);
  std::vector<Clock::time_point> sent(ring);
  std::mutex mu;
  std::condition_variable cv;
  int in_flight = 0;
  bool stop_writing = false;
  const int64_t first = progress->next_frame;

  std::thread writer([&] {
    v1::AnimateRequest request;
    v1::AnimateFrame* frame = request.mutable_frame();
    for (int64_t i = first; i < config.frames; ++i) {
      poses(i, frame->mutable_pose());
      frame->set_frame_id(static_cast<uint64_t>(i));
      if (config.fps > 0) {
        // Paced on the whole sequence's clock: after a resume, late frames go out at once.
        std::this_thread::sleep_until(
            t0 + std::chrono::duration_cast<Clock::duration>(
                     std::chrono::duration<double>(static_cast<double>(i) / config.fps)));
      }
      {
        std::unique_lock<std::mutex> lock(mu);
        cv.wait(lock, [&] { return in_flight < config.window || stop_writing; });
        if (stop_writing) break;
        sent[static_cast<size_t>(i) % ring] = Clock::now();
        ++in_flight;
      }
      if (!stream->Write(request)) break;
    }
    stream->WritesDone();
  });

  bool read_failed = false;
  while (progress->next_frame < config.frames) {
    if (!stream->Read(&response)) {
      read_failed = true;
      break;
    }
    const Clock::time_point now = Clock::now();
    if (!response.has_frame()) {
      *local = absl::InternalError("Animate: expected a frame");
      break;
    }
    const v1::AnimateFrameResult& frame = response.frame();
    if (frame.frame_id() < static_cast<uint64_t>(progress->next_frame) ||
        frame.frame_id() >= static_cast<uint64_t>(config.frames)) {
      *local = absl::InternalError(absl::StrCat("Animate: got frame ", frame.frame_id(),
                                                " while expecting ", progress->next_frame));
      break;
    }
    {
      std::lock_guard<std::mutex> lock(mu);
      progress->latency_ms.push_back(
          std::chrono::duration<double, std::milli>(now - sent[frame.frame_id() % ring]).count());
      --in_flight;
    }
    cv.notify_one();
    progress->server_us.push_back(static_cast<double>(frame.server_time_ns()) / 1e3);
    progress->report.bytes_per_frame = frame.vertices().size();
    progress->report.clamped += frame.clamped();
    progress->last = now;
    ++progress->report.frames;
    progress->next_frame = static_cast<int64_t>(frame.frame_id()) + 1;
    if (sink) {
      *local = sink(frame, ready);
      if (!local->ok()) break;
    }
  }
  if (progress->next_frame < config.frames) {  // unblock and stop the writer
    {
      std::lock_guard<std::mutex> lock(mu);
      stop_writing = true;
    }
    cv.notify_one();
    if (!read_failed) context.TryCancel();  // our own error: end the call now
  }
  writer.join();
  return stream->Finish();
}

}  // namespace

absl::StatusOr<AnimateReport> RunAnimate(BodyModelClient& client, const AnimateConfig& config,
                                         const PoseSource& poses, const FrameSink& sink) {
  if (config.frames < 1) return absl::InvalidArgumentError("frames: must be >= 1");
  if (config.window < 1) return absl::InvalidArgumentError("window: must be >= 1");
  if (!(config.fps >= 0)) return absl::InvalidArgumentError("fps: must be >= 0");
  if (config.max_resumes < 0) return absl::InvalidArgumentError("max_resumes: must be >= 0");

  // The timeout bounds the whole sequence, resumed streams included.
  const auto deadline = std::chrono::system_clock::now() +
                        std::chrono::duration_cast<std::chrono::system_clock::duration>(
                            std::chrono::duration<double>(std::max(0.0, config.timeout_s)));
  const Clock::time_point t0 = Clock::now();
  AnimateProgress progress;
  progress.last = t0;
  progress.latency_ms.reserve(static_cast<size_t>(config.frames));
  progress.server_us.reserve(static_cast<size_t>(config.frames));
  for (int attempt = 0;; ++attempt) {
    absl::Status local;
    const int64_t before = progress.next_frame;
    const grpc::Status status =
        RunOneStream(client, config, poses, sink, t0, deadline, &progress, &local);
    if (!local.ok()) return local;
    if (progress.next_frame >= config.frames) break;
    if (status.ok()) {
      return absl::InternalError(absl::StrCat("Animate: the stream ended after ",
                                              progress.report.frames, " of ", config.frames,
                                              " frames"));
    }
    // A stream that made progress resets the budget: it is the consecutive failures that count.
    if (progress.next_frame > before) attempt = 0;
    if (!Resumable(status) || attempt >= config.max_resumes) return FromGrpcStatus(status);
    ++progress.report.resumes;
    // The channel's balancer picks a replica anew; back off a little so that a replica that is
    // going away has been marked down by then.
    std::this_thread::sleep_for(std::chrono::milliseconds(100 << std::min(attempt, 4)));
  }
  AnimateReport report = std::move(progress.report);
  report.num_vertices = static_cast<int>(progress.ready.num_vertices());
  report.encoding = progress.ready.encoding();
  report.quantization_step_m = progress.ready.quantization_step_m();
  report.rig_ms = progress.ready.rig_ms();
  report.seconds = std::chrono::duration<double>(progress.last - t0).count();
  report.fps = report.seconds > 0 ? static_cast<double>(report.frames) / report.seconds : 0;
  report.latency_ms = Summarize(&progress.latency_ms);
  report.server_us = Summarize(&progress.server_us);
  return report;
}

}  // namespace symscape::client
