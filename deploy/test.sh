#!/usr/bin/env bash
# Sets the machine up, builds everything (Release, build/ or $SYMSCAPE_BUILD_DIR) and runs the
# whole test suite.
# Exit code: ctest's, or 1 when the tests pass but a source file is not clang-formatted (the check
# runs after the build, and the tests run either way).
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
    return 0
  fi
  log "clang-format: ${#bad[@]} of ${#files[@]} files need formatting (clang-format -i FILE):"
  printf '  %s\n' "${bad[@]}" >&2
  return 1
}

main() {
  symscape_setup
  configure_and_build
  local format_rc=0 rc=0
  check_format || format_rc=$?
  ctest --test-dir "$SYMSCAPE_BUILD_PATH" --output-on-failure -j2 || rc=$?
  if [ "$rc" -eq 0 ] && [ "$format_rc" -ne 0 ]; then
    log "the tests passed, but the format check failed (see above)"
    rc=1
  fi
  exit "$rc"
}

# Sourced (for its functions) or executed.
if [ "${BASH_SOURCE[0]}" = "$0" ]; then
  main "$@"
fi
