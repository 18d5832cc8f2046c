# symscape_server_lib: the service (testable in-process); symscape-server: flags, signals, main.
add_library(symscape_server_lib STATIC
  benchmark.cc
  body_model_service.cc
  call_log.cc
  grpc_status.cc
  proto_conversions.cc
  server.cc
  server_options.cc
  worker_pool.cc)
target_include_directories(symscape_server_lib PUBLIC ${PROJECT_SOURCE_DIR})
target_link_libraries(symscape_server_lib
  PUBLIC symscape::model symscape::proto gRPC::grpc++ absl::status absl::statusor absl::strings
         absl::any_invocable Threads::Threads
  PRIVATE gRPC::grpc++_reflection spdlog::spdlog)
symscape_set_warnings(symscape_server_lib)

add_executable(symscape-server main.cc)
target_link_libraries(symscape-server PRIVATE symscape_server_lib CLI11::CLI11 spdlog::spdlog
                                              absl::str_format)
symscape_set_warnings(symscape-server)
