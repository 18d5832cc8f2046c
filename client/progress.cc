#include "client/progress.h"

#include <algorithm>
#include <cmath>

#include "absl/strings/str_cat.h"
#include "absl/strings/str_format.h"

namespace symscape::client {

std::string FormatDuration(double seconds) {
  if (!std::isfinite(seconds) || seconds < 0) return "?";
  // Round up: an ETA of 0.4 s left shows 0:00:01, not a finished-looking 0:00:00.
  const auto s = static_cast<int64_t>(std::ceil(seconds));
  return absl::StrFormat("%d:%02d:%02d", s / 3600, (s / 60) % 60, s % 60);
}

std::string FormatProgress(const ProgressCounts& counts, double elapsed_s, int bar_width) {
  std::string line;
  if (bar_width > 0) {
    const double fraction =
        counts.total > 0 ? std::clamp(static_cast<double>(counts.done()) / counts.total, 0.0, 1.0)
                         : 1.0;
    const int filled = static_cast<int>(std::floor(fraction * bar_width));
    std::string bar(static_cast<size_t>(bar_width), ' ');
    for (int i = 0; i < filled; ++i) bar[static_cast<size_t>(i)] = '=';
    if (filled < bar_width) bar[static_cast<size_t>(filled)] = '>';
    absl::StrAppend(&line, "[", bar, "] ");
  }
  absl::StrAppend(&line, counts.done(), "/", counts.total, "  ok ", counts.ok, "  failed ",
                  counts.failed, "  skipped ", counts.skipped);
  // Skipped scans cost nothing: a rate over them would promise an ETA the fits cannot keep.
  const int fitted = counts.ok + counts.failed;
  const double rate = elapsed_s > 0 ? fitted / elapsed_s : 0;
  const int left = std::max(0, counts.total - counts.done());
  absl::StrAppend(&line, absl::StrFormat("  %.2f scans/s  ETA ", rate));
  if (left == 0) {
    absl::StrAppend(&line, FormatDuration(0));
  } else if (fitted == 0 || rate <= 0) {
    absl::StrAppend(&line, "?");
  } else {
    absl::StrAppend(&line, FormatDuration(left / rate));
  }
  return line;
}

ProgressReporter::ProgressReporter(std::ostream& out, Style style, double line_interval_s)
    : out_(out),
      style_(style),
      line_interval_s_(line_interval_s),
      start_(Clock::now()),
      last_draw_(start_) {}

double ProgressReporter::Elapsed() const {
  return std::chrono::duration<double>(Clock::now() - start_).count();
}

void ProgressReporter::Update(const ProgressCounts& counts) {
  if (style_ == Style::kNone) return;
  const Clock::time_point now = Clock::now();
  const double since = std::chrono::duration<double>(now - last_draw_).count();
  if (style_ == Style::kBar) {
    if (drawn_ && since < 0.1) return;
    const std::string line = FormatProgress(counts, Elapsed(), 30);
    // Pad over a longer previous line: '\r' only moves the cursor.
    out_ << "\r" << line
         << std::string(last_width_ > line.size() ? last_width_ - line.size() : 0, ' ')
         << std::flush;
    last_width_ = line.size();
  } else {
    if (since < line_interval_s_) return;
    out_ << "progress: " << FormatProgress(counts, Elapsed(), 0) << "\n" << std::flush;
  }
  drawn_ = true;
  last_draw_ = now;
}

void ProgressReporter::Finish(const ProgressCounts& counts) {
  if (style_ == Style::kNone) return;
  if (style_ == Style::kBar) {
    const std::string line = FormatProgress(counts, Elapsed(), 30);
    out_ << "\r" << line
         << std::string(last_width_ > line.size() ? last_width_ - line.size() : 0, ' ') << "\n"
         << std::flush;
  } else {
    out_ << "progress: " << FormatProgress(counts, Elapsed(), 0) << "\n" << std::flush;
  }
  drawn_ = true;
  last_draw_ = Clock::now();
}

}  // namespace symscape::client
