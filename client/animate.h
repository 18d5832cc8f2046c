// The animate command: streams a pose sequence through Animate and measures rate and latency.
#ifndef SYMSCAPE_CLIENT_ANIMATE_H_
#define SYMSCAPE_CLIENT_ANIMATE_H_

#include <cstdint>
#include <functional>
#include <string>
#include <vector>

#include "absl/status/status.h"
#include "absl/status/statusor.h"
#include "client/body_model_client.h"
#include "client/stats.h"
#include "symscape/v1/body_model_service.pb.h"

namespace symscape::client {

// Fills the pose of frame `index` (0-based).
using PoseSource = std::function<void(int64_t index, v1::Pose* pose)>;

// A smooth walking-like motion derived from the part names of `info` (sinusoidal leg, arm, torso
// and head swings, arms lowered from the T-pose; period 1.2 s of motion at `motion_fps`). Parts
// with unknown names get a small sinusoid each, so any part tree animates.
PoseSource BuiltInPoses(const v1::GetModelInfoResponse& info, double motion_fps);

// Poses from a text file: one frame per line, 3 * num_parts rotation values (axis-angle, radians)
// and then 3 translation values (metres), whitespace-separated; '#' starts a comment. Frames
// cycle when more are requested than the file holds. InvalidArgument naming the line.
absl::StatusOr<PoseSource> PoseFile(const std::string& path, int num_parts);

struct AnimateConfig {
  int64_t frames = 600;  // frames to send, >= 1
  double fps = 0;        // send rate; 0 = as fast as the stream allows
  v1::VertexEncoding encoding = v1::VERTEX_ENCODING_INT16;
  int window = 2;         // frames in flight at most, >= 1
  v1::ShapeParams shape;  // empty: the neutral body
  double timeout_s = 0;   // whole sequence, resumed streams included; 0 = none
  // A stream the server side ends (UNAVAILABLE: the replica went away; CANCELLED: it was
  // cancelled at the end of a shutdown) is reopened up to this many times in a row, on whichever
  // replica the channel picks: the shape is sent again and the sequence continues from the first
  // frame not yet received. 0 = fail with the stream's status.
  int max_resumes = 3;
};

struct AnimateReport {
  int64_t frames = 0;       // frames received
  double seconds = 0;       // first frame sent to last frame received
  double fps = 0;           // frames / seconds
  LatencyStats latency_ms;  // send to receive, per frame
  LatencyStats server_us;   // server time per frame
  double rig_ms = 0;
  int num_vertices = 0;
  v1::VertexEncoding encoding = v1::VERTEX_ENCODING_FLOAT32;
  double quantization_step_m = 0;
  uint64_t bytes_per_frame = 0;
  uint64_t clamped = 0;  // int16 coordinates clamped over the run
  int resumes = 0;       // streams reopened after the server side ended one
};

// Called with every received frame, in order (on the reading thread); an error ends the stream.
using FrameSink =
    std::function<absl::Status(const v1::AnimateFrameResult& frame, const v1::AnimateReady& ready)>;

// Runs the sequence on one stream, resuming it on another when the server side ends it (see
// max_resumes). Errors: the last stream's status, FailedPrecondition when the stream resumed on a
// replica with another model, or InvalidArgument for a bad config.
absl::StatusOr<AnimateReport> RunAnimate(BodyModelClient& client, const AnimateConfig& config,
                                         const PoseSource& poses, const FrameSink& sink = nullptr);

}  // namespace symscape::client

#endif  // SYMSCAPE_CLIENT_ANIMATE_H_
