# The real binaries end to end on a reduced real model: prepare, train, serve, fit over RPC,
# animate, SIGTERM. A shell test; skipped without the MakeHuman package. Run it alone with
# `ctest -L e2e`.
add_test(NAME e2e.serve_fit_animate COMMAND bash ${CMAKE_CURRENT_SOURCE_DIR}/e2e_test.sh)
set_tests_properties(e2e.serve_fit_animate PROPERTIES
  TIMEOUT 400
  SKIP_RETURN_CODE 77
  RUN_SERIAL TRUE
  LABELS "e2e"
  ENVIRONMENT "SYMSCAPE_BIN_DIR=${CMAKE_RUNTIME_OUTPUT_DIRECTORY}")
