// symscape-server: loads one trained model and serves symscape.v1.BodyModelService over gRPC.
#include <pthread.h>
#include <signal.h>

#include <chrono>
#include <cstdio>
#include <cstdlib>
#include <string>
#include <thread>

#include <CLI/CLI.hpp>
#include <spdlog/spdlog.h>

#include "absl/strings/str_format.h"
#include "server/auth.h"
#include "server/call_log.h"
#include "server/server.h"
#include "symscape/fit.h"
#include "symscape/model_io.h"
#include "symscape/small_file.h"

namespace {

// The model used without --model: $SYMSCAPE_MODEL if set, else this path (relative to the
// working directory). ./deploy/run.sh passes --model explicitly.
constexpr char kDefaultModelPath[] = "models/default.ssm";

}  // namespace

int main(int argc, char** argv) {
  using symscape::server::Clock;
  const Clock::time_point process_start = Clock::now();

  // Block the shutdown signals before any thread exists, so every thread inherits the mask and
  // only the dedicated sigwait thread below ever sees them.
  sigset_t signals;
  sigemptyset(&signals);
  sigaddset(&signals, SIGTERM);
  sigaddset(&signals, SIGINT);
  pthread_sigmask(SIG_BLOCK, &signals, nullptr);

  symscape::server::ServerOptions options;
  const char* model_env = std::getenv("SYMSCAPE_MODEL");
  std::string model_path = model_env != nullptr && *model_env ? model_env : kDefaultModelPath;
  int max_message_mb = static_cast<int>(options.max_message_bytes >> 20);
  std::string log_level = "info";
  options.workers = std::max(1u, std::thread::hardware_concurrency());

  CLI::App app{
      "symscape-server: fit, synthesize and animate the symmetricSCAPE body model over gRPC"};
  app.add_option("--model", model_path, "Trained model file (.ssm)")->capture_default_str();
  app.add_option("--listen", options.listen_address, "Address to listen on")->capture_default_str();
  app.add_option("--workers", options.workers, "Worker threads for fits and syntheses")
      ->capture_default_str()
      ->check(CLI::Range(1, 1024));
  app.add_option("--queue", options.queue_capacity,
                 "Requests waiting for a worker before "
                 "RESOURCE_EXHAUSTED")
      ->capture_default_str()
      ->check(CLI::Range(0, 100000));
  app.add_option("--max-message-mb", max_message_mb, "Message size limit, MiB, both directions")
      ->capture_default_str()
      ->check(CLI::Range(1, 2047));
  app.add_option("--max-points", options.max_points, "Points per scan")
      ->capture_default_str()
      ->check(CLI::Range(1, 10000000));
  app.add_option("--max-streams", options.max_streams, "Open Animate streams")
      ->capture_default_str()
      ->check(CLI::Range(1, 100000));
  app.add_option("--fit-threads", options.fit_threads, "Solver threads per fit")
      ->capture_default_str()
      ->check(CLI::Range(1, 256));
  app.add_option("--grace-s", options.shutdown_grace_s,
                 "On SIGTERM/SIGINT, seconds in-flight calls get to finish")
      ->capture_default_str()
      ->check(CLI::Range(0.0, 3600.0));
  app.add_option("--drain-s", options.drain_s,
                 "On SIGTERM/SIGINT, seconds between NOT_SERVING and refusing new calls (calls "
                 "racing the health change are served)")
      ->capture_default_str()
      ->check(CLI::Range(0.0, 3600.0));
  CLI::Option* tls_cert =
      app.add_option("--tls-cert", options.tls_cert_file,
                     "PEM certificate chain: serve TLS only (needs --tls-key; default plaintext)");
  CLI::Option* tls_key = app.add_option("--tls-key", options.tls_key_file,
                                        "Unencrypted PEM private key of --tls-cert");
  tls_cert->needs(tls_key);
  tls_key->needs(tls_cert);
  app.add_option("--auth-token-file", options.auth_token_file,
                 "File holding the bearer token BodyModelService calls must carry (health and "
                 "reflection stay open)")
      ->envname("SYMSCAPE_AUTH_TOKEN_FILE");
  app.add_option("--log-level", log_level, "trace, debug, info, warn, error, critical, off")
      ->capture_default_str()
      ->check(CLI::IsMember({"trace", "debug", "info", "warn", "error", "critical", "off"}));
  CLI11_PARSE(app, argc, argv);
  options.max_message_bytes = static_cast<int64_t>(max_message_mb) << 20;
  spdlog::set_level(spdlog::level::from_str(log_level));

  // The TLS and token files are checked before the (possibly long) model load, so that a wrong
  // path fails in milliseconds; Server::Start reads them again for use.
  if (absl::Status valid = options.Validate(); !valid.ok()) {
    std::fprintf(stderr, "symscape-server: %s\n", std::string(valid.message()).c_str());
    return 1;
  }
  if (!options.tls_cert_file.empty()) {
    if (auto pair = symscape::server::LoadTlsKeyPair(options.tls_cert_file, options.tls_key_file);
        !pair.ok()) {
      std::fprintf(stderr, "symscape-server: %s\n", std::string(pair.status().message()).c_str());
      return 1;
    }
  }
  if (!options.auth_token_file.empty()) {
    if (auto token = symscape::ReadTokenFile(options.auth_token_file); !token.ok()) {
      std::fprintf(stderr, "symscape-server: %s\n", std::string(token.status().message()).c_str());
      return 1;
    }
  }

  const Clock::time_point load_start = Clock::now();
  absl::StatusOr<std::shared_ptr<const symscape::BodyModel>> model =
      symscape::LoadModel(model_path);
  if (!model.ok()) {
    std::fprintf(stderr, "symscape-server: cannot load model '%s': %s\n", model_path.c_str(),
                 std::string(model.status().message()).c_str());
    return 1;
  }
  const double load_ms = symscape::server::MillisecondsSince(load_start);
  {
    // The fit's model-constant part (posed references, search trees) now rather than inside the
    // first Fit request. A model the fit cannot use still serves everything else.
    const Clock::time_point warm_start = Clock::now();
    if (absl::Status warm = symscape::WarmFitCache(**model); !warm.ok()) {
      spdlog::warn("fitting will fail with this model: {}", std::string(warm.message()));
    } else {
      spdlog::info("fit cache built in {:.1f} ms", symscape::server::MillisecondsSince(warm_start));
    }
  }
  if (absl::StatusOr<symscape::ModelFileInfo> info = symscape::ReadModelFileInfo(model_path);
      info.ok()) {
    options.model_digest =
        absl::StrFormat("ssm-v%u-%u-%08x", info->version, info->payload_bytes, info->payload_crc32);
  }

  absl::StatusOr<std::unique_ptr<symscape::server::Server>> server =
      symscape::server::Server::Start(*model, options);
  if (!server.ok()) {
    std::fprintf(stderr, "symscape-server: %s\n", std::string(server.status().message()).c_str());
    return 1;
  }
  spdlog::info(
      // deploy/local-cluster.sh and tests read the port from "(port P)": keep that form.
      "serving {} on {} (port {}) over {}, {}: model {} ({} vertices, {} parts, {} shape "
      "components) loaded in {:.1f} ms, SERVING {:.1f} ms after start; {} workers, queue {}",
      symscape::server::kServiceName, options.listen_address, (*server)->port(),
      options.tls_cert_file.empty() ? "plaintext" : "TLS",
      options.auth_token_file.empty() ? "no token" : "bearer token required", model_path,
      (*model)->num_vertices(), (*model)->num_parts(), (*model)->num_shape_components(), load_ms,
      symscape::server::MillisecondsSince(process_start), options.workers, options.queue_capacity);

  // Shutdown runs here, on an ordinary thread: never inside a signal handler.
  std::thread signal_thread([&signals, &server, &options] {
    int signal_number = 0;
    if (sigwait(&signals, &signal_number) != 0) return;
    spdlog::info(
        "received {}: NOT_SERVING; serving new calls for {} s more, then refusing them and "
        "draining in-flight calls for up to {} s",
        signal_number == SIGTERM ? "SIGTERM" : "SIGINT", options.drain_s, options.shutdown_grace_s);
    (*server)->Shutdown(std::chrono::duration<double>(options.shutdown_grace_s),
                        std::chrono::duration<double>(options.drain_s));
  });
  (*server)->Wait();
  signal_thread.join();
  spdlog::info("stopped");
  return 0;
}
