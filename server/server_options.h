// Configuration of the symscape gRPC server.
#ifndef SYMSCAPE_SERVER_SERVER_OPTIONS_H_
#define SYMSCAPE_SERVER_SERVER_OPTIONS_H_

#include <cstdint>
#include <string>

#include "absl/status/status.h"

namespace symscape::server {

struct ServerOptions {
  // Listening address, e.g. "0.0.0.0:50051" or "127.0.0.1:0" (port 0: pick a free port).
  std::string listen_address = "0.0.0.0:50051";

  // Fits, syntheses, rig builds and benchmarks run on this many worker threads, >= 1.
  int workers = 2;
  // Requests waiting for a worker beyond the running ones, >= 0; more get RESOURCE_EXHAUSTED.
  int queue_capacity = 8;
  // Per-message limit for both directions, bytes, 1 MiB .. 2 GiB - 1.
  int64_t max_message_bytes = 64LL << 20;
  // Points per scan, 1 .. 10,000,000.
  int max_points = 200000;
  // Open Animate streams, >= 1.
  int max_streams = 64;
  // Threads each fit may use inside the solver, >= 1.
  int fit_threads = 1;
  // SIGTERM/SIGINT: in-flight calls get this long to finish before they are cancelled. Seconds, >=
  // 0.
  double shutdown_grace_s = 10.0;
  // SIGTERM/SIGINT: seconds between reporting NOT_SERVING and refusing new calls, >= 0. Clients
  // with health-checked round_robin (and balancers polling health) stop picking this replica
  // within a health round trip, so 1 s covers the loopback and in-cluster case; calls that race the
  // health change in that window are still served. Kubernetes endpoint removal can lag by more:
  // raise it there (and terminationGracePeriodSeconds > drain_s + shutdown_grace_s).
  double drain_s = 1.0;

  // TLS: PEM certificate chain and unencrypted PEM private key, both or neither (plaintext).
  std::string tls_cert_file;
  std::string tls_key_file;
  // When set, BodyModelService calls need "authorization: Bearer <token>" with the token in
  // this file (health and reflection stay open). A file, never a flag value, so the token does
  // not show in `ps`.
  std::string auth_token_file;

  // Reported by GetModelInfo; empty for a model not loaded from a file.
  std::string model_digest;

  // InvalidArgument naming the first field out of range.
  absl::Status Validate() const;
};

}  // namespace symscape::server

#endif  // SYMSCAPE_SERVER_SERVER_OPTIONS_H_
