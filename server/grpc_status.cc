#include "server/grpc_status.h"

namespace symscape::server {
namespace {

// absl::StatusCode and grpc::StatusCode both follow google.rpc.Code: the conversion is a cast.
#define SYMSCAPE_SAME_CODE(absl_code, grpc_code)                   \
  static_assert(static_cast<int>(absl::StatusCode::absl_code) ==   \
                    static_cast<int>(grpc::StatusCode::grpc_code), \
                "absl::StatusCode::" #absl_code " != grpc::StatusCode::" #grpc_code)
SYMSCAPE_SAME_CODE(kOk, OK);
SYMSCAPE_SAME_CODE(kCancelled, CANCELLED);
SYMSCAPE_SAME_CODE(kUnknown, UNKNOWN);
SYMSCAPE_SAME_CODE(kInvalidArgument, INVALID_ARGUMENT);
SYMSCAPE_SAME_CODE(kDeadlineExceeded, DEADLINE_EXCEEDED);
SYMSCAPE_SAME_CODE(kNotFound, NOT_FOUND);
SYMSCAPE_SAME_CODE(kAlreadyExists, ALREADY_EXISTS);
SYMSCAPE_SAME_CODE(kPermissionDenied, PERMISSION_DENIED);
SYMSCAPE_SAME_CODE(kResourceExhausted, RESOURCE_EXHAUSTED);
SYMSCAPE_SAME_CODE(kFailedPrecondition, FAILED_PRECONDITION);
SYMSCAPE_SAME_CODE(kAborted, ABORTED);
SYMSCAPE_SAME_CODE(kOutOfRange, OUT_OF_RANGE);
SYMSCAPE_SAME_CODE(kUnimplemented, UNIMPLEMENTED);
SYMSCAPE_SAME_CODE(kInternal, INTERNAL);
SYMSCAPE_SAME_CODE(kUnavailable, UNAVAILABLE);
SYMSCAPE_SAME_CODE(kDataLoss, DATA_LOSS);
SYMSCAPE_SAME_CODE(kUnauthenticated, UNAUTHENTICATED);
#undef SYMSCAPE_SAME_CODE

}  // namespace

grpc::Status ToGrpcStatus(const absl::Status& status) {
  if (status.ok()) return grpc::Status::OK;
  return grpc::Status(static_cast<grpc::StatusCode>(status.code()), std::string(status.message()));
}

absl::Status FromGrpcStatus(const grpc::Status& status) {
  if (status.ok()) return absl::OkStatus();
  return absl::Status(static_cast<absl::StatusCode>(status.error_code()), status.error_message());
}

}  // namespace symscape::server
