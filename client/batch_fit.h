// Batch fitting: many scans through one channel with a bounded number of calls in flight (spread
// over the replicas by round_robin), one mesh and one JSON report per scan, a summary table, and
// resumption (a rerun skips the scans whose outputs are complete and current).
//
// Outputs of scan `<stem>` in the output directory: `<stem>.ply` (the fitted mesh, scan frame and
// units), `<stem>.registration.ply` with --registration, and `<stem>.json` (the report). Each is
// written to a temporary name in the same directory, fsync'd and renamed; the report goes last
// and records the input's size and mtime, the fit request's options, the model digest and the
// byte size of every mesh, so a scan counts as done only when its report exists, matches all of
// these, and every mesh it lists is there with its recorded size.
#ifndef SYMSCAPE_CLIENT_BATCH_FIT_H_
#define SYMSCAPE_CLIENT_BATCH_FIT_H_

#include <ostream>
#include <string>
#include <vector>

#include "absl/status/status.h"
#include "absl/status/statusor.h"
#include "client/body_model_client.h"
#include "client/commands.h"
#include "client/progress.h"

namespace symscape::client {

// One scan of a batch: its path as given and its output stem relative to the output directory
// ("scan" for scan.ply; "sub/scan" for a scan found in sub/ by a recursive walk).
struct ScanInput {
  std::string path;
  std::string stem;
};

// Expands `inputs` into scans, in order: a file is taken as is (any extension ScanFormatFromPath
// knows); a directory gives its .ply/.pcd/.obj/.xyz files sorted by name (its subdirectories too
// with `recursive`, never `exclude_dir`, the output directory); "@FILE" and each of `list_files`
// give one path per line (blank lines and lines starting with '#' are skipped; relative paths are
// relative to the working directory). A scan named twice is kept once. Errors: NotFound for a
// missing path, InvalidArgument for an empty result or two scans with one output stem, each
// naming the paths.
absl::StatusOr<std::vector<ScanInput>> CollectScans(const std::vector<std::string>& inputs,
                                                    const std::vector<std::string>& list_files,
                                                    bool recursive,
                                                    const std::string& exclude_dir = "");

// Entries of a --server value ("a:1,b:2" is 2; a single address or name is 1).
int CountServers(const std::string& server);

struct BatchFitCommand {
  // Per-scan options (units, up axis, components, iterations, time limit, partial,
  // registration, keep planes, call timeout). Its scan, out_mesh, report_json and progress are
  // for a single scan only.
  FitCommand fit;
  std::vector<std::string> inputs;      // scan files, directories, @list files
  std::vector<std::string> list_files;  // --list
  bool recursive = false;
  std::string out_dir;  // required for a batch; created if missing
  // Calls in flight. 0: for each server in `server`, its workers plus one (a queued call per
  // replica hides the client's read and write time behind the fits).
  int in_flight = 0;
  std::string server;  // the --server value, for the in-flight default
  bool force = false;  // refit scans whose outputs are complete
  // Summary table; empty: <out_dir>/summary.csv. A .tsv name gives tab-separated values.
  std::string summary;
  // More attempts for a scan whose call failed with RESOURCE_EXHAUSTED (a full queue) or
  // UNAVAILABLE (a replica went away), after 0.5 s, 1 s, 2 s, ... (at most 8 s).
  int retries = 2;
  ProgressReporter::Style progress_style = ProgressReporter::Style::kLines;
  double progress_interval_s = 10;  // kLines

  // InvalidArgument naming the flag and the rule.
  absl::Status Validate() const;
};

enum class ScanOutcome {
  kOk,       // fitted and written by this run
  kSkipped,  // outputs complete and current from an earlier run
  kFailed,   // read, fit or write error: `status`
  kNotRun,   // not attempted: the batch stopped after a write error
};
const char* ScanOutcomeName(ScanOutcome outcome);  // "ok", "skipped", "failed", "not-run"

struct ScanResult {
  ScanInput input;
  ScanOutcome outcome = ScanOutcome::kNotRun;
  absl::Status status;  // why it failed or was not run
  int attempts = 0;     // calls made (0 for a skipped or unread scan)
  // From the fit (this run's, or the earlier report's for a skipped scan) when has_metrics.
  int points = 0;
  std::string termination;
  double scan_to_model_mean_mm = 0, scan_to_model_median_mm = 0, scan_to_model_p95_mm = 0;
  double model_to_scan_mean_mm = 0, outlier_fraction = 0;
  int planes_removed = 0, plane_points_removed = 0;  // floors and walls left out, their points
  double solver_s = 0, round_trip_ms = 0;
  bool has_metrics = false;
  std::string mesh, report;  // output paths (written or found)
};

struct BatchFitReport {
  std::vector<ScanResult> scans;  // in input order
  int ok = 0, skipped = 0, failed = 0, not_run = 0;
  int in_flight = 0;
  double seconds = 0;           // wall time of the fitting phase
  std::string summary;          // its path
  absl::Status stopped;         // the write error that stopped the batch, else OK
  absl::Status summary_status;  // writing the summary table
};

// Fits every scan of `command` and writes the outputs and the summary. A scan that fails is data
// in the report, not an error; a write error (full disk, file size limit, permissions) marks its
// scan failed and stops the batch: no new scan is started (they are kNotRun), since the following
// outputs would go to the same place. Errors before any fit: bad flags, no scans, an output name
// that would overwrite an input, an output directory that cannot be created or written, or no
// GetModelInfo answer. Progress goes to `progress`, the table to `out`.
absl::StatusOr<BatchFitReport> RunBatchFit(BodyModelClient& client, const BatchFitCommand& command,
                                           std::ostream& out, std::ostream& progress);

// True when `command` names more than one scan, a directory, a list, or an output directory.
bool IsBatch(const BatchFitCommand& command);

// The fit subcommand: RunFit for a single scan (fit SCAN [--out] [--report] [--progress]), else
// RunBatchFit. A batch returns OK only when every scan is ok or skipped; otherwise an error with
// the first failure's code saying how many failed and where the summary is.
absl::Status RunFitCommand(BodyModelClient& client, const BatchFitCommand& command,
                           std::ostream& out, std::ostream& progress);

}  // namespace symscape::client

#endif  // SYMSCAPE_CLIENT_BATCH_FIT_H_
