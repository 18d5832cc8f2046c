#!/usr/bin/env bash
# How fitting time grows with the scan's size: deploy/bench/fit-accuracy.sh's sets at several point
# counts, then one table of median M_abs and median CPU time per fit for every set and size.
#
#   deploy/bench/fit-scaling.sh --model FILE --dataset DIR [--points "N ..."] [--out DIR]
#                               [any other option of fit-accuracy.sh, e.g. --sets "NAME ..."]
#
# Defaults: --points "5000 30000 100000 200000" and --sets "shapes posed" (8 rest-pose and 8 posed
# full scans); every other option goes to fit-accuracy.sh as it is. The sizes run in the order
# given, each into OUT/pN/ (fit-accuracy.sh's files); OUT defaults to a new folder under /tmp.
set -euo pipefail

ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/../.." && pwd)"
# shellcheck source=deploy/common.sh
source "$ROOT/deploy/common.sh"
OUT="" SETS="shapes posed" SIZES="5000 30000 100000 200000" PASS=()
while [ $# -gt 0 ]; do
  case "$1" in
    --points) SIZES="${2:-}"; shift 2 || die "--points needs a value" ;;
    --out) OUT="${2:-}"; shift 2 || die "--out needs a value" ;;
    --sets) SETS="${2:-}"; shift 2 || die "--sets needs a value" ;;
    --*) [ $# -ge 2 ] || die "$1 needs a value"; PASS+=("$1" "$2"); shift 2 ;;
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

# fit-accuracy.sh checks the model, the dataset, the sets and its other options on its first run.
for n in "${SIZE_LIST[@]}"; do
  log "fit-scaling: $n points"
  "$ROOT/deploy/bench/fit-accuracy.sh" "${PASS[@]}" --sets "$SETS" --out "$OUT/p$n" \
    --points "$n" >"$OUT/p$n.summary"
done

# fit-accuracy.sh's OUT/summary.tsv: set, scans, median M_abs, median CPU, slowest CPU, oriented.
printf '%-12s %9s %14s %16s\n' set points "median M_abs" "median CPU/fit"
for s in "${SET_LIST[@]}"; do
  for n in "${SIZE_LIST[@]}"; do
    IFS=$'\t' read -r _ _ mabs cpu _ _ < <(awk -F'\t' -v s="$s" '$1 == s' "$OUT/p$n/summary.tsv") ||
      die "set $s, $n points: not in $OUT/p$n/summary.tsv"
    printf '%-12s %9s %11s mm %14s s\n' "$s" "$n" "$mabs" "$cpu"
  done
done
