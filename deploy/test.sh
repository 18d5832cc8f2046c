#!/usr/bin/env bash
# Sets the machine up, builds everything (Release, build/ or $SYMSCAPE_BUILD_DIR) and runs the
# whole test suite.
# Exit code: ctest's. A clang-format check over our sources reports but does not fail the run.
set -euo pipefail

# shellcheck source=deploy/setup.sh
source "$(dirname "${BASH_SOURCE[0]}")/setup.sh"

# Our C++ sources (not generated code, not the build trees).
our_sources() {
  (
    cd "$SYMSCAPE_ROOT"
    if git rev-parse --is-inside-work-tree >/dev/null 2>&1; then
      git ls-files -- '*.h' '*.cc'
    else
      find model server client tests -name '*.h' -o -name '*.cc'
    fi
  )
}

check_format() {
  if ! command -v clang-format >/dev/null 2>&1; then
    log "clang-format not installed: format check skipped"
    return 0
  fi
  local files=() f
  while IFS= read -r f; do files+=("$f"); done < <(our_sources)
  [ "${#files[@]}" -eq 0 ] && return 0
  local bad=()
  for f in "${files[@]}"; do
    (cd "$SYMSCAPE_ROOT" && clang-format --dry-run --Werror "$f" >/dev/null 2>&1) || bad+=("$f")
  done
  if [ "${#bad[@]}" -eq 0 ]; then
    log "clang-format: ${#files[@]} files clean"
  else
    log "clang-format: ${#bad[@]} of ${#files[@]} files need formatting (not fatal):"
    printf '  %s\n' "${bad[@]}" >&2
  fi
}

main() {
  symscape_setup
  configure_and_build
  check_format
  local rc=0
  ctest --test-dir "$SYMSCAPE_BUILD_PATH" --output-on-failure -j2 || rc=$?
  exit "$rc"
}

# Sourced (for its functions) or executed.
if [ "${BASH_SOURCE[0]}" = "$0" ]; then
  main "$@"
fi
