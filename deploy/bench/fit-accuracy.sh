#!/usr/bin/env bash
# The fitting benchmark sets, one `symscape-model fit-bench` run each, one at a time, and a summary
# of their median M_abs, median and slowest CPU time per fit and orientation count.
#
#   deploy/bench/fit-accuracy.sh --model FILE --dataset DIR [--out DIR] [--sets "NAME ..."]
#                                [--time-limit S] [--threads T] [--points N] [--floor F] [--wall F]
#
# Sets (default: all, in this order):
#   shapes       8 held-out bodies near the rest pose, full scans     (--set shapes --count 8)
#   single-view  the same bodies seen from one side                   (... --partial)
#   posed        8 held-out posed scans, test meshes 0, 25, ..., 175  (--set poses --count 8)
#   posed2       8 more, test meshes 12, 37, ..., 187                 (... --offset 12)
#   truth        the posed set started from the true pose             (... --start-from-truth)
#   wide         39 more posed scans, test meshes 1, 6, ..., 191      (--count 48 --offset 1)
#   wide-truth   the wide set started from the true pose
#   wide-shapes  40 more bodies near the rest pose, test shapes 1, 6, ..., 196 (--count 40 --offset 1)
#   wide-single-view  the same 40 seen from one side
# Every scan is 30,000 surface points (--points N for another size) with 2 mm noise and 3% outliers,
# randomly rotated, some in millimetres (fit-bench's defaults); --floor F and --wall F add a floor
# under the feet and a wall behind the body, each F times the surface points (fit-bench --floor,
# --wall; default 0). Each set's full output goes to OUT/NAME.txt (written under
# another name and renamed when the run succeeded); OUT defaults to a new folder under /tmp.
# Environment: SYMSCAPE_BIN_DIR (default $SYMSCAPE_BUILD_DIR/bin, build/bin).
set -euo pipefail

ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/../.." && pwd)"
# shellcheck source=deploy/common.sh
source "$ROOT/deploy/common.sh"
BIN="${SYMSCAPE_BIN_DIR:-$SYMSCAPE_BIN}"
ALL_SETS="shapes single-view posed posed2 truth wide wide-truth wide-shapes wide-single-view"
MODEL="" DATASET="" OUT="" SETS="$ALL_SETS" TIME_LIMIT=300 THREADS=1 POINTS=30000 FLOOR=0 WALL=0
while [ $# -gt 0 ]; do
  case "$1" in
    --model) MODEL="$2"; shift 2 ;;
    --dataset) DATASET="$2"; shift 2 ;;
    --out) OUT="$2"; shift 2 ;;
    --sets) SETS="$2"; shift 2 ;;
    --time-limit) TIME_LIMIT="$2"; shift 2 ;;
    --threads) THREADS="$2"; shift 2 ;;
    --points) POINTS="$2"; shift 2 ;;
    --floor) FLOOR="$2"; shift 2 ;;
    --wall) WALL="$2"; shift 2 ;;
    *) die "unknown argument '$1' (see the header of $0)" ;;
  esac
done
[ -f "$MODEL" ] || die "--model: no model file at '$MODEL'"
[ -d "$DATASET" ] || die "--dataset: no dataset folder at '$DATASET'"
[[ "$TIME_LIMIT" =~ ^[1-9][0-9]*$ ]] || die "--time-limit: '$TIME_LIMIT' is not a positive number of seconds"
[[ "$THREADS" =~ ^[1-9][0-9]*$ ]] || die "--threads: '$THREADS' is not a positive integer"
[[ "$POINTS" =~ ^[1-9][0-9]*$ ]] || die "--points: '$POINTS' is not a positive integer"
for f in "--floor:$FLOOR" "--wall:$WALL"; do
  [[ "${f#*:}" =~ ^(0(\.[0-9]+)?|1(\.0+)?|\.[0-9]+)$ ]] ||
    die "${f%%:*}: '${f#*:}' is not a fraction of the points in [0, 1]"
done
[ -x "$BIN/symscape-model" ] || die "$BIN/symscape-model is not built"
read -r -a SET_LIST <<<"$SETS"
[ "${#SET_LIST[@]}" -gt 0 ] || die "--sets: no set named"
for s in "${SET_LIST[@]}"; do
  [[ " $ALL_SETS " == *" $s "* ]] || die "--sets: unknown set '$s' (known: $ALL_SETS)"
done
if [ -z "$OUT" ]; then
  OUT="$(mktemp -d /tmp/symscape-fit-accuracy.XXXXXX)"
else
  mkdir -p "$OUT" || die "--out: cannot create '$OUT'"
fi

set_flags() {
  case "$1" in
    shapes) echo "--set shapes --count 8" ;;
    single-view) echo "--set shapes --count 8 --partial" ;;
    posed) echo "--set poses --count 8" ;;
    posed2) echo "--set poses --count 8 --offset 12" ;;
    truth) echo "--set poses --count 8 --start-from-truth" ;;
    wide) echo "--set poses --count 48 --offset 1" ;;
    wide-truth) echo "--set poses --count 48 --offset 1 --start-from-truth" ;;
    wide-shapes) echo "--set shapes --count 40 --offset 1" ;;
    wide-single-view) echo "--set shapes --count 40 --offset 1 --partial" ;;
  esac
}

log "fit-accuracy: model $MODEL, dataset $DATASET, $POINTS points per scan" \
  "(floor $FLOOR, wall $WALL), output in $OUT"
for s in "${SET_LIST[@]}"; do
  read -r -a flags <<<"$(set_flags "$s")"
  log "set $s: fit-bench ${flags[*]}"
  partial="$OUT/.$s.txt.partial"
  if ! "$BIN/symscape-model" fit-bench --model "$MODEL" --dataset "$DATASET" --threads "$THREADS" \
      --time-limit "$TIME_LIMIT" --points "$POINTS" --floor "$FLOOR" --wall "$WALL" "${flags[@]}" \
      >"$partial" 2>&1; then
    tail -n 5 "$partial" >&2 || true
    rm -f "$partial"
    die "set $s: fit-bench failed (see the lines above)"
  fi
  mv -f "$partial" "$OUT/$s.txt"
done

# fit-bench's last line per set: "scans N  median M_abs X mm  median time W s (cpu C s)  slowest cpu
# S s  oriented A/B ..."
# The same figures go to OUT/summary.tsv, a line per set (set, scans, median M_abs in mm, median
# and slowest CPU per fit in s, oriented), for scripts (fit-scaling.sh).
printf '%-17s %6s %14s %16s %13s %9s\n' set scans "median M_abs" "median CPU/fit" "slowest CPU" \
  oriented
tsv="$OUT/.summary.tsv.partial"
: >"$tsv"
for s in "${SET_LIST[@]}"; do
  line="$(grep '^scans ' "$OUT/$s.txt" | tail -n 1 || true)"
  [ -n "$line" ] || die "set $s: no summary line in $OUT/$s.txt"
  scans="$(sed -E 's/^scans ([0-9]+).*/\1/' <<<"$line")"
  mabs="$(sed -E 's/.*median M_abs +([0-9.]+) mm.*/\1/' <<<"$line")"
  cpu="$(sed -E 's/.*\(cpu ([0-9.]+) s\).*/\1/' <<<"$line")"
  slowest="$(sed -E 's/.*slowest cpu ([0-9.]+) s.*/\1/' <<<"$line")"
  oriented="$(sed -E 's/.*oriented ([0-9]+\/[0-9]+).*/\1/' <<<"$line")"
  printf '%-17s %6s %11s mm %14s s %11s s %9s\n' "$s" "$scans" "$mabs" "$cpu" "$slowest" "$oriented"
  printf '%s\t%s\t%s\t%s\t%s\t%s\n' "$s" "$scans" "$mabs" "$cpu" "$slowest" "$oriented" >>"$tsv"
done
mv -f "$tsv" "$OUT/summary.tsv"
