# symscape_client_lib: channels, the client wrapper, animate/bench/fit commands (testable);
# symscape-client: flag parsing only.
file(GLOB SYMSCAPE_CLIENT_SOURCES CONFIGURE_DEPENDS ${CMAKE_CURRENT_SOURCE_DIR}/*.cc)
list(REMOVE_ITEM SYMSCAPE_CLIENT_SOURCES ${CMAKE_CURRENT_SOURCE_DIR}/main.cc)
add_library(symscape_client_lib STATIC ${SYMSCAPE_CLIENT_SOURCES})
target_include_directories(symscape_client_lib PUBLIC ${PROJECT_SOURCE_DIR})
target_link_libraries(symscape_client_lib
  PUBLIC symscape::proto symscape::model gRPC::grpc++ nlohmann_json::nlohmann_json
         absl::status absl::statusor absl::strings absl::str_format Threads::Threads)
symscape_set_warnings(symscape_client_lib)

add_executable(symscape-client main.cc)
target_link_libraries(symscape-client PRIVATE symscape_client_lib CLI11::CLI11)
symscape_set_warnings(symscape-client)
