# symscape_client_lib: channels, the client wrapper, animate/bench/fit commands (testable);
# symscape-client: flag parsing only.
add_library(symscape_client_lib STATIC
  animate.cc
  bench.cc
  body_model_client.cc
  channel.cc
  commands.cc
  stats.cc)
target_include_directories(symscape_client_lib PUBLIC ${PROJECT_SOURCE_DIR})
target_link_libraries(symscape_client_lib
  PUBLIC symscape::proto symscape::model gRPC::grpc++ nlohmann_json::nlohmann_json
         absl::status absl::statusor absl::strings absl::str_format Threads::Threads)
symscape_set_warnings(symscape_client_lib)

add_executable(symscape-client main.cc)
target_link_libraries(symscape-client PRIVATE symscape_client_lib CLI11::CLI11)
symscape_set_warnings(symscape-client)
