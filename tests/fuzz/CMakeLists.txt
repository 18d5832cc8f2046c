# The request fuzz target (request_fuzz.cc) in two drivers:
# - symscape_request_fuzz_replay (every compiler): replays tests/fuzz/corpus/, a ctest, so CI runs
#   every saved input under the normal build.
# - symscape_request_fuzzer (clang only): the libFuzzer binary. For coverage of the server and
#   model code (not only of this directory) the whole build is instrumented by the `fuzz` preset
#   (clang, ASan + UBSan, -fsanitize=fuzzer-no-link, in build-clangfuzz/):
#     cmake --preset fuzz && cmake --build --preset fuzz -j2
#     build-clangfuzz/bin/symscape_request_fuzzer -max_total_time=1200 -max_len=8192 NEW_DIR \
#       tests/fuzz/corpus
add_library(symscape_request_fuzz STATIC request_fuzz.cc)
target_link_libraries(symscape_request_fuzz PUBLIC symscape_server_lib symscape_testutil)
symscape_set_warnings(symscape_request_fuzz)

add_executable(symscape_request_fuzz_replay replay_main.cc)
target_link_libraries(symscape_request_fuzz_replay PRIVATE symscape_request_fuzz)
symscape_set_warnings(symscape_request_fuzz_replay)
add_test(NAME fuzz.RequestCorpusReplay
         COMMAND symscape_request_fuzz_replay ${CMAKE_CURRENT_SOURCE_DIR}/corpus)
set_tests_properties(fuzz.RequestCorpusReplay PROPERTIES TIMEOUT 300)

if(CMAKE_CXX_COMPILER_ID MATCHES Clang)
  # The target is compiled again here, coverage-instrumented (the replay library is not, so it
  # links without a sanitizer runtime).
  add_executable(symscape_request_fuzzer fuzz_main.cc request_fuzz.cc)
  target_compile_options(symscape_request_fuzzer PRIVATE -fsanitize=fuzzer,address,undefined)
  target_link_options(symscape_request_fuzzer PRIVATE -fsanitize=fuzzer,address,undefined)
  target_link_libraries(symscape_request_fuzzer PRIVATE symscape_server_lib symscape_testutil)
  # ASan makes Eigen use its own allocator unless told that malloc is aligned (see the top-level
  # CMakeLists.txt); without the `fuzz` preset the libraries linked here are not sanitized and use
  # malloc, so this target must too.
  target_compile_definitions(symscape_request_fuzzer PRIVATE EIGEN_MALLOC_ALREADY_ALIGNED=1)
  symscape_set_warnings(symscape_request_fuzzer)
  if(NOT CMAKE_CXX_FLAGS MATCHES "fuzzer-no-link")
    message(STATUS "symscape_request_fuzzer: only tests/fuzz is coverage-instrumented; add "
                   "-DCMAKE_CXX_FLAGS=-fsanitize=fuzzer-no-link to instrument the server and model")
  endif()
endif()
