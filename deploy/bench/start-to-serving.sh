#!/usr/bin/env bash
# Start -> SERVING of the real symscape-server, measured from outside: the server is started on a
# free loopback port and polled with `symscape-client health` until it answers SERVING. Each run
# reports the wall time from exec to the first SERVING answer, the server's CPU time (user+sys,
# all threads) at that moment, the load and the time the server logged for its model load.
#
#   deploy/bench/start-to-serving.sh [--runs N] [--cold] [--model FILE] [-- server args...]
#
# --cold evicts the model file from the page cache before each run (posix_fadvise DONTNEED on
# that file only; other files stay cached), so the read comes from disk. Without it, the first
# run warms the cache and is reported like the others.
# Environment: SYMSCAPE_BIN_DIR (default $SYMSCAPE_BUILD_DIR/bin, build/bin), SYMSCAPE_MODEL.
set -euo pipefail

ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/../.." && pwd)"
# shellcheck source=deploy/common.sh
source "$ROOT/deploy/common.sh"
BIN="${SYMSCAPE_BIN_DIR:-$SYMSCAPE_BIN}"
MODEL="${SYMSCAPE_MODEL:-}"
RUNS=5
COLD=0
SERVER_ARGS=()
while [ $# -gt 0 ]; do
  case "$1" in
    --runs) RUNS="$2"; shift 2 ;;
    --cold) COLD=1; shift ;;
    --model) MODEL="$2"; shift 2 ;;
    --) shift; SERVER_ARGS=("$@"); break ;;
    *) die "unknown argument '$1' (see the header of $0)" ;;
  esac
done
[[ "$RUNS" =~ ^[1-9][0-9]*$ ]] || die "--runs: '$RUNS' is not a positive integer"
[ -n "$MODEL" ] || MODEL="$("$ROOT/deploy/model-path.sh")"
[ -f "$MODEL" ] || die "no model file at $MODEL"
for exe in symscape-server symscape-client; do
  [ -x "$BIN/$exe" ] || die "$BIN/$exe is not built"
done

WORK="$(mktemp -d /tmp/symscape-start.XXXXXX)"
SERVER_PID=""
cleanup() {
  if [ -n "$SERVER_PID" ] && kill -0 "$SERVER_PID" 2>/dev/null; then
    kill -KILL "$SERVER_PID" 2>/dev/null || true
    wait "$SERVER_PID" 2>/dev/null || true
  fi
  rm -rf "$WORK"
}
trap cleanup EXIT

# A loopback port nobody listens on (the server refuses a port in use, so a race shows as a
# failed run, never as a wrong number).
free_port() {
  local port
  for _ in $(seq 1 50); do
    port=$((20000 + RANDOM % 40000))
    if ! ss -Htln "sport = :$port" 2>/dev/null | grep -q .; then
      echo "$port"
      return 0
    fi
  done
  die "no free loopback port found"
}

# CPU seconds (user + system, all threads) of PID, from /proc/PID/stat.
cpu_s() {
  local tck
  tck="$(getconf CLK_TCK)"
  awk -v t="$tck" '{ sub(/^.*\) /, ""); printf "%.3f", ($12 + $13) / t }' "/proc/$1/stat"
}

now_ms() { date +%s%3N; }

evict() {
  python3 -c 'import os, sys
fd = os.open(sys.argv[1], os.O_RDONLY)
os.posix_fadvise(fd, 0, 0, os.POSIX_FADV_DONTNEED)
os.close(fd)' "$1"
}

log "model $MODEL ($(du -h "$MODEL" | cut -f1)), $RUNS run(s), $([ "$COLD" = 1 ] && echo cold || echo warm) cache, $(nproc) cores"
printf '%-4s %-6s %12s %10s %14s %s\n' run cache wall_ms cpu_s logged_load_ms loadavg
walls=()
for run in $(seq 1 "$RUNS"); do
  [ "$COLD" = 1 ] && evict "$MODEL"
  port="$(free_port)"
  t0="$(now_ms)"
  "$BIN/symscape-server" --model "$MODEL" --listen "127.0.0.1:$port" "${SERVER_ARGS[@]}" \
    >"$WORK/server.log" 2>&1 &
  SERVER_PID=$!
  until "$BIN/symscape-client" --server "127.0.0.1:$port" health --timeout 1 >/dev/null 2>&1; do
    kill -0 "$SERVER_PID" 2>/dev/null || { cat "$WORK/server.log" >&2; die "the server exited before SERVING"; }
    [ $(($(now_ms) - t0)) -lt 120000 ] || die "not SERVING after 120 s"
    sleep 0.02
  done
  t1="$(now_ms)"
  cpu="$(cpu_s "$SERVER_PID")"
  load="$(cut -d' ' -f1-3 /proc/loadavg)"
  kill -TERM "$SERVER_PID"
  wait "$SERVER_PID" || die "the server exited with $? after SIGTERM"
  SERVER_PID=""
  logged="$(sed -n 's/.* loaded in \([0-9.]*\) ms.*/\1/p' "$WORK/server.log")"
  printf '%-4s %-6s %12s %10s %14s %s\n' "$run" "$([ "$COLD" = 1 ] && echo cold || echo warm)" \
    "$((t1 - t0))" "$cpu" "${logged:-?}" "$load"
  walls+=("$((t1 - t0))")
done
median="$(printf '%s\n' "${walls[@]}" | sort -n | awk '{ a[NR] = $1 } END { print a[int((NR + 1) / 2)] }')"
printf 'median wall to SERVING: %s ms over %s run(s)\n' "$median" "$RUNS"
