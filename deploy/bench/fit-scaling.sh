#!/usr/bin/env bash
# How fitting time grows with the scan's size: deploy/bench/fit-accuracy.sh's sets at several point
# counts, then one table of median M_abs and median CPU time per fit for every set and size.
#
#   deploy/bench/fit-scaling.sh --model FILE --dataset DIR [--out DIR] [--sets "NAME ..."]
#                               [--points "N ..."] [--time-limit S]
#
# Defaults: --sets "shapes posed" (8 rest-pose and 8 posed full scans), --points "5000 30000 100000
# 200000", one thread per fit. The sizes run in the order given, each into OUT/pN/ (fit-accuracy.sh's
# files); OUT defaults to a new folder under /tmp. Every other setting is fit-accuracy.sh's.
set -euo pipefail

ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/../.." && pwd)"
# shellcheck source=deploy/common.sh
source "$ROOT/deploy/common.sh"
MODEL="" DATASET="" OUT="" SETS="shapes posed" SIZES="5000 30000 100000 200000" TIME_LIMIT=300
while [ $# -gt 0 ]; do
  case "$1" in
    --model) MODEL="$2"; shift 2 ;;
    --dataset) DATASET="$2"; shift 2 ;;
    --out) OUT="$2"; shift 2 ;;
    --sets) SETS="$2"; shift 2 ;;
    --points) SIZES="$2"; shift 2 ;;
    --time-limit) TIME_LIMIT="$2"; shift 2 ;;
    *) die "unknown argument '$1' (see the header of $0)" ;;
  esac
done
read -r -a SIZE_LIST <<<"$SIZES"
[ "${#SIZE_LIST[@]}" -gt 0 ] || die "--points: no size given"
for n in "${SIZE_LIST[@]}"; do
  [[ "$n" =~ ^[1-9][0-9]*$ ]] || die "--points: '$n' is not a positive integer"
done
read -r -a SET_LIST <<<"$SETS"
[ "${#SET_LIST[@]}" -gt 0 ] || die "--sets: no set named"
if [ -z "$OUT" ]; then
  OUT="$(mktemp -d /tmp/symscape-fit-scaling.XXXXXX)"
else
  mkdir -p "$OUT" || die "--out: cannot create '$OUT'"
fi

# fit-accuracy.sh checks the model, the dataset, the sets and the time limit on its first run.
for n in "${SIZE_LIST[@]}"; do
  log "fit-scaling: $n points"
  "$ROOT/deploy/bench/fit-accuracy.sh" --model "$MODEL" --dataset "$DATASET" --out "$OUT/p$n" \
    --sets "$SETS" --time-limit "$TIME_LIMIT" --points "$n" >"$OUT/p$n.summary"
done

# fit-bench's last line per set: "scans N  median M_abs X mm  median time W s (cpu C s) ..."
printf '%-12s %9s %14s %16s\n' set points "median M_abs" "median CPU/fit"
for s in "${SET_LIST[@]}"; do
  for n in "${SIZE_LIST[@]}"; do
    line="$(grep '^scans ' "$OUT/p$n/$s.txt" | tail -n 1 || true)"
    [ -n "$line" ] || die "set $s, $n points: no summary line in $OUT/p$n/$s.txt"
    mabs="$(sed -E 's/.*median M_abs +([0-9.]+) mm.*/\1/' <<<"$line")"
    cpu="$(sed -E 's/.*\(cpu ([0-9.]+) s\).*/\1/' <<<"$line")"
    printf '%-12s %9s %11s mm %14s s\n' "$s" "$n" "$mabs" "$cpu"
  done
done
