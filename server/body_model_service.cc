#include "server/body_model_service.h"

#include <algorithm>
#include <limits>
#include <mutex>
#include <string>
#include <utility>

#include <google/protobuf/arena.h>

#include "absl/strings/str_cat.h"
#include "server/benchmark.h"
#include "server/grpc_status.h"
#include "symscape/status_macros.h"

namespace symscape::server {

constexpr char kRequestIdKey[] = "symscape-request-id";

// ----------------------------------------------------------------------------------------------
// StopCondition

StopCondition::StopCondition(const grpc::CallbackServerContext* context,
                             const std::atomic<bool>* cancelled)
    : context_(context), cancelled_(cancelled) {
  if (context_ == nullptr) return;
  const auto deadline = context_->deadline();
  const auto now = std::chrono::system_clock::now();
  // gRPC reports "no deadline" as time_point::max(); anything a year out counts as none.
  if (deadline < now + std::chrono::hours(24 * 365)) {
    has_deadline_ = true;
    deadline_ = Clock::now() + std::chrono::duration_cast<Clock::duration>(deadline - now);
  }
}

bool StopCondition::ShouldStop() const {
  if (cancelled_ != nullptr && cancelled_->load(std::memory_order_relaxed)) return true;
  if (context_ != nullptr && context_->IsCancelled()) return true;
  return has_deadline_ && Clock::now() >= deadline_;
}

double StopCondition::RemainingS() const {
  if (!has_deadline_) return std::numeric_limits<double>::infinity();
  return std::chrono::duration<double>(deadline_ - Clock::now()).count();
}

absl::Status StopCondition::StoppedStatus(absl::string_view what) const {
  if (has_deadline_ && Clock::now() >= deadline_) {
    return absl::DeadlineExceededError(absl::StrCat(what, " stopped: the call's deadline passed"));
  }
  return absl::CancelledError(absl::StrCat(what, " stopped: the call was cancelled"));
}

namespace {

CallLog StartLog(uint64_t id, const char* method, const grpc::CallbackServerContext* context,
                 size_t request_bytes) {
  CallLog log;
  log.id = id;
  log.method = method;
  log.peer = context->peer();
  log.request_bytes = request_bytes;
  return log;
}

// Logs and finishes a unary call; nothing of the call may be touched afterwards.
void FinishUnary(grpc::CallbackServerContext* context, grpc::ServerUnaryReactor* reactor,
                 CallLog* log, const absl::Status& status, size_t response_bytes) {
  log->response_bytes = response_bytes;
  context->AddTrailingMetadata(kRequestIdKey, std::to_string(log->id));
  log->Write(status);
  reactor->Finish(ToGrpcStatus(status));
}

// The call's stage times, as its response reports them.
void SetTiming(const CallLog& log, v1::ServerTiming* timing) {
  timing->set_queue_ms(log.queue_ms);
  timing->set_decode_ms(log.decode_ms);
  timing->set_compute_ms(log.compute_ms);
  timing->set_encode_ms(log.encode_ms);
}

}  // namespace

// ----------------------------------------------------------------------------------------------
// BodyModelServiceImpl

BodyModelServiceImpl::BodyModelServiceImpl(std::shared_ptr<const BodyModel> model,
                                           ServerOptions options, FitFunction fit)
    : model_(std::move(model)),
      options_(std::move(options)),
      limits_(LimitsFrom(options_)),
      fit_(fit ? std::move(fit) : FitFunction(&symscape::Fit)),
      pool_(options_.workers, options_.queue_capacity) {
  EncodeModelInfo(*model_, options_, &info_);
}

BodyModelServiceImpl::~BodyModelServiceImpl() { pool_.Shutdown(); }

absl::Status BodyModelServiceImpl::Admit() const {
  if (draining_.load()) return absl::UnavailableError("the server is shutting down");
  return absl::OkStatus();
}

absl::Status BodyModelServiceImpl::QueueFullError() const {
  return absl::ResourceExhaustedError(absl::StrCat("work queue is full (", options_.workers,
                                                   " workers busy, ", options_.queue_capacity,
                                                   " requests waiting); retry with backoff"));
}

absl::Status BodyModelServiceImpl::RunFit(const StopCondition& stop, FitJob* job,
                                          std::function<void(const FitProgress&)> progress,
                                          v1::FitResponse* response, CallLog* log) const {
  if (stop.ShouldStop()) return stop.StoppedStatus("fit (while queued)");
  job->options.should_stop = [&stop] { return stop.ShouldStop(); };
  job->options.progress = std::move(progress);
  // The solver's own budget never outlives the call.
  job->options.time_limit_s =
      std::min(job->options.time_limit_s, std::max(1e-3, stop.RemainingS()));
  const Clock::time_point t0 = Clock::now();
  absl::StatusOr<FitResult> result = fit_(*model_, job->scan, job->options);
  log->compute_ms = MillisecondsSince(t0);
  if (stop.ShouldStop()) return stop.StoppedStatus("fit");
  if (!result.ok()) return result.status();
  if (result->summary.termination == FitSummary::Termination::kCancelled) {
    return stop.StoppedStatus("fit");
  }
  const Clock::time_point t1 = Clock::now();
  EncodeFitResult(*result, response);
  log->encode_ms = MillisecondsSince(t1);
  SetTiming(*log, response->mutable_timing());
  log->detail =
      absl::StrCat(log->detail, " termination=", TerminationName(result->summary.termination));
  return absl::OkStatus();
}

grpc::ServerUnaryReactor* BodyModelServiceImpl::GetModelInfo(grpc::CallbackServerContext* context,
                                                             const v1::GetModelInfoRequest* request,
                                                             v1::GetModelInfoResponse* response) {
  grpc::ServerUnaryReactor* reactor = context->DefaultReactor();
  CallLog log = StartLog(NextCallId(), "GetModelInfo", context, request->ByteSizeLong());
  const absl::Status status = GuardedCall([&]() -> absl::Status {
    SYMSCAPE_RETURN_IF_ERROR(Admit());
    response->CopyFrom(info_);
    return absl::OkStatus();
  });
  FinishUnary(context, reactor, &log, status, status.ok() ? response->ByteSizeLong() : 0);
  return reactor;
}

template <typename Decode, typename Work>
grpc::ServerUnaryReactor* BodyModelServiceImpl::AdmitAndSchedule(
    const char* method, grpc::CallbackServerContext* context,
    const google::protobuf::Message& request, google::protobuf::Message* response, Decode decode,
    Work work) {
  grpc::ServerUnaryReactor* reactor = context->DefaultReactor();
  // Shared with the worker task, which outlives this handler.
  auto log =
      std::make_shared<CallLog>(StartLog(NextCallId(), method, context, request.ByteSizeLong()));
  const absl::Status status = GuardedCall([&]() -> absl::Status {
    SYMSCAPE_RETURN_IF_ERROR(Admit());
    const Clock::time_point t0 = Clock::now();
    SYMSCAPE_RETURN_IF_ERROR(decode(log.get()));
    log->decode_ms = MillisecondsSince(t0);
    return absl::OkStatus();
  });
  if (!status.ok()) {
    FinishUnary(context, reactor, log.get(), status, 0);
    return reactor;
  }
  const Clock::time_point queued_at = Clock::now();
  const bool scheduled = pool_.TrySchedule(
      [context, reactor, response, log, queued_at, work = std::move(work)]() mutable {
        log->queue_ms = MillisecondsSince(queued_at);
        const StopCondition stop(context, nullptr);
        const absl::Status s = GuardedCall([&] { return work(stop, log.get()); });
        FinishUnary(context, reactor, log.get(), s, s.ok() ? response->ByteSizeLong() : 0);
      });
  if (!scheduled) FinishUnary(context, reactor, log.get(), QueueFullError(), 0);
  return reactor;
}

grpc::ServerUnaryReactor* BodyModelServiceImpl::Fit(grpc::CallbackServerContext* context,
                                                    const v1::FitRequest* request,
                                                    v1::FitResponse* response) {
  auto job = std::make_shared<FitJob>();
  return AdmitAndSchedule(
      "Fit", context, *request, response,
      [&](CallLog* log) -> absl::Status {
        SYMSCAPE_ASSIGN_OR_RETURN(*job, DecodeFitRequest(*request, *model_, limits_));
        log->detail = absl::StrCat("points=", job->scan.points.rows());
        return absl::OkStatus();
      },
      [this, job, response](const StopCondition& stop, CallLog* log) {
        return RunFit(stop, job.get(), nullptr, response, log);
      });
}

grpc::ServerUnaryReactor* BodyModelServiceImpl::Synthesize(grpc::CallbackServerContext* context,
                                                           const v1::SynthesizeRequest* request,
                                                           v1::SynthesizeResponse* response) {
  auto job = std::make_shared<SynthesizeJob>();
  return AdmitAndSchedule(
      "Synthesize", context, *request, response,
      [&](CallLog*) -> absl::Status {
        SYMSCAPE_ASSIGN_OR_RETURN(*job, DecodeSynthesizeRequest(*request, *model_));
        return absl::OkStatus();
      },
      [this, job, response](const StopCondition& stop, CallLog* log) -> absl::Status {
        if (stop.ShouldStop()) return stop.StoppedStatus("synthesis (while queued)");
        const Clock::time_point t0 = Clock::now();
        SYMSCAPE_ASSIGN_OR_RETURN(const Vertices mesh, model_->Synthesize(job->shape, job->pose));
        log->compute_ms = MillisecondsSince(t0);
        const Clock::time_point t1 = Clock::now();
        EncodeVertices(mesh, response->mutable_mesh());
        log->encode_ms = MillisecondsSince(t1);
        SetTiming(*log, response->mutable_timing());
        return absl::OkStatus();
      });
}

grpc::ServerUnaryReactor* BodyModelServiceImpl::Benchmark(grpc::CallbackServerContext* context,
                                                          const v1::BenchmarkRequest* request,
                                                          v1::BenchmarkResponse* response) {
  auto plan = std::make_shared<BenchmarkPlan>();
  return AdmitAndSchedule(
      "Benchmark", context, *request, response,
      [&](CallLog* log) -> absl::Status {
        SYMSCAPE_ASSIGN_OR_RETURN(*plan, DecodeBenchmarkRequest(*request, limits_));
        log->detail =
            absl::StrCat("synthesize_runs=", plan->synthesize_runs, " rig_runs=", plan->rig_runs,
                         " skin_runs=", plan->skin_runs, " fit_runs=", plan->fit_runs);
        return absl::OkStatus();
      },
      [this, plan, response](const StopCondition& stop, CallLog* log) {
        const Clock::time_point t0 = Clock::now();
        const absl::Status s = RunBenchmark(*model_, *plan, fit_, stop, response);
        log->compute_ms = MillisecondsSince(t0);
        return s;
      });
}

// ----------------------------------------------------------------------------------------------
// FitStream: progress reports are "latest wins" (one write in flight, at most one waiting), so a
// slow reader never makes the fit wait or the server queue without bound.

class FitStreamReactor final : public grpc::ServerWriteReactor<v1::FitStreamResponse> {
 public:
  FitStreamReactor(BodyModelServiceImpl* service, grpc::CallbackServerContext* context,
                   const v1::FitRequest* request)
      : service_(service),
        context_(context),
        request_(request),
        log_(StartLog(service->NextCallId(), "FitStream", context, request->ByteSizeLong())),
        stop_(context, &cancelled_) {}

  void Start() {
    const absl::Status status = GuardedCall([&]() -> absl::Status {
      SYMSCAPE_RETURN_IF_ERROR(service_->Admit());
      const Clock::time_point t0 = Clock::now();
      SYMSCAPE_ASSIGN_OR_RETURN(job_,
                                DecodeFitRequest(*request_, *service_->model_, service_->limits_));
      log_.decode_ms = MillisecondsSince(t0);
      log_.detail = absl::StrCat("points=", job_.scan.points.rows());
      return absl::OkStatus();
    });
    if (!status.ok()) return Complete(status);
    queued_at_ = Clock::now();
    if (!service_->pool_.TrySchedule([this] { Work(); })) Complete(service_->QueueFullError());
  }

  void OnWriteDone(bool ok) override {
    std::unique_lock<std::mutex> lock(mu_);
    if (finishing_) return;  // the final StartWriteAndFinish
    writing_ = false;
    if (!ok) write_failed_ = true;
    if (final_ready_) {
      finishing_ = true;
      lock.unlock();
      SendFinal();
      return;
    }
    if (has_pending_ && !write_failed_) {
      has_pending_ = false;
      writing_ = true;
      const FitProgress p = pending_;
      const double elapsed = pending_elapsed_s_;
      lock.unlock();
      WriteProgress(p, elapsed);
    }
  }

  void OnCancel() override { cancelled_.store(true); }

  void OnDone() override { delete this; }

 private:
  void Work() {
    log_.queue_ms = MillisecondsSince(queued_at_);
    fit_start_ = Clock::now();
    const absl::Status status = GuardedCall([&] {
      return service_->RunFit(
          stop_, &job_, [this](const FitProgress& p) { OnProgress(p); }, result_.mutable_result(),
          &log_);
    });
    Complete(status);
  }

  // From the fit, on the worker thread.
  void OnProgress(const FitProgress& progress) {
    const double elapsed = std::chrono::duration<double>(Clock::now() - fit_start_).count();
    std::unique_lock<std::mutex> lock(mu_);
    if (write_failed_ || final_ready_) return;
    if (writing_) {
      pending_ = progress;
      pending_elapsed_s_ = elapsed;
      has_pending_ = true;
      return;
    }
    writing_ = true;
    lock.unlock();
    WriteProgress(progress, elapsed);
  }

  void WriteProgress(const FitProgress& progress, double elapsed_s) {
    EncodeProgress(progress, elapsed_s, progress_.mutable_progress());
    StartWrite(&progress_);
  }

  void Complete(const absl::Status& status) {
    std::unique_lock<std::mutex> lock(mu_);
    final_ready_ = true;
    final_status_ = status;
    if (writing_) return;  // OnWriteDone sends it
    finishing_ = true;
    lock.unlock();
    SendFinal();
  }

  // Exactly once, with no write in flight. Nothing of `this` may be used after it.
  void SendFinal() {
    absl::Status status = final_status_;
    if (status.ok() && write_failed_) status = absl::CancelledError("the client went away");
    context_->AddTrailingMetadata(kRequestIdKey, std::to_string(log_.id));
    log_.response_bytes = status.ok() ? result_.ByteSizeLong() : 0;
    log_.Write(status);
    if (status.ok()) {
      StartWriteAndFinish(&result_, grpc::WriteOptions(), grpc::Status::OK);
    } else {
      Finish(ToGrpcStatus(status));
    }
  }

  BodyModelServiceImpl* const service_;
  grpc::CallbackServerContext* const context_;
  const v1::FitRequest* const request_;
  CallLog log_;
  std::atomic<bool> cancelled_{false};
  const StopCondition stop_;
  FitJob job_;
  Clock::time_point queued_at_, fit_start_;
  v1::FitStreamResponse progress_;
  v1::FitStreamResponse result_;

  std::mutex mu_;
  bool writing_ = false;
  bool write_failed_ = false;
  bool has_pending_ = false;
  FitProgress pending_;
  double pending_elapsed_s_ = 0;
  bool final_ready_ = false;
  bool finishing_ = false;
  absl::Status final_status_;
};

grpc::ServerWriteReactor<v1::FitStreamResponse>* BodyModelServiceImpl::FitStream(
    grpc::CallbackServerContext* context, const v1::FitRequest* request) {
  auto* reactor = new FitStreamReactor(this, context, request);
  reactor->Start();
  return reactor;
}

// ----------------------------------------------------------------------------------------------
// Animate. The rig T(β, 0) is built on a worker; each frame is then skinned on the gRPC thread
// that delivered it: the work is a bounded ~0.1 ms (one pass over the vertices), less than a
// hop to another thread would cost. Two response buffers: one being written, one being filled
// from the next frame, which is read while the previous answer is on the wire. When both are
// busy the server stops reading, so a slow client slows the stream instead of growing a queue.
// Vertices are written straight into the response's bytes field; buffers are reused, so a frame
// allocates nothing once the stream is warm.

class AnimateReactor final
    : public grpc::ServerBidiReactor<v1::AnimateRequest, v1::AnimateResponse> {
 public:
  AnimateReactor(BodyModelServiceImpl* service, grpc::CallbackServerContext* context)
      : service_(service),
        context_(context),
        model_(*service->model_),
        log_(StartLog(service->NextCallId(), "Animate", context, 0)),
        stop_(context, &cancelled_),
        arena_(ArenaOnBlock(arena_block_, sizeof(arena_block_))) {}

  void Start() {
    absl::Status status = service_->Admit();
    if (status.ok()) {
      counted_ = true;
      const int open = service_->open_streams_.fetch_add(1) + 1;
      if (open > service_->options_.max_streams) {
        status = absl::ResourceExhaustedError(absl::StrCat("too many open Animate streams (limit ",
                                                           service_->options_.max_streams, ")"));
      }
    }
    if (!status.ok()) return RequestFinish(status);
    ReadNext();
  }

  void OnReadDone(bool ok) override {
    if (!ok) {  // the client half-closed, or the stream broke
      std::unique_lock<std::mutex> lock(mu_);
      read_closed_ = true;
      if (finishing_ || in_flight_ >= 0) return;  // OnWriteDone finishes
      finishing_ = true;
      lock.unlock();
      DoFinish(absl::OkStatus());
      return;
    }
    log_.request_bytes += request_->ByteSizeLong();
    absl::Status status = GuardedCall([&] { return streaming_ ? HandleFrame() : HandleStart(); });
    if (!status.ok()) RequestFinish(status);
  }

  void OnWriteDone(bool ok) override {
    std::unique_lock<std::mutex> lock(mu_);
    if (finishing_) return;
    in_flight_ = -1;
    if (!ok) {
      finishing_ = true;
      lock.unlock();
      DoFinish(absl::CancelledError("the client went away"));
      return;
    }
    if (finish_requested_) {
      finishing_ = true;
      lock.unlock();
      DoFinish(finish_status_);
      return;
    }
    if (pending_ >= 0) {
      const int b = pending_;
      pending_ = -1;
      in_flight_ = b;
      lock.unlock();
      StartWrite(&out_[b]);
      ReadNext();
      return;
    }
    if (read_closed_) {
      finishing_ = true;
      lock.unlock();
      DoFinish(absl::OkStatus());
      return;
    }
    if (!first_read_started_) {  // `ready` went out: frames may come now
      first_read_started_ = true;
      lock.unlock();
      ReadNext();
    }
  }

  void OnCancel() override { cancelled_.store(true); }

  void OnDone() override {
    if (counted_) service_->open_streams_.fetch_sub(1);
    delete this;
  }

 private:
  absl::Status HandleStart() {
    if (request_->message_case() != v1::AnimateRequest::kStart) {
      return absl::InvalidArgumentError(
          "start: the first message of an Animate stream must be 'start' (shape and encoding)");
    }
    SYMSCAPE_ASSIGN_OR_RETURN(setup_, DecodeAnimateStart(request_->start(), model_));
    if (!service_->pool_.TrySchedule([this] { BuildRig(); })) return service_->QueueFullError();
    return absl::OkStatus();
  }

  // On a worker.
  void BuildRig() {
    const absl::Status status = GuardedCall([&]() -> absl::Status {
      if (stop_.ShouldStop()) return stop_.StoppedStatus("Animate rig build");
      const Clock::time_point t0 = Clock::now();
      SYMSCAPE_ASSIGN_OR_RETURN(rig_, model_.MakeRig(setup_.shape));
      const double rig_ms = MillisecondsSince(t0);
      log_.compute_ms = rig_ms;
      num_vertices_ = static_cast<int>(rig_.rest.rows());
      const bool int16 = setup_.encoding == v1::VERTEX_ENCODING_INT16;
      const size_t bytes = static_cast<size_t>(num_vertices_) * (int16 ? 6 : 12);
      for (v1::AnimateResponse& out : out_) {
        out.mutable_frame()->mutable_vertices()->reserve(bytes);
      }
      if (int16) scratch_.resize(static_cast<size_t>(3 * num_vertices_));
      pose_ = Pose::Rest(model_.num_parts());
      v1::AnimateReady* ready = out_[0].mutable_ready();
      ready->set_num_vertices(static_cast<uint32_t>(num_vertices_));
      ready->set_encoding(setup_.encoding);
      ready->set_quantization_step_m(setup_.quantization_step_m);
      ready->set_rig_ms(rig_ms);
      log_.detail =
          absl::StrCat("vertices=", num_vertices_, " encoding=", int16 ? "int16" : "float32");
      return absl::OkStatus();
    });
    if (!status.ok()) return RequestFinish(status);
    streaming_ = true;
    {
      std::lock_guard<std::mutex> lock(mu_);
      if (finishing_) return;
      in_flight_ = 0;
    }
    StartWrite(&out_[0]);
  }

  // On the gRPC thread that delivered the frame; reads are serial, so this is never concurrent
  // with itself.
  absl::Status HandleFrame() {
    const Clock::time_point t0 = Clock::now();
    if (request_->message_case() != v1::AnimateRequest::kFrame) {
      return absl::InvalidArgumentError(
          "frame: every message after 'start' must be a 'frame' (got another 'start' or none)");
    }
    const v1::AnimateFrame& frame = request_->frame();
    if (absl::Status s = DecodePoseInto(frame.pose(), model_.num_parts(), "frame.pose", &pose_);
        !s.ok()) {
      return absl::InvalidArgumentError(
          absl::StrCat(s.message(), " (frame_id ", frame.frame_id(), ")"));
    }
    int b;
    {
      std::lock_guard<std::mutex> lock(mu_);
      b = in_flight_ == 0 ? 1 : 0;
    }
    v1::AnimateFrameResult* result = out_[b].mutable_frame();
    result->set_frame_id(frame.frame_id());
    std::string* vertices = result->mutable_vertices();
    if (setup_.encoding == v1::VERTEX_ENCODING_INT16) {
      model_.Skin(rig_, pose_, scratch_.data());
      vertices->resize(static_cast<size_t>(num_vertices_) * 6);
      Eigen::Vector3f origin;
      result->set_clamped(QuantizeInt16(scratch_.data(), num_vertices_, setup_.quantization_step_m,
                                        vertices->data(), &origin));
      v1::Vec3* o = result->mutable_origin();
      o->set_x(origin.x());
      o->set_y(origin.y());
      o->set_z(origin.z());
    } else {
      vertices->resize(static_cast<size_t>(num_vertices_) * 12);
      // The string's heap buffer is suitably aligned for float.
      model_.Skin(rig_, pose_, reinterpret_cast<float*>(vertices->data()));
    }
    const int64_t ns =
        std::chrono::duration_cast<std::chrono::nanoseconds>(Clock::now() - t0).count();
    result->set_server_time_ns(ns);
    frames_.fetch_add(1, std::memory_order_relaxed);
    frame_ns_total_.fetch_add(ns, std::memory_order_relaxed);
    int64_t prev_max = frame_ns_max_.load(std::memory_order_relaxed);
    while (ns > prev_max && !frame_ns_max_.compare_exchange_weak(prev_max, ns)) {
    }
    response_bytes_.fetch_add(vertices->size(), std::memory_order_relaxed);

    std::unique_lock<std::mutex> lock(mu_);
    if (finishing_ || finish_requested_) return absl::OkStatus();
    if (in_flight_ >= 0) {
      pending_ = b;  // OnWriteDone writes it and reads on
      return absl::OkStatus();
    }
    in_flight_ = b;
    lock.unlock();
    StartWrite(&out_[b]);
    ReadNext();
    return absl::OkStatus();
  }

  // Requests are parsed into an arena that is reset before every read: a frame's pose lands in
  // the arena's fixed first block, so reading a frame allocates nothing in our code.
  static google::protobuf::ArenaOptions ArenaOnBlock(char* block, size_t size) {
    google::protobuf::ArenaOptions options;
    options.initial_block = block;
    options.initial_block_size = size;
    return options;
  }
  void ReadNext() {
    arena_.Reset();
    request_ = google::protobuf::Arena::CreateMessage<v1::AnimateRequest>(&arena_);
    StartRead(request_);
  }

  // Finishes now, or after the write in flight completes.
  void RequestFinish(const absl::Status& status) {
    std::unique_lock<std::mutex> lock(mu_);
    if (finishing_ || finish_requested_) return;
    if (in_flight_ >= 0) {
      finish_requested_ = true;
      finish_status_ = status;
      return;
    }
    finishing_ = true;
    lock.unlock();
    DoFinish(status);
  }

  // Exactly once, with no write in flight.
  void DoFinish(const absl::Status& status) {
    const int64_t frames = frames_.load();
    const double mean_us = frames > 0 ? frame_ns_total_.load() / 1e3 / frames : 0.0;
    log_.detail =
        absl::StrCat(log_.detail, " frames=", frames, " frame_mean_us=", absl::SixDigits(mean_us),
                     " frame_max_us=", absl::SixDigits(frame_ns_max_.load() / 1e3));
    log_.response_bytes = response_bytes_.load();
    context_->AddTrailingMetadata(kRequestIdKey, std::to_string(log_.id));
    log_.Write(status);
    // The slot is free before the client can see the status: a client that opens its next stream
    // as soon as this one ends must not find the old one still counted (OnDone runs later).
    if (counted_) {
      counted_ = false;
      service_->open_streams_.fetch_sub(1);
    }
    Finish(ToGrpcStatus(status));
  }

  BodyModelServiceImpl* const service_;
  grpc::CallbackServerContext* const context_;
  const BodyModel& model_;
  CallLog log_;
  std::atomic<bool> cancelled_{false};
  const StopCondition stop_;
  bool counted_ = false;

  alignas(16) char arena_block_[4096];
  google::protobuf::Arena arena_;
  v1::AnimateRequest* request_ = nullptr;  // on arena_
  AnimateSetup setup_;
  SkinningRig rig_;
  int num_vertices_ = 0;
  Pose pose_;
  std::vector<float> scratch_;  // int16 only: skinned float32 vertices before quantization
  std::atomic<bool> streaming_{false};
  v1::AnimateResponse out_[2];

  std::atomic<int64_t> frames_{0}, frame_ns_total_{0}, frame_ns_max_{0};
  std::atomic<uint64_t> response_bytes_{0};

  std::mutex mu_;
  int in_flight_ = -1;  // buffer being written
  int pending_ = -1;    // buffer filled, waiting for the write in flight
  bool read_closed_ = false;
  bool first_read_started_ = false;
  bool finish_requested_ = false;
  bool finishing_ = false;
  absl::Status finish_status_;
};

grpc::ServerBidiReactor<v1::AnimateRequest, v1::AnimateResponse>* BodyModelServiceImpl::Animate(
    grpc::CallbackServerContext* context) {
  auto* reactor = new AnimateReactor(this, context);
  reactor->Start();
  return reactor;
}

}  // namespace symscape::server
