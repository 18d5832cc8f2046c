// Early-return helpers for absl::Status (Abseil 20220623 ships none).
#ifndef SYMSCAPE_STATUS_MACROS_H_
#define SYMSCAPE_STATUS_MACROS_H_

#include <utility>

#include "absl/status/status.h"
#include "absl/status/statusor.h"

#define SYMSCAPE_RETURN_IF_ERROR(expr)                                                             \
  do {                                                                                             \
    if (::absl::Status symscape_status_ = (expr); !symscape_status_.ok()) return symscape_status_; \
  } while (false)

#define SYMSCAPE_INTERNAL_CONCAT_(a, b) a##b
#define SYMSCAPE_INTERNAL_CONCAT(a, b) SYMSCAPE_INTERNAL_CONCAT_(a, b)
#define SYMSCAPE_ASSIGN_OR_RETURN(lhs, rexpr) \
  SYMSCAPE_INTERNAL_ASSIGN_OR_RETURN_(SYMSCAPE_INTERNAL_CONCAT(symscape_or_, __LINE__), lhs, rexpr)
#define SYMSCAPE_INTERNAL_ASSIGN_OR_RETURN_(tmp, lhs, rexpr) \
  auto tmp = (rexpr);                                        \
  if (!tmp.ok()) return tmp.status();                        \
  lhs = std::move(tmp).value()

#endif  // SYMSCAPE_STATUS_MACROS_H_
