# The server and client tests: in-process channels, loopback ports and the real binaries, on the
# toy model.
symscape_add_test(symscape_server_test
  SOURCES worker_pool_test.cc proto_conversions_test.cc service_test.cc client_test.cc
          binary_test.cc performance_test.cc test_server.cc
  DEPS    symscape_server_lib symscape_client_lib spdlog::spdlog)
# binary_test.cc runs these.
add_dependencies(symscape_server_test symscape-server symscape-client)
