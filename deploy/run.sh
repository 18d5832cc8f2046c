#!/usr/bin/env bash
# One command from a fresh Debian 12 machine (as root) to a running symscape:
#   setup -> build -> prepare the dataset (cached) -> [train the default model] -> server.
# Every step that produces data caches it under $SYMSCAPE_CACHE, keyed by what it depends on,
# and is skipped when its output already exists.
set -euo pipefail

# shellcheck source=deploy/setup.sh
source "$(dirname "${BASH_SOURCE[0]}")/setup.sh"

# Extra `symscape-model prepare` options (beyond --makehuman/--out); they are part of the
# dataset key, so changing them prepares a new dataset next to the old one.
PREPARE_ARGS=()
# The sources whose content decides what prepare writes.
PREPARE_SOURCES=(model/src/prepare.cc model/src/makehuman.cc)

sha256_text() { sha256sum | cut -c1-16; }

# Key of the dataset: the asset package version, the prepare options and the content (git blob
# hashes) of the prepare sources, hashed and truncated to 16 hex digits.
dataset_key() {
  (
    cd "$SYMSCAPE_ROOT"
    printf 'package %s@%s\n' "$SYMSCAPE_MAKEHUMAN_PACKAGE" "$SYMSCAPE_MAKEHUMAN_VERSION"
    printf 'args %s\n' "${PREPARE_ARGS[*]:-}"
    git hash-object "${PREPARE_SOURCES[@]}"
  ) | sha256_text
}

# Sets SYMSCAPE_DATASET and prepares it unless a complete one (with manifest.json) is there.
prepare_dataset() {
  SYMSCAPE_DATASET="$SYMSCAPE_CACHE/data/$(dataset_key)"
  export SYMSCAPE_DATASET
  if [ -f "$SYMSCAPE_DATASET/manifest.json" ]; then
    log "dataset $SYMSCAPE_DATASET is ready (cached)"
    return 0
  fi
  log "preparing dataset $SYMSCAPE_DATASET"
  mkdir -p "$SYMSCAPE_CACHE/data"
  "$SYMSCAPE_ROOT/build/bin/symscape-model" prepare --makehuman "$SYMSCAPE_MAKEHUMAN" \
    --out "$SYMSCAPE_DATASET" "${PREPARE_ARGS[@]}" >&2
}

# A short summary of the dataset's manifest.json (node is there: setup.sh needs npm).
print_dataset_summary() {
  node -e '
    const m = require(process.argv[1]);
    const t = m.template, s = m.shapes, p = m.poses;
    console.log(`dataset   ${process.argv[2]}`);
    console.log(`inputs    ${m.package.name}@${m.package.version}, digest ${m.inputs_digest}`);
    console.log(`template  ${t.vertices} vertices, ${t.faces} faces, ${t.parts} parts, ` +
                `height ${t.height_m.toFixed(3)} m`);
    console.log(`shapes    ${s.train} train, ${s.test} test`);
    console.log(`poses     ${p.train} train, ${p.test} test`);
  ' "$SYMSCAPE_DATASET/manifest.json" "$SYMSCAPE_DATASET"
}

# Where the default model trained on this dataset goes (used by the training step).
default_model_path() {
  printf '%s/models/%s.ssm\n' "$SYMSCAPE_CACHE" "$(basename "$SYMSCAPE_DATASET")"
}

# Replaces this script with the server on the default model, once the server is built.
start_server() {
  local server="$SYMSCAPE_ROOT/build/bin/symscape-server"
  local model
  model="$(default_model_path)"
  if [ ! -x "$server" ]; then
    log "not starting the server: $server is not built yet (lands with the server)"
    return 0
  fi
  if [ ! -f "$model" ]; then
    log "not starting the server: no model at $model yet (training lands with the server)"
    return 0
  fi
  exec "$server" --model "$model"
}

main() {
  symscape_setup
  configure_and_build
  prepare_dataset
  print_dataset_summary
  start_server
}

# Sourced (for its functions) or executed.
if [ "${BASH_SOURCE[0]}" = "$0" ]; then
  main "$@"
fi
