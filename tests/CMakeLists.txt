# One test executable per area; ctest still sees every TEST() through gtest_discover_tests.
file(GLOB SYMSCAPE_TESTUTIL_SOURCES CONFIGURE_DEPENDS ${CMAKE_CURRENT_SOURCE_DIR}/testutil/*.cc)
add_library(symscape_testutil STATIC ${SYMSCAPE_TESTUTIL_SOURCES})
target_include_directories(symscape_testutil PUBLIC ${CMAKE_CURRENT_SOURCE_DIR})
target_link_libraries(symscape_testutil PUBLIC symscape::model GTest::gtest GTest::gmock)
symscape_set_warnings(symscape_testutil)

function(symscape_add_test name)
  cmake_parse_arguments(ARG "" "" "SOURCES;DEPS" ${ARGN})
  add_executable(${name} ${ARG_SOURCES})
  target_link_libraries(${name} PRIVATE ${ARG_DEPS} symscape_testutil GTest::gtest_main)
  target_include_directories(${name} PRIVATE ${PROJECT_SOURCE_DIR}/model/src)
  symscape_set_warnings(${name})
  gtest_discover_tests(${name} DISCOVERY_TIMEOUT 120
                       PROPERTIES ENVIRONMENT "SYMSCAPE_BIN_DIR=${CMAKE_RUNTIME_OUTPUT_DIRECTORY}")
endfunction()

file(GLOB SYMSCAPE_MODEL_TESTS CONFIGURE_DEPENDS ${CMAKE_CURRENT_SOURCE_DIR}/model/*_test.cc)
symscape_add_test(symscape_model_test SOURCES ${SYMSCAPE_MODEL_TESTS}
                  DEPS symscape::model Ceres::ceres nlohmann_json::nlohmann_json)
target_include_directories(symscape_model_test SYSTEM PRIVATE ${PCL_INCLUDE_DIRS})
# GCC 12 reports a null memmove argument inside libstdc++'s vector::assign as inlined into
# Ceres' gradient checker at -O2/-O3 (a false positive: the range is empty there).
if(CMAKE_CXX_COMPILER_ID STREQUAL "GNU")
  set_source_files_properties(model/cost_test.cc PROPERTIES COMPILE_OPTIONS -Wno-nonnull)
endif()
target_link_libraries(symscape_model_test PRIVATE ${PCL_LIBRARIES})

if(EXISTS ${CMAKE_CURRENT_SOURCE_DIR}/server/CMakeLists.txt)
  add_subdirectory(server)
endif()
# The shell tests run the real binaries on a real (tiny) model: prepare, train, fit. Binaries
# built with SYMSCAPE_SANITIZERS run several times slower (ASan + UBSan), so those tests multiply
# their ctest timeouts and the time limits of the fits they run by this factor.
if(SYMSCAPE_SANITIZERS)
  set(SYMSCAPE_SLOW_FACTOR 6)
else()
  set(SYMSCAPE_SLOW_FACTOR 1)
endif()
foreach(area cluster fuzz e2e)
  if(EXISTS ${CMAKE_CURRENT_SOURCE_DIR}/${area}/CMakeLists.txt)
    add_subdirectory(${area})
  endif()
endforeach()
