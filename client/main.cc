// symscape-client: health | info | fit | animate | bench against one or several symscape servers.
#include <unistd.h>

#include <cstdio>
#include <iostream>
#include <optional>
#include <string>
#include <vector>

#include <CLI/CLI.hpp>

#include "client/batch_fit.h"
#include "client/body_model_client.h"
#include "client/channel.h"
#include "client/commands.h"
#include "symscape/cli_parse.h"

int main(int argc, char** argv) {
  using symscape::client::AnimateCommand;
  using symscape::client::BenchCommand;
  using symscape::client::FitCommand;

  CLI::App app{"symscape-client: talk to a symscape-server"};
  app.require_subcommand(1);
  symscape::client::ChannelConfig channel_config;
  double timeout_s = 10;
  app.add_option("--server", channel_config.server,
                 "host:port, a gRPC target, or a comma-separated list (round_robin)")
      ->capture_default_str();
  app.add_option("--max-message-mb", channel_config.max_message_mb, "Message size limit, MiB")
      ->capture_default_str()
      ->check(CLI::Range(1, 2047));
  app.add_option("--max-attempts", channel_config.max_attempts,
                 "Attempts per idempotent call on UNAVAILABLE or CANCELLED (1 = no retries)")
      ->capture_default_str()
      ->check(CLI::Range(1, 5));
  app.add_flag("--tls", channel_config.tls, "Use TLS, verifying the server with the system roots");
  app.add_option("--tls-ca", channel_config.tls_ca_file,
                 "Use TLS, verifying the server with the PEM root certificates in FILE");
  app.add_option("--tls-server-name", channel_config.tls_server_name,
                 "Name to verify the server certificate against instead of the target host");
  app.add_option("--auth-token-file", channel_config.auth_token_file,
                 "Send 'authorization: Bearer <token>' with the token in FILE on every call")
      ->envname("SYMSCAPE_AUTH_TOKEN_FILE");

  CLI::App* health = app.add_subcommand("health", "Health of the server (exit 0 when SERVING)");
  health->add_option("--timeout", timeout_s, "Seconds")->capture_default_str();

  CLI::App* info = app.add_subcommand("info", "Model topology, components, provenance, limits");
  info->add_option("--timeout", timeout_s, "Seconds")->capture_default_str();

  symscape::client::BatchFitCommand fit_batch;
  FitCommand& fit = fit_batch.fit;
  CLI::App* fit_cmd = app.add_subcommand(
      "fit", "Fit the model to a scan (PLY/PCD/OBJ/XYZ), or to a batch of scans with --out-dir");
  fit_cmd->add_option("scans", fit_batch.inputs, "Scan files, directories, @list files");
  fit_cmd->add_option("--list", fit_batch.list_files, "File with one scan path per line")
      ->expected(1)
      ->allow_extra_args(false)
      ->multi_option_policy(CLI::MultiOptionPolicy::TakeAll);
  fit_cmd->add_flag("--recursive", fit_batch.recursive, "Walk directories recursively");
  fit_cmd->add_option("--out-dir", fit_batch.out_dir,
                      "Batch outputs: <stem>.ply, <stem>.json, summary.csv");
  fit_cmd
      ->add_option("--in-flight", fit_batch.in_flight,
                   "Batch calls in flight (0: per server, its workers + 1)")
      ->capture_default_str()
      ->check(CLI::Range(0, 1024));
  fit_cmd->add_flag("--force", fit_batch.force, "Refit scans whose outputs are complete");
  fit_cmd->add_option("--summary", fit_batch.summary, "Batch summary .csv or .tsv");
  fit_cmd
      ->add_option("--retries", fit_batch.retries,
                   "More attempts per scan on RESOURCE_EXHAUSTED/UNAVAILABLE")
      ->capture_default_str()
      ->check(CLI::Range(0, 10));
  fit_cmd
      ->add_option("--progress-interval", fit_batch.progress_interval_s,
                   "Batch progress line period when stderr is not a terminal, seconds")
      ->capture_default_str()
      ->check(CLI::Range(0.001, 86400.0));
  fit_cmd->add_option("--out", fit.out_mesh, "Fitted mesh (.ply or .obj), scan frame and units");
  fit_cmd->add_option("--report", fit.report_json, "JSON report");
  fit_cmd->add_flag("--progress", fit.progress, "Stream live progress (FitStream)");
  fit_cmd->add_option("--units", fit.units, "auto|m|mm|cm")->capture_default_str();
  fit_cmd->add_option("--up-axis", fit.up_axis, "auto|x|y|z|-x|-y|-z")->capture_default_str();
  fit_cmd->add_option("--shape-components", fit.shape_components, "Default: server's");
  fit_cmd->add_option("--max-iterations", fit.max_iterations, "Default: server's");
  fit_cmd->add_option("--time-limit", fit.time_limit_s, "Solver budget, seconds");
  fit_cmd->add_flag("--partial", fit.partial, "Single-view scan");
  fit_cmd->add_flag("--registration", fit.registration, "Also compute the free-form registration");
  fit_cmd->add_flag("--keep-planes", fit.keep_planes,
                    "Fit floors and walls as body surface: no plane removal");
  fit_cmd->add_option("--timeout", fit.timeout_s, "Call deadline, seconds")->capture_default_str();

  AnimateCommand animate;
  CLI::App* animate_cmd = app.add_subcommand("animate", "Stream a pose sequence through Animate");
  animate_cmd->add_option("--poses", animate.poses_file,
                          "Text file, one pose per line (default: built-in walk cycle)");
  animate_cmd->add_option("--fps", animate.fps, "Send rate (0 = as fast as possible)")
      ->capture_default_str()
      ->check(CLI::Range(0.0, 1e6));
  animate_cmd->add_option("--frames", animate.frames, "Frames to send")
      ->capture_default_str()
      ->check(CLI::Range(int64_t{1}, int64_t{100000000}));
  animate_cmd->add_option("--encoding", animate.encoding, "f32|i16")
      ->capture_default_str()
      ->check(CLI::IsMember({"f32", "i16"}));
  animate_cmd->add_option("--out", animate.out_dir, "Write every frame as DIR/frame_NNNNNN.ply");
  animate_cmd->add_option("--json", animate.json, "JSON report");
  animate_cmd->add_option("--window", animate.window, "Frames in flight at most")
      ->capture_default_str()
      ->check(CLI::Range(1, 1024));
  animate_cmd->add_option("--timeout", animate.timeout_s, "Whole stream, seconds (0 = none)");

  BenchCommand bench;
  CLI::App* bench_cmd = app.add_subcommand("bench", "Closed-loop load over fit/animate/synth");
  bench_cmd->add_option("--concurrency", bench.config.concurrency, "Requests in flight")
      ->capture_default_str()
      ->check(CLI::Range(1, 4096));
  bench_cmd->add_option("--duration", bench.config.duration_s, "Seconds")
      ->capture_default_str()
      ->check(CLI::Range(0.001, 86400.0));
  bench_cmd->add_option("--mix", bench.mix, "Weights, e.g. fit=1,animate=2,synth=1")
      ->capture_default_str();
  bench_cmd->add_option("--animate-frames", bench.config.animate_frames, "Frames per stream")
      ->capture_default_str()
      ->check(CLI::Range(1, 1000000));
  bench_cmd->add_option("--fit-points", bench.config.fit_points, "Points of the benchmark scan")
      ->capture_default_str()
      ->check(CLI::Range(10, 10000000));
  bench_cmd->add_option("--timeout", bench.config.timeout_s, "Per request, seconds")
      ->capture_default_str();
  bench_cmd->add_option("--json", bench.json, "JSON report");

  if (std::optional<int> code = symscape::ParseCommandLine("symscape-client", app, argc, argv))
    return *code;

  // The health command must see NOT_SERVING, not have the balancer hide the backend.
  if (health->parsed()) channel_config.lb_health_check = false;
  absl::StatusOr<std::shared_ptr<grpc::Channel>> channel =
      symscape::client::MakeChannel(channel_config);
  if (!channel.ok()) {
    std::fprintf(stderr, "symscape-client: %s\n", std::string(channel.status().message()).c_str());
    return 2;
  }
  symscape::client::BodyModelClient client(*channel);

  absl::Status status;
  if (health->parsed()) {
    status = symscape::client::RunHealth(client, timeout_s, std::cout);
  } else if (info->parsed()) {
    status = symscape::client::RunInfo(client, timeout_s, std::cout);
  } else if (fit_cmd->parsed()) {
    fit_batch.server = channel_config.server;
    fit_batch.progress_style = isatty(STDERR_FILENO)
                                   ? symscape::client::ProgressReporter::Style::kBar
                                   : symscape::client::ProgressReporter::Style::kLines;
    status = symscape::client::RunFitCommand(client, fit_batch, std::cout, std::cerr);
  } else if (animate_cmd->parsed()) {
    status = symscape::client::RunAnimateCommand(client, animate, std::cout);
  } else if (bench_cmd->parsed()) {
    status = symscape::client::RunBenchCommand(client, bench, std::cout);
  }
  if (!status.ok()) {
    std::fprintf(stderr, "symscape-client: %s: %s\n",
                 std::string(absl::StatusCodeToString(status.code())).c_str(),
                 std::string(status.message()).c_str());
    return 1;
  }
  return 0;
}
