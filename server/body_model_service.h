// symscape.v1.BodyModelService on gRPC's callback API. Handlers validate on the gRPC thread (cheap,
// bounded by the message size) and hand every long operation to the bounded worker pool; nothing
// here blocks a gRPC thread.
#ifndef SYMSCAPE_SERVER_BODY_MODEL_SERVICE_H_
#define SYMSCAPE_SERVER_BODY_MODEL_SERVICE_H_

#include <atomic>
#include <chrono>
#include <cstdint>
#include <functional>
#include <memory>

#include <google/protobuf/message.h>
#include <grpcpp/grpcpp.h>

#include "absl/status/statusor.h"
#include "absl/strings/string_view.h"
#include "server/call_log.h"
#include "server/proto_conversions.h"
#include "server/server_options.h"
#include "server/worker_pool.h"
#include "symscape/body_model.h"
#include "symscape/fit.h"
#include "symscape/v1/body_model_service.grpc.pb.h"

namespace symscape::server {

// symscape::Fit's signature. Injectable so that tests can exercise scheduling (queue full,
// cancellation, shutdown) with a fit of controlled length; the server binary always uses Fit.
using FitFunction = std::function<absl::StatusOr<FitResult>(const BodyModel&, const PointCloud&,
                                                            const FitOptions&)>;

// Why a running operation should stop, polled between solver iterations.
class StopCondition {
 public:
  // `cancelled` (may be null) is an extra flag set by a reactor's OnCancel.
  StopCondition(const grpc::CallbackServerContext* context, const std::atomic<bool>* cancelled);
  bool ShouldStop() const;
  // Seconds until the call's deadline (infinity without one).
  double RemainingS() const;
  // The status for a stopped operation: DeadlineExceeded or Cancelled, naming `what`.
  absl::Status StoppedStatus(absl::string_view what) const;

 private:
  const grpc::CallbackServerContext* context_;
  const std::atomic<bool>* cancelled_;
  std::chrono::steady_clock::time_point deadline_;
  bool has_deadline_ = false;
};

class BodyModelServiceImpl final : public v1::BodyModelService::CallbackService {
 public:
  // `model` must be non-null; `options` validated by the caller; empty `fit` means symscape::Fit.
  BodyModelServiceImpl(std::shared_ptr<const BodyModel> model, ServerOptions options,
                       FitFunction fit = nullptr);
  ~BodyModelServiceImpl() override;

  grpc::ServerUnaryReactor* GetModelInfo(grpc::CallbackServerContext* context,
                                         const v1::GetModelInfoRequest* request,
                                         v1::GetModelInfoResponse* response) override;
  grpc::ServerUnaryReactor* Fit(grpc::CallbackServerContext* context, const v1::FitRequest* request,
                                v1::FitResponse* response) override;
  grpc::ServerWriteReactor<v1::FitStreamResponse>* FitStream(
      grpc::CallbackServerContext* context, const v1::FitRequest* request) override;
  grpc::ServerUnaryReactor* Synthesize(grpc::CallbackServerContext* context,
                                       const v1::SynthesizeRequest* request,
                                       v1::SynthesizeResponse* response) override;
  grpc::ServerBidiReactor<v1::AnimateRequest, v1::AnimateResponse>* Animate(
      grpc::CallbackServerContext* context) override;
  grpc::ServerUnaryReactor* Benchmark(grpc::CallbackServerContext* context,
                                      const v1::BenchmarkRequest* request,
                                      v1::BenchmarkResponse* response) override;

  // From now on new calls get UNAVAILABLE; calls already admitted continue.
  void StartDraining() { draining_.store(true); }
  bool draining() const { return draining_.load(); }
  // Joins the workers after the gRPC server has finished every call.
  void ShutdownWorkers() { pool_.Shutdown(); }

  // Snapshot counters, for tests and logs.
  int busy_workers() const { return pool_.busy(); }
  int queued_tasks() const { return pool_.queued(); }
  int open_streams() const { return open_streams_.load(); }
  uint64_t calls() const { return next_call_id_.load(); }  // calls received so far

  const BodyModel& model() const { return *model_; }
  const ServerOptions& options() const { return options_; }

 private:
  friend class FitStreamReactor;
  friend class AnimateReactor;

  // Decoding and the fit itself, shared by Fit and FitStream; runs on a worker.
  absl::Status RunFit(const StopCondition& stop, FitJob* job,
                      std::function<void(const FitProgress&)> progress, v1::FitResponse* response,
                      CallLog* log) const;
  // The path every unary rpc with a long operation shares: on the gRPC thread, admission and
  // `decode(CallLog*) -> absl::Status` (timed as decode_ms); then on a worker,
  // `work(const StopCondition&, CallLog*) -> absl::Status`, which fills `response`. The call is
  // logged and finished exactly once on every path (refused, bad request, queue full, done).
  template <typename Decode, typename Work>
  grpc::ServerUnaryReactor* AdmitAndSchedule(const char* method,
                                             grpc::CallbackServerContext* context,
                                             const google::protobuf::Message& request,
                                             google::protobuf::Message* response, Decode decode,
                                             Work work);
  uint64_t NextCallId() { return next_call_id_.fetch_add(1) + 1; }
  // UNAVAILABLE while draining; else OK.
  absl::Status Admit() const;
  absl::Status QueueFullError() const;

  std::shared_ptr<const BodyModel> model_;
  const ServerOptions options_;
  const RequestLimits limits_;
  FitFunction fit_;
  v1::GetModelInfoResponse info_;  // built once
  std::atomic<bool> draining_{false};
  std::atomic<int> open_streams_{0};
  std::atomic<uint64_t> next_call_id_{0};
  WorkerPool pool_;  // last: its threads stop before the rest is destroyed
};

}  // namespace symscape::server

#endif  // SYMSCAPE_SERVER_BODY_MODEL_SERVICE_H_
