# The model library: template, synthesis, skinning, training, fitting. No gRPC, no protobuf.
file(GLOB SYMSCAPE_MODEL_SOURCES CONFIGURE_DEPENDS
     ${CMAKE_CURRENT_SOURCE_DIR}/src/*.cc ${CMAKE_CURRENT_SOURCE_DIR}/src/internal/*.cc)
add_library(symscape_model STATIC ${SYMSCAPE_MODEL_SOURCES})
add_library(symscape::model ALIAS symscape_model)
target_include_directories(symscape_model
  PUBLIC ${CMAKE_CURRENT_SOURCE_DIR}/include
  PRIVATE ${CMAKE_CURRENT_SOURCE_DIR}/src)
target_include_directories(symscape_model SYSTEM PRIVATE ${PCL_INCLUDE_DIRS})
target_compile_definitions(symscape_model PRIVATE ${PCL_DEFINITIONS})
target_link_libraries(symscape_model
  PUBLIC Eigen3::Eigen absl::status absl::statusor absl::strings Threads::Threads
  PRIVATE Ceres::ceres ${PCL_LIBRARIES} spdlog::spdlog nlohmann_json::nlohmann_json ZLIB::ZLIB)
symscape_set_warnings(symscape_model)

# symscape-model: prepare / train / eval / fit.
file(GLOB SYMSCAPE_MODEL_TOOL_SOURCES CONFIGURE_DEPENDS ${CMAKE_CURRENT_SOURCE_DIR}/tools/*.cc)
add_executable(symscape-model ${SYMSCAPE_MODEL_TOOL_SOURCES})
target_include_directories(symscape-model PRIVATE ${CMAKE_CURRENT_SOURCE_DIR}/src
                                                  ${CMAKE_CURRENT_SOURCE_DIR}/tools)
target_include_directories(symscape-model SYSTEM PRIVATE ${PCL_INCLUDE_DIRS})
target_link_libraries(symscape-model PRIVATE symscape_model CLI11::CLI11 spdlog::spdlog
                                             nlohmann_json::nlohmann_json ${PCL_LIBRARIES})
symscape_set_warnings(symscape-model)
