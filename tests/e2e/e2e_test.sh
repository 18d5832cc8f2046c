#!/usr/bin/env bash
# The real binaries end to end (issue 5), on a reduced real model built from the MakeHuman
# package in a temp dir:
#   1. prepare a reduced dataset and train a tiny symmetric model (tests/testutil/real_model.sh);
#   2. `symscape-model fit-bench` turns a held-out test shape into a synthetic scan (noise,
#      outliers, random rotation), writes it as PLY and fits it in-process: the reference;
#   3. start `symscape-server` on the model (port 0: the port is read from its log) and wait for
#      SERVING with `symscape-client health`;
#   4. `symscape-client fit` the scan over RPC: the fit must terminate normally, its residuals
#      must be within bounds and match the in-process fit of the same scan, and the fitted mesh
#      written by the client must have the model's vertex count;
#   4b. a scan of the same body on a floor (fit-bench --floor), fitted by `symscape-model fit`
#      and `symscape-client fit` for one iteration: both leave the same plane and points out and
#      print and report them; with --keep-planes neither removes any;
#   5. `symscape-client animate --frames N --json`: N frames back, a positive frame rate;
#   6. SIGTERM: the server drains, logs its stop and exits 0.
# Exit 77 (ctest: skipped) without the MakeHuman package. SYMSCAPE_KEEP_TEST_DIR=1 keeps the
# work directory.
set -euo pipefail

ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/../.." && pwd)"
# shellcheck source=tests/testutil/real_model.sh
source "$ROOT/tests/testutil/real_model.sh"
CLIENT="$BIN/symscape-client"
POINTS=8000
FRAMES=60
# The scan has 2 mm noise and 3 % outliers. The tiny model (4 shape components from 6 bodies)
# does not reach the held-out body closely: measured median scan-to-model 12-16 mm. A fit that
# went wrong (misoriented, wrong units, not moved from the start) is off by many centimetres.
S2M_MEDIAN_BOUND_MM=30
# The RPC fit runs the same fitter with the same options as the in-process one, on the same
# points rounded to float32 (the PLY file and the wire format): measured 0.18 mm apart.
S2M_MATCH_MM=0.5
# Sanitizer builds run several times slower (SLOW, from real_model.sh): the fits get
# proportionally longer time limits so that they still end converged, and the tiny model is
# trained without its pose-refit rounds (TRAIN_ARGS). Everything checked below is the same.
# The server accepts time limits up to 600 s (options.time_limit_s); the in-process fit, which
# has no such cap, gets the same limit so that both fits stay the same.
FIT_TIME_LIMIT_S=$((120 * SLOW))
[ "$FIT_TIME_LIMIT_S" -le 600 ] || FIT_TIME_LIMIT_S=600

say() { printf '[e2e_test] %s\n' "$*" >&2; }
fail() {
  say "FAIL: $*"
  exit 1
}

WORK="$(mktemp -d /tmp/symscape-e2e-test.XXXXXX)"
SERVER_PID=""
cleanup() {
  local rc=$?
  set +e
  trap - EXIT INT TERM
  if [ -n "$SERVER_PID" ] && kill -0 "$SERVER_PID" 2>/dev/null; then
    kill -KILL "$SERVER_PID" 2>/dev/null
    wait "$SERVER_PID" 2>/dev/null
  fi
  end_work_dir "$rc" "$WORK"/server.log "$WORK"/*.txt
  exit "$rc"
}
trap cleanup EXIT
trap 'exit 130' INT
trap 'exit 143' TERM

require_binaries symscape-model symscape-server symscape-client
skip_without_makehuman
command -v node >/dev/null || fail "node is needed to read the JSON reports (deploy/setup.sh installs it)"
# json FILE EXPR: evaluates EXPR on the parsed JSON report `r`.
json() { node -e 'const r = require(process.argv[1]); console.log(eval(process.argv[2]))' "$1" "$2"; }

# ---- 1. a tiny real model ----------------------------------------------------------------
t0=$SECONDS
tiny_model "$WORK"
say "reduced dataset prepared and model trained in $((SECONDS - t0)) s${TRAIN_ARGS[*]:+ (${TRAIN_ARGS[*]})}"

# ---- 2. a scan of a held-out body, and its in-process fit ----------------------------------
mkdir -p "$WORK/scans"
"$BIN/symscape-model" fit-bench --model "$WORK/model.ssm" --dataset "$WORK/data" --set shapes \
  --only 0 --points "$POINTS" --time-limit "$FIT_TIME_LIMIT_S" --write-scans "$WORK/scans" \
  --report "$WORK/inproc.json" >"$WORK/fit-bench.txt" 2>&1 || fail "fit-bench failed"
SCAN="$WORK/scans/shape_0.ply"
[ -f "$SCAN" ] || fail "fit-bench wrote no scan at $SCAN"
inproc_s2m="$(sed -n 's/.*s2m median *\([0-9.]*\) mm.*/\1/p' "$WORK/fit-bench.txt" | head -n 1)"
[ -n "$inproc_s2m" ] || fail "no scan-to-model median in the fit-bench output"
# One scan: its CPU time is both the median and the slowest, on the summary line and in the report.
[ "$(json "$WORK/inproc.json" 'r.slowest_cpu_seconds === r.scans[0].cpu_seconds &&
    r.median_cpu_seconds === r.scans[0].cpu_seconds && r.scans[0].cpu_seconds > 0')" = true ] ||
  fail "fit-bench's report: slowest_cpu_seconds is not the one scan's cpu_seconds"
grep -Eq '^scans 1 .*\(cpu [0-9.]+ s\)  slowest cpu [0-9.]+ s  oriented' "$WORK/fit-bench.txt" ||
  fail "fit-bench's summary line has no slowest cpu field"
say "in-process fit of $SCAN: $(json "$WORK/inproc.json" 'r.scans[0].termination'), s2m median $inproc_s2m mm"

# ---- 3. the server --------------------------------------------------------------------------
"$BIN/symscape-server" --model "$WORK/model.ssm" --listen 127.0.0.1:0 --workers 1 --grace-s 5 \
  >"$WORK/server.log" 2>&1 &
SERVER_PID=$!
t0=$SECONDS
port=""
until [ -n "$port" ]; do
  kill -0 "$SERVER_PID" 2>/dev/null || fail "the server exited before SERVING"
  [ $((SECONDS - t0)) -lt $((60 * SLOW)) ] || fail "the server logged no port after $((60 * SLOW)) s"
  sleep 0.1
  port="$(sed -n 's/.*(port \([0-9]*\)).*/\1/p' "$WORK/server.log" | head -n 1)"
done
ADDR="127.0.0.1:$port"
"$CLIENT" --server "$ADDR" health --timeout $((10 * SLOW)) >"$WORK/health.txt" 2>&1 ||
  fail "health on $ADDR: not SERVING"
"$CLIENT" --server "$ADDR" info --timeout $((10 * SLOW)) >"$WORK/info.txt" 2>&1 || fail "info failed"
num_vertices="$(sed -n 's/.*(\([0-9]*\) vertices.*/\1/p' "$WORK/server.log" | head -n 1)"
[ -n "$num_vertices" ] || fail "no vertex count in the server's start line"
say "server SERVING on $ADDR ($num_vertices vertices) $((SECONDS - t0)) s after start"

# ---- 4. fit over RPC ------------------------------------------------------------------------
"$CLIENT" --server "$ADDR" fit "$SCAN" --time-limit "$FIT_TIME_LIMIT_S" --timeout $((FIT_TIME_LIMIT_S + 60)) --out "$WORK/fitted.ply" \
  --report "$WORK/rpc.json" >"$WORK/fit.txt" 2>&1 || fail "symscape-client fit failed"
r="$WORK/rpc.json"
termination="$(json "$r" 'r.summary.termination')"
s2m="$(json "$r" 'r.summary.scan_to_model.median_mm')"
m2s="$(json "$r" 'r.summary.model_to_scan.median_mm')"
say "RPC fit: $termination, s2m median $s2m mm, m2s median $m2s mm," \
  "round trip $(json "$r" 'r.round_trip_ms.toFixed(0)') ms (server fit $(json "$r" 'r.server_timing_ms.compute.toFixed(0)') ms)"
case "$termination" in
  TERMINATION_CONVERGED | TERMINATION_ITERATION_LIMIT) ;;
  *) fail "the fit ended with $termination" ;;
esac
awk -v a="$s2m" -v b="$S2M_MEDIAN_BOUND_MM" 'BEGIN { exit !(a > 0 && a < b) }' ||
  fail "scan-to-model median $s2m mm is not within (0, $S2M_MEDIAN_BOUND_MM) mm"
awk -v a="$m2s" -v b="$S2M_MEDIAN_BOUND_MM" 'BEGIN { exit !(a > 0 && a < b) }' ||
  fail "model-to-scan median $m2s mm is not within (0, $S2M_MEDIAN_BOUND_MM) mm"
awk -v a="$s2m" -v b="$inproc_s2m" -v t="$S2M_MATCH_MM" 'BEGIN { d = a - b; exit !(d < t && -d < t) }' ||
  fail "the RPC fit (s2m median $s2m mm) differs from the in-process fit ($inproc_s2m mm)"
scan_points="$(json "$WORK/inproc.json" 'r.scans[0].points')"  # POINTS plus the outliers
[ "$(json "$r" 'r.points')" -eq "$scan_points" ] ||
  fail "the RPC report counts $(json "$r" 'r.points') points, the scan has $scan_points"
[ "$(json "$r" 'r.shape.coefficients.length')" -ge 1 ] || fail "the fit returned no shape coefficients"
[ -f "$WORK/fitted.ply" ] || fail "the client wrote no fitted mesh"
ply_vertices="$(grep -a -m1 '^element vertex ' "$WORK/fitted.ply" | cut -d' ' -f3)"
[ "$ply_vertices" = "$num_vertices" ] ||
  fail "the fitted mesh has ${ply_vertices:-no} vertices, the model $num_vertices"
grep -q 'method=Fit .*status=OK' "$WORK/server.log" || fail "the server logged no successful Fit"

# ---- 4b. a floor under the feet: left out in-process and over RPC, unless --keep-planes -----
mkdir -p "$WORK/floor"
"$BIN/symscape-model" fit-bench --model "$WORK/model.ssm" --dataset "$WORK/data" --set shapes \
  --only 0 --points "$POINTS" --floor 0.2 --max-iterations 1 --write-scans "$WORK/floor" \
  >"$WORK/fit-bench-floor.txt" 2>&1 || fail "fit-bench --floor failed"
FLOOR_SCAN="$WORK/floor/shape_0.ply"
[ -f "$FLOOR_SCAN" ] || fail "fit-bench --floor wrote no scan at $FLOOR_SCAN"
"$BIN/symscape-model" fit --model "$WORK/model.ssm" --scan "$FLOOR_SCAN" --max-iterations 1 \
  --report "$WORK/floor-inproc.json" >"$WORK/fit-floor.txt" 2>&1 || fail "symscape-model fit failed"
planes="$(json "$WORK/floor-inproc.json" 'r.planes_removed')"
plane_points="$(json "$WORK/floor-inproc.json" 'r.plane_points_removed')"
# The floor: 20% of POINTS, and at most a few of the body's points on it (the soles).
[ "$planes" = 1 ] || fail "symscape-model fit removed ${planes} planes from the floor scan, expected 1"
awk -v n="$plane_points" -v p="$POINTS" 'BEGIN { exit !(n >= 0.19 * p && n <= 0.25 * p) }' ||
  fail "symscape-model fit removed $plane_points points as the floor, expected about $((POINTS / 5))"
grep -qx "planes       1 removed ($plane_points points)" "$WORK/fit-floor.txt" ||
  fail "symscape-model fit printed no planes line for the floor it removed"
"$BIN/symscape-model" fit --model "$WORK/model.ssm" --scan "$FLOOR_SCAN" --max-iterations 1 \
  --keep-planes --report "$WORK/floor-inproc-kept.json" >"$WORK/fit-floor-kept.txt" 2>&1 ||
  fail "symscape-model fit --keep-planes failed"
[ "$(json "$WORK/floor-inproc-kept.json" 'r.planes_removed + r.plane_points_removed')" = 0 ] ||
  fail "symscape-model fit --keep-planes removed a plane"
[ "$(json "$WORK/floor-inproc-kept.json" 'r.options.keep_planes')" = true ] ||
  fail "symscape-model fit's report does not record --keep-planes"
grep -qx 'planes       0 removed (0 points)' "$WORK/fit-floor-kept.txt" ||
  fail "symscape-model fit --keep-planes printed no planes line"
"$CLIENT" --server "$ADDR" fit "$FLOOR_SCAN" --max-iterations 1 --timeout $((FIT_TIME_LIMIT_S + 60)) \
  --report "$WORK/floor-rpc.json" >"$WORK/fit-floor-rpc.txt" 2>&1 || fail "symscape-client fit of the floor scan failed"
rpc_planes="$(json "$WORK/floor-rpc.json" 'r.summary.planes_removed')"
rpc_plane_points="$(json "$WORK/floor-rpc.json" 'r.summary.plane_points_removed')"
[ "$rpc_planes $rpc_plane_points" = "$planes $plane_points" ] ||
  fail "over RPC the fit removed $rpc_planes planes ($rpc_plane_points points), in-process $planes ($plane_points)"
grep -q "planes 1 removed ($plane_points points)" "$WORK/fit-floor-rpc.txt" ||
  fail "symscape-client fit printed no planes line for the floor it removed"
"$CLIENT" --server "$ADDR" fit "$FLOOR_SCAN" --max-iterations 1 --keep-planes \
  --timeout $((FIT_TIME_LIMIT_S + 60)) --report "$WORK/floor-rpc-kept.json" >"$WORK/fit-floor-rpc-kept.txt" 2>&1 ||
  fail "symscape-client fit --keep-planes failed"
[ "$(json "$WORK/floor-rpc-kept.json" 'r.summary.planes_removed + r.summary.plane_points_removed')" = 0 ] ||
  fail "symscape-client fit --keep-planes removed a plane"
say "floor scan: $planes plane, $plane_points points left out in-process and over RPC; none with --keep-planes"

# ---- 5. animate -----------------------------------------------------------------------------
"$CLIENT" --server "$ADDR" animate --frames "$FRAMES" --json "$WORK/animate.json" --timeout $((60 * SLOW)) \
  >"$WORK/animate.txt" 2>&1 || fail "symscape-client animate failed"
a="$WORK/animate.json"
frames="$(json "$a" 'r.frames')"
fps="$(json "$a" 'r.fps')"
say "animate: $frames frames at $fps frames/s, p99 $(json "$a" 'r.p99_ms') ms"
[ "$frames" -eq "$FRAMES" ] || fail "animate got $frames frames back, sent $FRAMES"
awk -v f="$fps" 'BEGIN { exit !(f > 0) }' || fail "animate reports $fps frames/s"
[ "$(json "$a" 'r.num_vertices')" -eq "$num_vertices" ] || fail "animate frames have the wrong vertex count"
for key in seconds p50_ms p99_ms server_mean_us rig_ms; do
  [ "$(json "$a" "typeof r.$key")" = number ] || fail "the animate report has no numeric '$key'"
done

# ---- 6. SIGTERM: drain and exit 0 -----------------------------------------------------------
kill -TERM "$SERVER_PID"
t0=$SECONDS
while kill -0 "$SERVER_PID" 2>/dev/null; do
  [ $((SECONDS - t0)) -lt 30 ] || fail "the server still runs 30 s after SIGTERM (grace 5 s)"
  sleep 0.1
done
rc=0
wait "$SERVER_PID" || rc=$?
SERVER_PID=""
[ "$rc" -eq 0 ] || fail "the server exited with $rc after SIGTERM, expected 0"
grep -q 'received SIGTERM' "$WORK/server.log" || fail "the server did not log the SIGTERM"
grep -q 'stopped' "$WORK/server.log" || fail "the server did not log its stop"
say "PASS"
