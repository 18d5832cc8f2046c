#!/usr/bin/env bash
# deploy/local-cluster.sh N: N symscape-server replicas on loopback ports, the local stand-in for
# a Deployment behind a headless Service. For each replica it prints
#   replica I pid PID addr 127.0.0.1:PORT
# waits until every replica answers SERVING to `symscape-client health`, prints the address list
# for `symscape-client --server` (round_robin over all of them), and then runs until it is
# interrupted: SIGINT or SIGTERM stops every replica (SIGTERM, so each one drains) and exits.
# A replica that dies on its own is reported; the script keeps the others running and exits when
# none is left.
#
# Environment:
#   SYMSCAPE_MODEL            model file (default: the default model ./deploy/run.sh trains)
#   SYMSCAPE_CLUSTER_HOST     loopback address to listen on (default 127.0.0.1)
#   SYMSCAPE_CLUSTER_PORT     port of replica 1, replica I gets PORT+I-1 (default 50051);
#                             0: every replica picks a free port itself
#   SYMSCAPE_CLUSTER_LOG_DIR  where replica-I.log goes (default: a new directory under /tmp)
#   SYMSCAPE_SERVER_ARGS      extra symscape-server options for every replica, e.g. "--workers 1"
#   SYMSCAPE_CLUSTER_TIMEOUT  seconds each replica gets to become SERVING (default 300)
#   SYMSCAPE_BIN_DIR          where symscape-server and symscape-client are (default build/bin)
set -euo pipefail

# shellcheck source=deploy/run.sh
source "$(dirname "${BASH_SOURCE[0]}")/run.sh"

usage() {
  printf 'usage: %s N   (1 <= N <= 64 server replicas on loopback)\n' "$0" >&2
  exit 2
}

BIN_DIR="${SYMSCAPE_BIN_DIR:-$SYMSCAPE_BIN}"
SERVER="$BIN_DIR/symscape-server"
CLIENT="$BIN_DIR/symscape-client"
HOST="${SYMSCAPE_CLUSTER_HOST:-127.0.0.1}"
BASE_PORT="${SYMSCAPE_CLUSTER_PORT:-50051}"
START_TIMEOUT="${SYMSCAPE_CLUSTER_TIMEOUT:-300}"
read -r -a SERVER_ARGS <<<"${SYMSCAPE_SERVER_ARGS:-}"

PIDS=()   # replica I is PIDS[I-1]; empty once it has been reaped
ADDRS=()
STOPPING=0

# The replicas' drain grace: --grace-s from SYMSCAPE_SERVER_ARGS, else the server's default.
grace_s() {
  local g=10 k
  for ((k = 0; k < ${#SERVER_ARGS[@]}; k++)); do
    case "${SERVER_ARGS[$k]}" in
      --grace-s) g="${SERVER_ARGS[$((k + 1))]:-$g}" ;;
      --grace-s=*) g="${SERVER_ARGS[$k]#--grace-s=}" ;;
    esac
  done
  printf '%s\n' "${g%%.*}"
}

# Stops every replica still running: SIGTERM (each one drains for its grace period), then SIGKILL
# for any that outlives the grace period by 30 s. Reaps them all.
stop_replicas() {
  local i pid live=()
  for i in "${!PIDS[@]}"; do
    pid="${PIDS[$i]}"
    [ -n "$pid" ] || continue
    if kill -0 "$pid" 2>/dev/null; then
      kill -TERM "$pid" 2>/dev/null || true
      live+=("$pid")
    fi
  done
  local grace
  grace="$(grace_s)"
  [[ "$grace" =~ ^[0-9]+$ ]] || grace=10
  local deadline=$((SECONDS + 30 + grace))
  for pid in "${live[@]}"; do
    while kill -0 "$pid" 2>/dev/null && [ "$SECONDS" -lt "$deadline" ]; do sleep 0.1; done
    if kill -0 "$pid" 2>/dev/null; then
      log "replica pid $pid did not stop after SIGTERM: SIGKILL"
      kill -KILL "$pid" 2>/dev/null || true
    fi
  done
  for i in "${!PIDS[@]}"; do
    pid="${PIDS[$i]}"
    [ -n "$pid" ] || continue
    wait "$pid" 2>/dev/null || true
    PIDS[i]=""
  done
}

on_signal() {
  local name="$1" code="$2"
  [ "$STOPPING" -eq 1 ] && return 0
  STOPPING=1
  local pid running=0
  for pid in "${PIDS[@]}"; do
    if [ -n "$pid" ]; then running=$((running + 1)); fi
  done
  log "$name: stopping $running running replicas"
  stop_replicas
  log "all replicas stopped"
  trap - EXIT
  exit "$code"
}

on_exit() {
  local rc=$?
  trap - EXIT
  if [ "$STOPPING" -eq 0 ] && [ "${#PIDS[@]}" -gt 0 ]; then
    STOPPING=1
    stop_replicas
  fi
  exit "$rc"
}

# Prints the last lines of replica I's log to stderr.
show_log_tail() {
  local log_file="$LOG_DIR/replica-$1.log"
  [ -f "$log_file" ] || return 0
  log "last lines of $log_file:"
  tail -n 20 "$log_file" | sed 's/^/    /' >&2
}

# The port replica I's server reports in its "serving ... (port P)" log line, or nothing yet.
reported_port() {
  sed -n 's/.* (port \([0-9][0-9]*\)).*/\1/p' "$LOG_DIR/replica-$1.log" 2>/dev/null | head -n 1
}

# Waits until replica I answers SERVING; fails when it exits first or the timeout passes.
wait_serving() {
  local i="$1" pid="${PIDS[$(($1 - 1))]}" deadline=$((SECONDS + START_TIMEOUT))
  while :; do
    if ! kill -0 "$pid" 2>/dev/null; then
      local rc=0
      wait "$pid" || rc=$?
      PIDS[i - 1]=""
      show_log_tail "$i"
      die "replica $i (pid $pid) exited with status $rc before it was SERVING"
    fi
    if [ -n "${ADDRS[$((i - 1))]}" ] &&
      "$CLIENT" --server "${ADDRS[$((i - 1))]}" health --timeout 2 >/dev/null 2>&1; then
      return 0
    fi
    if [ "$SECONDS" -ge "$deadline" ]; then
      show_log_tail "$i"
      die "replica $i (pid $pid) is not SERVING after $START_TIMEOUT s"
    fi
    if [ -z "${ADDRS[$((i - 1))]}" ]; then  # port 0: learn the port from the server's log
      local port
      port="$(reported_port "$i")"
      if [ -n "$port" ]; then ADDRS[i - 1]="$HOST:$port"; fi
    fi
    sleep 0.2
  done
}

main() {
  [ "$#" -eq 1 ] || usage
  local n="$1"
  if ! [[ "$n" =~ ^[0-9]+$ ]] || [ "$n" -lt 1 ] || [ "$n" -gt 64 ]; then usage; fi
  if ! [[ "$BASE_PORT" =~ ^[0-9]+$ ]] || [ "$BASE_PORT" -gt $((65536 - n)) ]; then
    die "SYMSCAPE_CLUSTER_PORT=$BASE_PORT: need 0, or a port with room for $n replicas"
  fi
  [[ "$START_TIMEOUT" =~ ^[0-9]+$ ]] || die "SYMSCAPE_CLUSTER_TIMEOUT=$START_TIMEOUT: not seconds"
  [ -x "$SERVER" ] || die "$SERVER is not built (./deploy/run.sh or cmake --build builds it)"
  [ -x "$CLIENT" ] || die "$CLIENT is not built"

  local model="${SYMSCAPE_MODEL:-}"
  if [ -z "$model" ]; then
    model="$(default_model_path)"
    [ -f "$model" ] || die "no default model at $model: run ./deploy/run.sh once, or set SYMSCAPE_MODEL"
  fi
  [ -f "$model" ] || die "SYMSCAPE_MODEL=$model: no such file"

  LOG_DIR="${SYMSCAPE_CLUSTER_LOG_DIR:-}"
  if [ -z "$LOG_DIR" ]; then
    LOG_DIR="$(mktemp -d /tmp/symscape-cluster.XXXXXX)"
  else
    mkdir -p "$LOG_DIR"
  fi

  trap 'on_signal SIGINT 130' INT
  trap 'on_signal SIGTERM 143' TERM
  trap on_exit EXIT

  log "starting $n replicas of $SERVER on $model; logs in $LOG_DIR"
  local i port
  for ((i = 1; i <= n; i++)); do
    if [ "$BASE_PORT" -eq 0 ]; then port=0; else port=$((BASE_PORT + i - 1)); fi
    "$SERVER" --model "$model" --listen "$HOST:$port" "${SERVER_ARGS[@]}" \
      >"$LOG_DIR/replica-$i.log" 2>&1 </dev/null &
    PIDS+=("$!")
    if [ "$port" -eq 0 ]; then ADDRS+=(""); else ADDRS+=("$HOST:$port"); fi
  done
  local t0=$SECONDS
  for ((i = 1; i <= n; i++)); do
    wait_serving "$i"
    printf 'replica %d pid %d addr %s\n' "$i" "${PIDS[$((i - 1))]}" "${ADDRS[$((i - 1))]}"
  done
  local list
  list="$(IFS=,; printf '%s' "${ADDRS[*]}")"
  log "all $n replicas SERVING after $((SECONDS - t0)) s; Ctrl-C stops them"
  printf 'servers %s\n' "$list"
  log "e.g. $CLIENT --server $list bench --duration 10 --mix synth=1"

  # Run until interrupted; report replicas that exit on their own, and stop when none is left.
  local live pid rc j
  while :; do
    live=()
    for pid in "${PIDS[@]}"; do
      if [ -n "$pid" ]; then live+=("$pid"); fi
    done
    [ "${#live[@]}" -gt 0 ] || break
    rc=0
    pid=""
    wait -n -p pid "${live[@]}" || rc=$?
    [ -n "$pid" ] || continue
    for j in "${!PIDS[@]}"; do
      if [ "${PIDS[$j]}" = "$pid" ]; then
        PIDS[j]=""
        log "replica $((j + 1)) (pid $pid, ${ADDRS[$j]}) exited with status $rc"
      fi
    done
  done
  log "no replica left"
  trap - EXIT
  exit 1
}

main "$@"
