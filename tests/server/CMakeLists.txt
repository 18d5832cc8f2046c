# The server and client tests: in-process channels and loopback ports, on the toy model.
symscape_add_test(symscape_server_test
  SOURCES worker_pool_test.cc proto_conversions_test.cc service_test.cc client_test.cc
          test_server.cc
  DEPS    symscape_server_lib symscape_client_lib spdlog::spdlog)
