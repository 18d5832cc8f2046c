#!/usr/bin/env bash
# What a fit costs over RPC compared with the same fit in-process.
#
#   deploy/bench/fit-rpc-overhead.sh --model FILE --dataset DIR [--runs N] [--points P]
#                                    [--only I] [--threads T]
#
# The scan: `symscape-model fit-bench` turns held-out test shape I of DIR into a synthetic scan
# (P points, noise, outliers, a random rotation) and writes it as PLY. That file is then fitted
# N times each way, interleaved so that both see the same machine load:
#   in-process: `symscape-model fit --scan FILE` (the library's Fit on the loaded model);
#   RPC:        `symscape-client fit FILE` against a symscape-server on loopback (--workers 1,
#               --fit-threads T), which sends the scan as packed float32 and gets the fit back.
# Both read the same float32 PLY, so the fitter sees the same numbers, and both use its defaults
# with min(40, K) shape components and T solver threads: the iterations and residuals printed
# for both must agree. Reported: the in-process fit time (the fitter's own clock), the RPC round
# trip seen by the client, the server's own per-stage times (decode, queue, fit, encode), the
# server's CPU time per call (all its threads) and the in-process tool's CPU time (which includes
# loading the model); then the medians and the overhead of the round trip over the in-process fit.
# Environment: SYMSCAPE_BIN_DIR (default $SYMSCAPE_BUILD_DIR/bin, build/bin).
set -euo pipefail

ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/../.." && pwd)"
# shellcheck source=deploy/common.sh
source "$ROOT/deploy/common.sh"
BIN="${SYMSCAPE_BIN_DIR:-$SYMSCAPE_BIN}"
MODEL="" DATASET="" RUNS=5 POINTS=30000 ONLY=0 THREADS=1
while [ $# -gt 0 ]; do
  case "$1" in
    --model) MODEL="$2"; shift 2 ;;
    --dataset) DATASET="$2"; shift 2 ;;
    --runs) RUNS="$2"; shift 2 ;;
    --points) POINTS="$2"; shift 2 ;;
    --only) ONLY="$2"; shift 2 ;;
    --threads) THREADS="$2"; shift 2 ;;
    *) die "unknown argument '$1' (see the header of $0)" ;;
  esac
done
[ -f "$MODEL" ] || die "--model: no model file at '$MODEL'"
[ -d "$DATASET" ] || die "--dataset: no dataset folder at '$DATASET'"
for v in RUNS POINTS THREADS; do
  [[ "${!v}" =~ ^[1-9][0-9]*$ ]] || die "--${v,,}: '${!v}' is not a positive integer"
done
[[ "$ONLY" =~ ^[0-9]+$ ]] || die "--only: '$ONLY' is not a test mesh index"
for exe in symscape-model symscape-server symscape-client; do
  [ -x "$BIN/$exe" ] || die "$BIN/$exe is not built"
done
[ -x /usr/bin/time ] || die "/usr/bin/time is needed for the in-process CPU time (apt-get install time)"
command -v node >/dev/null || die "node is needed to read the JSON reports (deploy/setup.sh installs it)"

WORK="$(mktemp -d /tmp/symscape-fit-overhead.XXXXXX)"
SERVER_PID=""
cleanup() {
  if [ -n "$SERVER_PID" ] && kill -0 "$SERVER_PID" 2>/dev/null; then
    kill -TERM "$SERVER_PID" 2>/dev/null || true
    wait "$SERVER_PID" 2>/dev/null || true
  fi
  rm -rf "$WORK"
}
trap cleanup EXIT

# json FILE EXPR: EXPR evaluated on the parsed report `r`.
json() { node -e 'const r = require(process.argv[1]); console.log(eval(process.argv[2]))' "$1" "$2"; }
cpu_ticks() { awk '{ sub(/^.*\) /, ""); print $12 + $13 }' "/proc/$1/stat"; }
TCK="$(getconf CLK_TCK)"

# Long fits on a loaded machine must not be cut short by the default wall-clock budget.
TIME_LIMIT=600

log "writing the scan (test shape $ONLY, $POINTS points)"
# fit-bench fits the scan after writing it; that fit is not measured, so it gets a short budget.
"$BIN/symscape-model" fit-bench --model "$MODEL" --dataset "$DATASET" --set shapes --only "$ONLY" \
  --points "$POINTS" --time-limit 1 --write-scans "$WORK" >"$WORK/bench-0.txt" 2>&1 ||
  { cat "$WORK/bench-0.txt" >&2; die "fit-bench failed"; }
SCAN="$WORK/shape_$ONLY.ply"
[ -f "$SCAN" ] || die "fit-bench wrote no scan at $SCAN"

port=$((20000 + RANDOM % 40000))
"$BIN/symscape-server" --model "$MODEL" --listen "127.0.0.1:$port" --workers 1 \
  --fit-threads "$THREADS" >"$WORK/server.log" 2>&1 &
SERVER_PID=$!
t0=$SECONDS
until "$BIN/symscape-client" --server "127.0.0.1:$port" health --timeout 1 >/dev/null 2>&1; do
  kill -0 "$SERVER_PID" 2>/dev/null || { cat "$WORK/server.log" >&2; die "the server exited"; }
  [ $((SECONDS - t0)) -lt 300 ] || die "the server was not SERVING after 300 s"
  sleep 0.1
done

# cpu_ms: the in-process tool's CPU time (model load included), or the server's CPU for the call.
printf '%-4s %-10s %10s %10s %10s %8s %8s %8s %6s %12s %s\n' run path wall_ms fit_ms cpu_ms \
  decode queue encode iters s2m_med_mm termination
inproc=() rpc=() fit_rpc=() over_cpu=()
for run in $(seq 1 "$RUNS"); do
  /usr/bin/time -f '%U %S' -o "$WORK/time-$run.txt" "$BIN/symscape-model" fit --model "$MODEL" \
    --scan "$SCAN" --threads "$THREADS" --time-limit "$TIME_LIMIT" --report "$WORK/inproc-$run.json" \
    >"$WORK/fit-$run.txt" 2>&1 || { cat "$WORK/fit-$run.txt" >&2; die "symscape-model fit run $run failed"; }
  r="$WORK/inproc-$run.json"
  ms="$(json "$r" '(1000 * r.seconds).toFixed(1)')"
  cpu="$(awk '{ printf "%.0f", 1000 * ($1 + $2) }' "$WORK/time-$run.txt")"
  printf '%-4s %-10s %10s %10s %10s %8s %8s %8s %6s %12s %s\n' "$run" in-process "$ms" "$ms" \
    "$cpu" - - - "$(json "$r" 'r.stages.reduce((a, s) => a + s.iterations, 0)')" \
    "$(json "$r" 'r.scan_to_model_mm.median.toFixed(2)')" "$(json "$r" 'r.termination')"
  inproc+=("$ms")

  c0="$(cpu_ticks "$SERVER_PID")"
  "$BIN/symscape-client" --server "127.0.0.1:$port" fit "$SCAN" --timeout "$TIME_LIMIT" \
    --time-limit "$TIME_LIMIT" --report "$WORK/rpc-$run.json" >"$WORK/client-$run.txt" 2>&1 ||
    { cat "$WORK/client-$run.txt" >&2; die "symscape-client fit run $run failed"; }
  c1="$(cpu_ticks "$SERVER_PID")"
  r="$WORK/rpc-$run.json"
  rt="$(json "$r" 'r.round_trip_ms.toFixed(1)')"
  fit="$(json "$r" 'r.server_timing_ms.compute.toFixed(1)')"
  printf '%-4s %-10s %10s %10s %10s %8s %8s %8s %6s %12s %s\n' "$run" rpc "$rt" "$fit" \
    "$(((c1 - c0) * 1000 / TCK))" "$(json "$r" 'r.server_timing_ms.decode.toFixed(2)')" \
    "$(json "$r" 'r.server_timing_ms.queue.toFixed(2)')" \
    "$(json "$r" 'r.server_timing_ms.encode.toFixed(2)')" \
    "$(json "$r" 'r.summary.stages.reduce((a, s) => a + s.iterations, 0)')" \
    "$(json "$r" 'r.summary.scan_to_model.median_mm.toFixed(2)')" \
    "$(json "$r" 'r.summary.termination')"
  rpc+=("$rt")
  fit_rpc+=("$fit")
  # Everything of the round trip that is not the fit itself.
  over_cpu+=("$(awk -v a="$rt" -v b="$fit" 'BEGIN { printf "%.1f", a - b }')")
done
median() { printf '%s\n' "$@" | sort -g | awk '{ a[NR] = $1 } END { print a[int((NR + 1) / 2)] }'; }
m_in="$(median "${inproc[@]}")" m_rpc="$(median "${rpc[@]}")" m_fit="$(median "${fit_rpc[@]}")"
m_over="$(median "${over_cpu[@]}")"
printf 'median in-process fit %s ms; median RPC round trip %s ms (server fit %s ms, everything else %s ms)\n' \
  "$m_in" "$m_rpc" "$m_fit" "$m_over"
printf 'RPC overhead over in-process: %s%% (round trip vs in-process fit); transport alone: %s%% of the round trip\n' \
  "$(awk -v a="$m_rpc" -v b="$m_in" 'BEGIN { printf "%+.1f", 100 * (a - b) / b }')" \
  "$(awk -v a="$m_over" -v b="$m_rpc" 'BEGIN { printf "%.2f", 100 * a / b }')"
printf 'load average at the end: %s\n' "$(cut -d' ' -f1-3 /proc/loadavg)"
