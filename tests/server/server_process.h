// The real symscape-server binary as a child process, for the soak and fault tests: spawn it on
// a free loopback port, wait until it is SERVING, read its resident memory, signal it and wait
// for its exit with a bound.
#ifndef SYMSCAPE_TESTS_SERVER_SERVER_PROCESS_H_
#define SYMSCAPE_TESTS_SERVER_SERVER_PROCESS_H_

#include <sys/types.h>

#include <chrono>
#include <memory>
#include <optional>
#include <string>
#include <vector>

#include <grpcpp/grpcpp.h>

namespace symscape::server {

// The directory of the binaries: $SYMSCAPE_BIN_DIR, else the test executable's own directory.
std::string BinDir();

// A loopback port that was free a moment ago.
int FreeLoopbackPort();

// True when this test binary (and so the server built with it) runs under ASan or TSan, which
// change memory use and speed.
bool UnderSanitizer();

// What the wall-clock bounds and grace windows of tests that run real fits are multiplied by: 1,
// or 10 under a sanitizer (ASan + UBSan ran the soak test's 1,500-point fits in 22 s against
// about 1.5 s on the same loaded machine). Only the time allowed changes, never what is checked.
double SanitizerSlowdown();

// A channel of its own (no subchannel sharing with other channels of the process), no retries.
std::shared_ptr<grpc::Channel> DirectChannel(const std::string& address);

struct ExitResult {
  bool exited = false;  // false: still running at the timeout (then killed)
  int exit_code = -1;   // when exited normally
  int signal = 0;       // when killed by a signal
  double seconds = 0;   // from the wait's start to the exit
};

class ServerProcess {
 public:
  // Spawns `symscape-server --listen 127.0.0.1:<free port> <args...>` with stdout and stderr in
  // `log_path`, and waits up to `timeout` for health SERVING. nullptr (with a message in *error)
  // if it could not start or exited.
  static std::unique_ptr<ServerProcess> Start(
      const std::vector<std::string>& args, const std::string& log_path, std::string* error,
      std::chrono::seconds timeout = std::chrono::seconds(60));
  ~ServerProcess();  // SIGKILL if still running

  pid_t pid() const { return pid_; }
  const std::string& address() const { return address_; }
  std::shared_ptr<grpc::Channel> channel() const { return channel_; }

  // VmRSS from /proc/<pid>/status, bytes; -1 if unreadable.
  int64_t RssBytes() const;
  void Signal(int signal_number) const;
  // Waits up to `timeout` for the exit; kills it with SIGKILL after that.
  ExitResult WaitForExit(std::chrono::duration<double> timeout);
  // The log so far.
  std::string Log() const;

 private:
  ServerProcess() = default;

  pid_t pid_ = -1;
  bool reaped_ = false;
  std::string address_;
  std::string log_path_;
  std::shared_ptr<grpc::Channel> channel_;
};

// Spawns `argv` (argv[0] is the path) with stdout and stderr in `log_path`; -1 on failure.
pid_t SpawnProcess(const std::vector<std::string>& argv, const std::string& log_path);

// Runs `command` through the shell with stderr folded into stdout.
struct CommandResult {
  int exit_code = -1;  // -1 when killed by a signal
  std::string output;
};
CommandResult RunShellCommand(const std::string& command);

}  // namespace symscape::server

#endif  // SYMSCAPE_TESTS_SERVER_SERVER_PROCESS_H_
