# symscape_server_lib: the service (testable in-process); symscape-server: flags, signals, main.
file(GLOB SYMSCAPE_SERVER_SOURCES CONFIGURE_DEPENDS ${CMAKE_CURRENT_SOURCE_DIR}/*.cc)
list(REMOVE_ITEM SYMSCAPE_SERVER_SOURCES ${CMAKE_CURRENT_SOURCE_DIR}/main.cc)
add_library(symscape_server_lib STATIC ${SYMSCAPE_SERVER_SOURCES})
target_include_directories(symscape_server_lib PUBLIC ${PROJECT_SOURCE_DIR})
target_link_libraries(symscape_server_lib
  PUBLIC symscape::model symscape::proto gRPC::grpc++ absl::status absl::statusor absl::strings
         absl::any_invocable Threads::Threads
  PRIVATE gRPC::grpc++_reflection spdlog::spdlog OpenSSL::Crypto)
symscape_set_warnings(symscape_server_lib)

add_executable(symscape-server main.cc)
target_link_libraries(symscape-server PRIVATE symscape_server_lib CLI11::CLI11 spdlog::spdlog
                                              absl::str_format)
symscape_set_warnings(symscape-server)
