#include "server/worker_pool.h"

#include <atomic>
#include <chrono>
#include <thread>

#include <gtest/gtest.h>

#include "test_server.h"

namespace symscape::server {
namespace {

TEST(WorkerPoolTest, RunsEveryScheduledTask) {
  WorkerPool pool(3, 100);
  std::atomic<int> done{0};
  for (int i = 0; i < 50; ++i) ASSERT_TRUE(pool.TrySchedule([&] { done.fetch_add(1); }));
  pool.Shutdown();
  EXPECT_EQ(done.load(), 50);
}

TEST(WorkerPoolTest, RefusesWhenWorkersBusyAndQueueFull) {
  WorkerPool pool(1, 1);
  std::atomic<bool> release{false};
  std::atomic<int> done{0};
  auto blocker = [&] {
    while (!release.load()) std::this_thread::sleep_for(std::chrono::milliseconds(1));
    done.fetch_add(1);
  };
  ASSERT_TRUE(pool.TrySchedule(blocker));
  ASSERT_TRUE(WaitFor([&] { return pool.busy() == 1; }));
  ASSERT_TRUE(pool.TrySchedule(blocker));  // waits in the queue
  EXPECT_EQ(pool.queued(), 1);
  EXPECT_FALSE(pool.TrySchedule([&] { done.fetch_add(100); }));
  release.store(true);
  ASSERT_TRUE(WaitFor([&] { return done.load() == 2; }));
  EXPECT_TRUE(pool.TrySchedule([&] { done.fetch_add(1); }));  // room again
  pool.Shutdown();
  EXPECT_EQ(done.load(), 3);
}

TEST(WorkerPoolTest, ZeroQueueAcceptsOnlyIdleWorkers) {
  WorkerPool pool(2, 0);
  std::atomic<bool> release{false};
  auto blocker = [&] {
    while (!release.load()) std::this_thread::sleep_for(std::chrono::milliseconds(1));
  };
  EXPECT_TRUE(pool.TrySchedule(blocker));
  EXPECT_TRUE(pool.TrySchedule(blocker));
  EXPECT_FALSE(pool.TrySchedule(blocker));
  release.store(true);
}

TEST(WorkerPoolTest, ShutdownRunsQueuedTasksAndRefusesNewOnes) {
  WorkerPool pool(1, 10);
  std::atomic<int> done{0};
  for (int i = 0; i < 5; ++i) {
    ASSERT_TRUE(pool.TrySchedule([&] {
      std::this_thread::sleep_for(std::chrono::milliseconds(2));
      done.fetch_add(1);
    }));
  }
  pool.Shutdown();
  EXPECT_EQ(done.load(), 5);
  EXPECT_FALSE(pool.TrySchedule([&] { done.fetch_add(1); }));
  pool.Shutdown();  // idempotent
}

TEST(WorkerPoolTest, ThrowingTaskDoesNotKillTheWorker) {
  WorkerPool pool(1, 4);
  std::atomic<int> done{0};
  ASSERT_TRUE(pool.TrySchedule([] { throw std::runtime_error("boom"); }));
  ASSERT_TRUE(pool.TrySchedule([&] { done.fetch_add(1); }));
  pool.Shutdown();
  EXPECT_EQ(done.load(), 1);
}

}  // namespace
}  // namespace symscape::server
