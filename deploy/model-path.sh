#!/usr/bin/env bash
# Prints the path of the default model for the current sources and options (the file
# ./deploy/run.sh trains and serves, keyed like it: SYMSCAPE_PREPARE_ARGS, SYMSCAPE_TRAIN_ARGS);
# exits 1 with a message when that model has not been trained yet.
set -euo pipefail

# shellcheck source=deploy/run.sh
source "$(dirname "${BASH_SOURCE[0]}")/run.sh"

model="$(default_model_path)"
[ -f "$model" ] || die "no model at $model yet: run ./deploy/run.sh once"
printf '%s\n' "$model"
