#!/usr/bin/env bash
# One command from a fresh Debian 12 machine (as root) to a running symscape:
#   setup -> build -> prepare the dataset (cached) -> train the default model (cached) -> server.
# Every step that produces data caches it under $SYMSCAPE_CACHE, keyed by what it depends on,
# and is skipped when its output already exists.
set -euo pipefail

# shellcheck source=deploy/setup.sh
source "$(dirname "${BASH_SOURCE[0]}")/setup.sh"

# Extra `symscape-model prepare` options (beyond --makehuman/--out), from $SYMSCAPE_PREPARE_ARGS
# (split on whitespace), e.g. "--shapes 600 --seed 7". They are part of the dataset key, so
# changing them prepares a new dataset next to the old one.
read -r -a PREPARE_ARGS <<<"${SYMSCAPE_PREPARE_ARGS:-}"
# The sources whose content decides what prepare writes.
PREPARE_SOURCES=(model/src/prepare.cc model/src/makehuman.cc)

# Extra `symscape-model train` options (beyond --data/--variant/--out), from $SYMSCAPE_TRAIN_ARGS,
# e.g. "--shape-components 40". Part of the model key, like the sources that decide what train
# writes.
read -r -a TRAIN_ARGS <<<"${SYMSCAPE_TRAIN_ARGS:-}"
TRAIN_VARIANT="symmetric"
# train.h holds the training defaults; eval.cc holds the Levenberg-Marquardt pose fit that
# training's pose refits use; the pose library and the stitching solve also go into what train
# writes.
TRAIN_SOURCES=(model/include/symscape/train.h model/src/train.cc model/src/body_model.cc model/src/model_io.cc model/src/eval.cc
  model/src/pose.cc model/src/internal/stitching.cc model/src/internal/fit_pose_library.cc)

# Where the server listens (printed before it starts).
SYMSCAPE_LISTEN="${SYMSCAPE_LISTEN:-0.0.0.0:50051}"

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

# The dataset folder for the current options and sources (whether or not it exists yet).
dataset_path() {
  local key
  key="$(dataset_key)" || return 1
  printf '%s/data/%s\n' "$SYMSCAPE_CACHE" "$key"
}

# Sets SYMSCAPE_DATASET and prepares it unless a complete one (with manifest.json) is there.
prepare_dataset() {
  SYMSCAPE_DATASET="$(dataset_path)"
  export SYMSCAPE_DATASET
  if [ -f "$SYMSCAPE_DATASET/manifest.json" ]; then
    log "dataset $SYMSCAPE_DATASET is ready (cached)"
    return 0
  fi
  log "preparing dataset $SYMSCAPE_DATASET"
  mkdir -p "$SYMSCAPE_CACHE/data"
  "$SYMSCAPE_BIN/symscape-model" prepare --makehuman "$SYMSCAPE_MAKEHUMAN" \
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

# Key of the default model: the dataset key, the variant and train options, and the content of
# the sources that decide what train writes (git blob hashes), hashed like the dataset key.
model_key() {
  local data_key
  data_key="$(dataset_key)" || return 1
  (
    cd "$SYMSCAPE_ROOT"
    printf 'dataset %s\n' "$data_key"
    printf 'variant %s\n' "$TRAIN_VARIANT"
    printf 'args %s\n' "${TRAIN_ARGS[*]:-}"
    git hash-object "${TRAIN_SOURCES[@]}"
  ) | sha256_text
}

# Where the default model for the current options and sources goes (whether or not it exists).
default_model_path() {
  local key
  key="$(model_key)" || return 1
  printf '%s/models/%s.ssm\n' "$SYMSCAPE_CACHE" "$key"
}

# Sets SYMSCAPE_DEFAULT_MODEL and trains it on $SYMSCAPE_DATASET unless the file is there (the
# trainer writes it atomically, so an existing file is a complete one).
train_default_model() {
  SYMSCAPE_DEFAULT_MODEL="$(default_model_path)"
  export SYMSCAPE_DEFAULT_MODEL
  if [ -f "$SYMSCAPE_DEFAULT_MODEL" ]; then
    log "model $SYMSCAPE_DEFAULT_MODEL is ready (cached)"
    return 0
  fi
  log "training the default $TRAIN_VARIANT model into $SYMSCAPE_DEFAULT_MODEL" \
    "(a few minutes at the default sizes; progress follows)"
  mkdir -p "$SYMSCAPE_CACHE/models"
  local t0=$SECONDS
  "$SYMSCAPE_BIN/symscape-model" train --data "$SYMSCAPE_DATASET" --variant "$TRAIN_VARIANT" \
    --out "$SYMSCAPE_DEFAULT_MODEL" "${TRAIN_ARGS[@]}" >&2
  [ -f "$SYMSCAPE_DEFAULT_MODEL" ] || die "train finished without writing $SYMSCAPE_DEFAULT_MODEL"
  log "trained in $((SECONDS - t0)) s"
}

# Replaces this script with the server on the default model.
start_server() {
  local server="$SYMSCAPE_BIN/symscape-server"
  [ -x "$server" ] || die "$server is not built"
  log "starting $server on $SYMSCAPE_LISTEN with model $SYMSCAPE_DEFAULT_MODEL" \
    "(Ctrl-C or SIGTERM drains and stops it)"
  exec "$server" --model "$SYMSCAPE_DEFAULT_MODEL" --listen "$SYMSCAPE_LISTEN"
}

main() {
  symscape_setup
  configure_and_build
  prepare_dataset
  print_dataset_summary
  train_default_model
  start_server
}

# Sourced (for its functions) or executed.
if [ "${BASH_SOURCE[0]}" = "$0" ]; then
  main "$@"
fi
