// The one place where absl::Status becomes grpc::Status, and the exception guard for handlers.
#ifndef SYMSCAPE_SERVER_GRPC_STATUS_H_
#define SYMSCAPE_SERVER_GRPC_STATUS_H_

#include <exception>
#include <new>
#include <string>
#include <utility>

#include <grpcpp/support/status.h>

#include "absl/status/status.h"
#include "absl/strings/str_cat.h"

namespace symscape::server {

// Same code, same message (absl and gRPC codes both follow google.rpc.Code).
grpc::Status ToGrpcStatus(const absl::Status& status);
// The reverse, for code that receives gRPC results (tests, the client).
absl::Status FromGrpcStatus(const grpc::Status& status);

// Runs `fn` (returning absl::Status); nothing thrown below a handler may escape it.
template <typename Fn>
absl::Status GuardedCall(Fn&& fn) noexcept {
  try {
    return std::forward<Fn>(fn)();
  } catch (const std::bad_alloc&) {
    return absl::ResourceExhaustedError("out of memory while serving the request");
  } catch (const std::exception& e) {
    return absl::InternalError(absl::StrCat("unexpected exception: ", e.what()));
  } catch (...) {
    return absl::InternalError("unexpected non-standard exception");
  }
}

}  // namespace symscape::server

#endif  // SYMSCAPE_SERVER_GRPC_STATUS_H_
