# The real binaries end to end on a reduced real model: prepare, train, serve, fit over RPC,
# animate, SIGTERM. A shell test; skipped without the MakeHuman package. Run it alone with
# `ctest -L e2e`.
add_test(NAME e2e.serve_fit_animate COMMAND bash ${CMAKE_CURRENT_SOURCE_DIR}/e2e_test.sh)
# SYMSCAPE_SLOW_FACTOR (tests/CMakeLists.txt): sanitizer builds get longer limits.
math(EXPR _e2e_timeout "400 * ${SYMSCAPE_SLOW_FACTOR}")
set_tests_properties(e2e.serve_fit_animate PROPERTIES
  TIMEOUT ${_e2e_timeout}
  SKIP_RETURN_CODE 77
  RUN_SERIAL TRUE
  LABELS "e2e"
  ENVIRONMENT "SYMSCAPE_BIN_DIR=${CMAKE_RUNTIME_OUTPUT_DIRECTORY};SYMSCAPE_SLOW_FACTOR=${SYMSCAPE_SLOW_FACTOR}")
