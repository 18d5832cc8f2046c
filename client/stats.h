// Latency summaries for the client's reports.
#ifndef SYMSCAPE_CLIENT_STATS_H_
#define SYMSCAPE_CLIENT_STATS_H_

#include <vector>

namespace symscape::client {

struct LatencyStats {
  long count = 0;
  double mean = 0, p50 = 0, p90 = 0, p99 = 0, max = 0;  // in the samples' unit
};

// Nearest-rank percentiles; sorts `samples`. All zero for no samples.
LatencyStats Summarize(std::vector<double>* samples);

}  // namespace symscape::client

#endif  // SYMSCAPE_CLIENT_STATS_H_
