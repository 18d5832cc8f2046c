# The server and client tests: in-process channels, loopback ports and the real binaries, on the
# toy model.
file(GLOB SYMSCAPE_SERVER_TEST_SOURCES CONFIGURE_DEPENDS ${CMAKE_CURRENT_SOURCE_DIR}/*.cc)
symscape_add_test(symscape_server_test
  SOURCES ${SYMSCAPE_SERVER_TEST_SOURCES}
  DEPS    symscape_server_lib symscape_client_lib spdlog::spdlog)
# binary_test.cc runs these.
add_dependencies(symscape_server_test symscape-server symscape-client)
