#include "client/stats.h"

#include <algorithm>
#include <cmath>
#include <numeric>

namespace symscape::client {

LatencyStats Summarize(std::vector<double>* samples) {
  LatencyStats s;
  if (samples->empty()) return s;
  std::sort(samples->begin(), samples->end());
  const double n = static_cast<double>(samples->size());
  auto rank = [&](double p) {
    const size_t i = static_cast<size_t>(std::max(1.0, std::ceil(p / 100.0 * n))) - 1;
    return (*samples)[std::min(i, samples->size() - 1)];
  };
  s.count = static_cast<long>(samples->size());
  s.mean = std::accumulate(samples->begin(), samples->end(), 0.0) / n;
  s.p50 = rank(50);
  s.p90 = rank(90);
  s.p99 = rank(99);
  s.max = samples->back();
  return s;
}

}  // namespace symscape::client
