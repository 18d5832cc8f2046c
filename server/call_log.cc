#include "server/call_log.h"

#include <spdlog/spdlog.h>

#include "absl/strings/str_cat.h"

namespace symscape::server {
namespace {

void AppendStage(std::string* line, const char* name, double ms) {
  if (ms >= 0) absl::StrAppend(line, " ", name, "=", absl::SixDigits(ms));
}

}  // namespace

void CallLog::Write(const absl::Status& status) const {
  std::string line = absl::StrCat("req=", id, " method=", method, " peer=", peer,
                                  " in_bytes=", request_bytes, " out_bytes=", response_bytes);
  if (!detail.empty()) absl::StrAppend(&line, " ", detail);
  absl::StrAppend(&line, " status=", absl::StatusCodeToString(status.code()));
  AppendStage(&line, "decode_ms", decode_ms);
  AppendStage(&line, "queue_ms", queue_ms);
  AppendStage(&line, "compute_ms", compute_ms);
  AppendStage(&line, "encode_ms", encode_ms);
  AppendStage(&line, "total_ms", MillisecondsSince(start));
  if (!status.ok()) absl::StrAppend(&line, " error=\"", status.message(), "\"");
  switch (status.code()) {
    case absl::StatusCode::kOk:
      spdlog::info("{}", line);
      break;
    case absl::StatusCode::kInternal:
    case absl::StatusCode::kUnknown:
    case absl::StatusCode::kDataLoss:
      spdlog::error("{}", line);
      break;
    default:
      spdlog::warn("{}", line);
  }
}

}  // namespace symscape::server
