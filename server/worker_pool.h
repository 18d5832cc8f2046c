// A fixed set of worker threads with a bounded queue: keeps long work off gRPC's threads and
// turns overload into an immediate refusal instead of an unbounded backlog.
#ifndef SYMSCAPE_SERVER_WORKER_POOL_H_
#define SYMSCAPE_SERVER_WORKER_POOL_H_

#include <condition_variable>
#include <deque>
#include <mutex>
#include <thread>
#include <vector>

#include "absl/functional/any_invocable.h"

namespace symscape::server {

class WorkerPool {
 public:
  // `num_workers` >= 1 threads; at most `queue_capacity` >= 0 tasks wait behind the running ones.
  WorkerPool(int num_workers, int queue_capacity);
  ~WorkerPool();  // Shutdown()

  WorkerPool(const WorkerPool&) = delete;
  WorkerPool& operator=(const WorkerPool&) = delete;

  // Queues `task` unless all workers are busy and the queue is full, or the pool is shut down;
  // returns false then (the task is destroyed without running). Never blocks.
  bool TrySchedule(absl::AnyInvocable<void() &&> task);

  // Refuses new tasks, runs the queued ones, joins the threads. Idempotent.
  void Shutdown();

  int num_workers() const { return static_cast<int>(threads_.size()); }
  int queue_capacity() const { return queue_capacity_; }
  // Snapshot counts, for tests and logs.
  int busy() const;
  int queued() const;

 private:
  void Loop();

  const int queue_capacity_;
  mutable std::mutex mu_;
  std::condition_variable cv_;
  std::deque<absl::AnyInvocable<void() &&>> queue_;
  int busy_ = 0;
  bool stopping_ = false;
  std::mutex join_mu_;  // serialises concurrent Shutdown() calls
  std::vector<std::thread> threads_;
};

}  // namespace symscape::server

#endif  // SYMSCAPE_SERVER_WORKER_POOL_H_
