# The local cluster (deploy/local-cluster.sh) on the real binaries: replicas, round_robin spread,
# a drained and a killed replica under load, clean stop. A shell test; needs the MakeHuman
# package (skipped without it) and builds its own tiny model.
add_test(NAME cluster.local_cluster
         COMMAND bash ${CMAKE_CURRENT_SOURCE_DIR}/cluster_test.sh)
# SYMSCAPE_SLOW_FACTOR (tests/CMakeLists.txt): sanitizer builds get a longer limit, and the test
# stretches its load runs and time bounds by it.
math(EXPR _cluster_timeout "600 * ${SYMSCAPE_SLOW_FACTOR}")
set_tests_properties(cluster.local_cluster PROPERTIES
  TIMEOUT ${_cluster_timeout}
  SKIP_RETURN_CODE 77
  RUN_SERIAL TRUE
  LABELS "cluster;deploy"
  ENVIRONMENT "SYMSCAPE_BIN_DIR=${CMAKE_RUNTIME_OUTPUT_DIRECTORY};SYMSCAPE_SLOW_FACTOR=${SYMSCAPE_SLOW_FACTOR}")

# What can be checked of the container and the manifests without Docker or a cluster: the
# Dockerfile's runtime packages against ldd of the built binaries, the manifests' consistency.
add_test(NAME deploy.check COMMAND bash ${PROJECT_SOURCE_DIR}/deploy/check-deploy.sh)
set_tests_properties(deploy.check PROPERTIES
  TIMEOUT 120
  LABELS "deploy"
  ENVIRONMENT "SYMSCAPE_BIN_DIR=${CMAKE_RUNTIME_OUTPUT_DIRECTORY}")
# deploy.check must be able to fail: damaged copies of deploy/k8s (a wrong probe port, a
# selector matching nothing, an Envoy chain Envoy would refuse, ...) each fail it by name.
add_test(NAME deploy.check_rejects_damaged_manifests
         COMMAND bash ${CMAKE_CURRENT_SOURCE_DIR}/check_deploy_test.sh)
set_tests_properties(deploy.check_rejects_damaged_manifests PROPERTIES
  TIMEOUT 300
  SKIP_RETURN_CODE 77
  LABELS "deploy")
