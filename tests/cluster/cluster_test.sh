#!/usr/bin/env bash
# The local cluster, end to end, on the real binaries and deploy/local-cluster.sh:
#   1. prepare and train a tiny symmetric model from the MakeHuman package (in a temp dir);
#   2. start 3 replicas with deploy/local-cluster.sh and check its "replica I pid P addr A" lines;
#   3. load all of them through one round_robin client (`bench --mix synth=1`) and check from
#      each replica's log (one line per request) that every replica served a fair share;
#   4. SIGTERM one replica mid-load: it reports NOT_SERVING, keeps serving for its drain window
#      (--drain-s, default 1 s) while the clients' health checks take it out of rotation, then
#      refuses new calls (UNAVAILABLE) and finishes every call it had started, and exits 0; the
#      load goes on on the others. Nothing is lost: a call racing the shutdown is either served
#      in the drain window or refused with UNAVAILABLE, which the client retries elsewhere;
#   5. SIGKILL another replica mid-load: the load goes on on the survivor, and a new client over
#      the same address list (the dead one included) loses nothing. The calls the killed replica
#      had taken fail with UNAVAILABLE and symscape-client's retryPolicy (UNAVAILABLE, 4 attempts)
#      sends them to the survivor: no unary call is lost either;
#   6. SIGTERM the cluster script: it stops the survivor and leaves no process behind.
# Exit 77 (ctest: skipped) when the MakeHuman package is not installed.
#
# Environment: SYMSCAPE_BIN_DIR (the executables; default $SYMSCAPE_BUILD_DIR/bin, build/bin),
# SYMSCAPE_MAKEHUMAN, SYMSCAPE_CACHE; SYMSCAPE_KEEP_TEST_DIR=1 keeps the work directory.
set -euo pipefail

ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/../.." && pwd)"
# shellcheck source=tests/testutil/real_model.sh
source "$ROOT/tests/testutil/real_model.sh"
CLIENT="$BIN/symscape-client"
CONCURRENCY=4
# Unary calls that may fail when a replica is SIGKILLed or drains under load: none, since the
# client retries UNAVAILABLE on another replica (and a draining replica serves calls that race
# its health change). Raise these only to investigate a regression.
KILL_LOSS_BOUND="${SYMSCAPE_KILL_LOSS_BOUND:-0}"
DRAIN_LOSS_BOUND="${SYMSCAPE_DRAIN_LOSS_BOUND:-0}"
# Sanitizer builds run several times slower (SLOW, from real_model.sh): the load runs, their
# request counts and the time bounds are stretched by that factor, and the tiny model is trained
# without its pose-refit rounds (TRAIN_ARGS; the balancing and failover checked here do not
# depend on them). What is checked is the same.

say() { printf '[cluster_test] %s\n' "$*" >&2; }
fail() {
  say "FAIL: $*"
  exit 1
}

WORK="$(mktemp -d /tmp/symscape-cluster-test.XXXXXX)"
CLUSTER_PID=""
BENCH_PID=""
REPLICA_PIDS=()

cleanup() {
  local rc=$?
  set +e
  trap - EXIT INT TERM
  [ -n "$BENCH_PID" ] && kill -KILL "$BENCH_PID" 2>/dev/null
  if [ -n "$CLUSTER_PID" ] && kill -0 "$CLUSTER_PID" 2>/dev/null; then
    kill -TERM "$CLUSTER_PID" 2>/dev/null
    local deadline=$((SECONDS + 60))
    while kill -0 "$CLUSTER_PID" 2>/dev/null && [ "$SECONDS" -lt "$deadline" ]; do sleep 0.2; done
    kill -KILL "$CLUSTER_PID" 2>/dev/null
  fi
  # Whatever the cluster script could not stop (it was killed itself, say) is stopped here.
  local pid
  for pid in "${REPLICA_PIDS[@]}"; do
    if kill -0 "$pid" 2>/dev/null; then
      say "replica pid $pid still running at cleanup: SIGKILL"
      kill -KILL "$pid" 2>/dev/null
    fi
  done
  wait 2>/dev/null
  end_work_dir "$rc" "$WORK"/cluster.err "$WORK"/logs/replica-*.log "$WORK"/bench-*.txt
  exit "$rc"
}
trap cleanup EXIT
trap 'exit 130' INT
trap 'exit 143' TERM

require_binaries symscape-model symscape-server symscape-client
skip_without_makehuman

# ---- 1. a tiny model -------------------------------------------------------------------------
t0=$SECONDS
tiny_model "$WORK"
say "tiny model prepared and trained in $((SECONDS - t0)) s${TRAIN_ARGS[*]:+ (${TRAIN_ARGS[*]})}"

# ---- 2. three replicas ----------------------------------------------------------------------
SYMSCAPE_MODEL="$WORK/model.ssm" SYMSCAPE_CLUSTER_PORT=0 SYMSCAPE_CLUSTER_LOG_DIR="$WORK/logs" \
  SYMSCAPE_SERVER_ARGS="--workers 1 --grace-s 5" SYMSCAPE_BIN_DIR="$BIN" \
  "$ROOT/deploy/local-cluster.sh" 3 >"$WORK/cluster.out" 2>"$WORK/cluster.err" &
CLUSTER_PID=$!
t0=$SECONDS
until grep -q '^servers ' "$WORK/cluster.out"; do
  kill -0 "$CLUSTER_PID" 2>/dev/null || fail "local-cluster.sh exited before the replicas were SERVING"
  [ $((SECONDS - t0)) -lt $((120 * SLOW)) ] || fail "the replicas were not SERVING after $((120 * SLOW)) s"
  sleep 0.2
done
say "3 replicas SERVING $((SECONDS - t0)) s after local-cluster.sh started"

ADDRS=()
while read -r word index pid_word pid addr_word addr; do
  [ "$word" = replica ] || continue
  [ "$pid_word" = pid ] && [ "$addr_word" = addr ] || fail "malformed replica line: $word $index $pid_word $pid $addr_word $addr"
  [[ "$pid" =~ ^[0-9]+$ ]] || fail "replica $index: pid '$pid' is not a number"
  [[ "$addr" =~ ^127\.0\.0\.1:[0-9]+$ ]] || fail "replica $index: address '$addr' is not 127.0.0.1:PORT"
  [ "$index" -eq $((${#ADDRS[@]} + 1)) ] || fail "replica lines out of order at replica $index"
  kill -0 "$pid" 2>/dev/null || fail "replica $index: pid $pid is not running"
  REPLICA_PIDS+=("$pid")
  ADDRS+=("$addr")
done <"$WORK/cluster.out"
[ "${#ADDRS[@]}" -eq 3 ] || fail "expected 3 replica lines, got ${#ADDRS[@]}"
LIST="$(IFS=,; printf '%s' "${ADDRS[*]}")"
grep -qx "servers $LIST" "$WORK/cluster.out" || fail "the servers line is not the replicas' addresses"
[ "$(printf '%s\n' "${ADDRS[@]}" | sort -u | wc -l)" -eq 3 ] || fail "two replicas share an address"
for i in 0 1 2; do
  "$CLIENT" --server "${ADDRS[$i]}" health --timeout $((5 * SLOW)) >/dev/null ||
    fail "replica $((i + 1)) at ${ADDRS[$i]} is not SERVING"
done

# Successful Synthesize calls replica I (1-based) has logged.
served() { grep -c 'method=Synthesize .*status=OK' "$WORK/logs/replica-$1.log" || true; }

# bench NAME SECONDS: closed-loop Synthesize load over all three addresses, in the background,
# for SECONDS times SLOW.
bench() {
  "$CLIENT" --server "$LIST" bench --duration $(($2 * SLOW)) --concurrency "$CONCURRENCY" --mix synth=1 \
    --timeout $((20 * SLOW)) --json "$WORK/bench-$1.json" >"$WORK/bench-$1.txt" 2>&1 &
  BENCH_PID=$!
}
bench_wait() {
  local rc=0
  wait "$BENCH_PID" || rc=$?
  BENCH_PID=""
  [ "$rc" -eq 0 ] || { cat "$WORK/bench-$1.txt" >&2; fail "bench $1 exited with $rc"; }
}
# json FILE EXPR: evaluates EXPR on the parsed JSON report `r` (node: setup.sh installs it).
json() { node -e 'const r = require(process.argv[1]); console.log(eval(process.argv[2]))' "$1" "$2"; }

# ---- 3. requests spread over every replica --------------------------------------------------
bench spread 3
bench_wait spread
requests="$(json "$WORK/bench-spread.json" 'r.requests')"
errors="$(json "$WORK/bench-spread.json" 'Object.values(r.errors).reduce((a, b) => a + b, 0)')"
s1="$(served 1)" s2="$(served 2)" s3="$(served 3)"
say "spread: $requests requests, $errors errors; replicas served $s1 / $s2 / $s3"
[ "$errors" -eq 0 ] || fail "bench reported errors: $(json "$WORK/bench-spread.json" 'JSON.stringify(r.errors)')"
[ "$requests" -ge 30 ] || fail "only $requests requests in $((3 * SLOW)) s"
total=$((s1 + s2 + s3))
[ "$total" -ge "$requests" ] || fail "the replica logs show $total requests, the client sent $requests"
for s in "$s1" "$s2" "$s3"; do
  # round_robin gives each of 3 replicas a third; pick_first would give two of them nothing.
  [ $((s * 6)) -ge "$total" ] || fail "unbalanced: replicas served $s1 / $s2 / $s3"
done

# ---- 4. SIGTERM one replica under load: it drains, nothing is lost --------------------------
before2="$(served 2)" before3="$(served 3)"
bench drain 6
sleep $((2 * SLOW))
kill -TERM "${REPLICA_PIDS[0]}"
t_term=$SECONDS
bench_wait drain
# --grace-s 5: the replica must be gone within its grace period (plus slack for a busy machine).
while kill -0 "${REPLICA_PIDS[0]}" 2>/dev/null; do
  [ $((SECONDS - t_term)) -lt $((15 * SLOW)) ] || fail "replica 1 still runs $((15 * SLOW)) s after SIGTERM (grace 5 s)"
  sleep 0.1
done
requests="$(json "$WORK/bench-drain.json" 'r.requests')"
errors="$(json "$WORK/bench-drain.json" 'Object.values(r.errors).reduce((a, b) => a + b, 0)')"
raced="$(json "$WORK/bench-drain.json" '(r.errors.UNAVAILABLE || 0) + (r.errors.CANCELLED || 0)')"
say "drain: replica 1 got SIGTERM $((2 * SLOW)) s into a $((6 * SLOW)) s run: $requests requests, $errors failed" \
  "$(json "$WORK/bench-drain.json" 'JSON.stringify(r.errors)')"
[ "$errors" -eq "$raced" ] ||
  fail "failures other than UNAVAILABLE/CANCELLED while replica 1 drained: $(json "$WORK/bench-drain.json" 'JSON.stringify(r.errors)')"
[ "$errors" -le "$DRAIN_LOSS_BOUND" ] ||
  fail "$errors calls failed while replica 1 drained (expected at most $DRAIN_LOSS_BOUND)"
# The drain itself: after SIGTERM, replica 1 finished every call it had started; the only other
# outcome is a call it refused up front because it was already shutting down.
bad="$(sed -n '/received SIGTERM/,$p' "$WORK/logs/replica-1.log" | grep ' method=' |
  grep -v ' status=OK' | grep -cv 'status=UNAVAILABLE .*error="the server is shutting down"' || true)"
[ "$bad" -eq 0 ] || fail "replica 1 failed $bad calls it had started while it drained"
grep -q 'received SIGTERM' "$WORK/logs/replica-1.log" || fail "replica 1 did not log the SIGTERM"
grep -q 'stopped' "$WORK/logs/replica-1.log" || fail "replica 1 did not finish its shutdown"
# reported_exit I PID ADDR STATUS: local-cluster.sh logged that replica I exited with STATUS.
reported_exit() {
  local line="replica $1 (pid $2, $3) exited with status $4" _
  for _ in $(seq 1 $((50 * SLOW))); do
    grep -qF "$line" "$WORK/cluster.err" && return 0
    sleep 0.1
  done
  fail "local-cluster.sh did not report: $line"
}
reported_exit 1 "${REPLICA_PIDS[0]}" "${ADDRS[0]}" 0
[ "$(served 2)" -gt "$before2" ] && [ "$(served 3)" -gt "$before3" ] ||
  fail "the surviving replicas took no load after replica 1 stopped"

# ---- 5. SIGKILL another replica under load: the survivor carries on ------------------------
before3="$(served 3)"
bench kill 6
sleep $((2 * SLOW))
kill -KILL "${REPLICA_PIDS[1]}"
bench_wait kill
requests="$(json "$WORK/bench-kill.json" 'r.requests')"
ok="$(json "$WORK/bench-kill.json" 'r.ops.synth.requests - r.ops.synth.errors')"
errors="$(json "$WORK/bench-kill.json" 'Object.values(r.errors).reduce((a, b) => a + b, 0)')"
unavailable="$(json "$WORK/bench-kill.json" 'r.errors.UNAVAILABLE || 0')"
after3="$(served 3)"
say "kill: replica 2 got SIGKILL $((2 * SLOW)) s into a $((6 * SLOW)) s run: $requests requests, $errors failed" \
  "(UNAVAILABLE $unavailable); replica 3 served $((after3 - before3))"
[ "$errors" -eq "$unavailable" ] ||
  fail "failures other than UNAVAILABLE: $(json "$WORK/bench-kill.json" 'JSON.stringify(r.errors)')"
[ "$errors" -le "$KILL_LOSS_BOUND" ] ||
  fail "$errors calls failed after one SIGKILL (expected at most $KILL_LOSS_BOUND)"
[ $((after3 - before3)) -ge $((ok / 2)) ] || fail "replica 3 did not take over the load"
# A new channel over all three addresses: round_robin with health checking skips the dead ones.
bench after 2
bench_wait after
errors="$(json "$WORK/bench-after.json" 'Object.values(r.errors).reduce((a, b) => a + b, 0)')"
say "after: $(json "$WORK/bench-after.json" 'r.requests') requests over the address list, $errors errors"
[ "$errors" -eq 0 ] ||
  fail "with replicas 1 and 2 down: $(json "$WORK/bench-after.json" 'JSON.stringify(r.errors)')"
"$CLIENT" --server "$LIST" info --timeout $((10 * SLOW)) >/dev/null ||
  fail "info over the address list failed with two of three replicas down"
reported_exit 2 "${REPLICA_PIDS[1]}" "${ADDRS[1]}" 137

# ---- 6. stopping the cluster stops everything ----------------------------------------------
kill -TERM "$CLUSTER_PID"
rc=0
t0=$SECONDS
while kill -0 "$CLUSTER_PID" 2>/dev/null; do
  [ $((SECONDS - t0)) -lt $((30 * SLOW)) ] || fail "local-cluster.sh still runs $((30 * SLOW)) s after SIGTERM"
  sleep 0.1
done
wait "$CLUSTER_PID" || rc=$?
CLUSTER_PID=""
[ "$rc" -eq 143 ] || fail "local-cluster.sh exited with $rc after SIGTERM, expected 143"
for pid in "${REPLICA_PIDS[@]}"; do
  kill -0 "$pid" 2>/dev/null && fail "replica pid $pid outlived local-cluster.sh"
done
grep -q 'received SIGTERM' "$WORK/logs/replica-3.log" || fail "replica 3 was not stopped with SIGTERM"
say "PASS: local-cluster.sh stopped; no replica left running"
