// Progress of a batch of scans: done/total, ok/failed/skipped, rate and ETA, drawn as a bar that
// redraws itself on a terminal or as plain lines at an interval (logs, pipes, CI).
#ifndef SYMSCAPE_CLIENT_PROGRESS_H_
#define SYMSCAPE_CLIENT_PROGRESS_H_

#include <chrono>
#include <ostream>
#include <string>

namespace symscape::client {

struct ProgressCounts {
  int total = 0;
  int ok = 0;
  int failed = 0;
  int skipped = 0;  // already complete from an earlier run: counted done, excluded from the rate

  int done() const { return ok + failed + skipped; }
};

// One progress line: "[=====>    ] 12/40  ok 10  failed 1  skipped 1  0.85 scans/s  ETA 0:00:33".
// The rate is fitted scans (ok + failed) per second of `elapsed_s`; ETA is the scans left at that
// rate ("ETA ?" before the first one finishes). `bar_width` 0 leaves the bar out.
std::string FormatProgress(const ProgressCounts& counts, double elapsed_s, int bar_width);

// "0:00:33", "12:05:00"; "?" for a negative or non-finite time.
std::string FormatDuration(double seconds);

class ProgressReporter {
 public:
  enum class Style {
    kBar,    // redrawn in place with '\r' (a terminal)
    kLines,  // one line every `line_interval_s` and a last one at Finish()
    kNone,
  };
  // `out` must outlive the reporter. The clock starts now.
  ProgressReporter(std::ostream& out, Style style, double line_interval_s);

  // Draws when due (a bar at most every 100 ms, a line every `line_interval_s`); cheap otherwise.
  void Update(const ProgressCounts& counts);
  // The last state, always drawn (the bar ends with a newline).
  void Finish(const ProgressCounts& counts);

 private:
  using Clock = std::chrono::steady_clock;
  double Elapsed() const;

  std::ostream& out_;
  Style style_;
  double line_interval_s_;
  Clock::time_point start_;
  Clock::time_point last_draw_;
  bool drawn_ = false;
  size_t last_width_ = 0;
};

}  // namespace symscape::client

#endif  // SYMSCAPE_CLIENT_PROGRESS_H_
