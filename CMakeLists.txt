# symscape: a fitting server for the symmetricSCAPE parametric body model.
cmake_minimum_required(VERSION 3.22)
# PCL's CMake config pulls VTK, which needs MPI's C target: C must be enabled.
project(symscape VERSION 0.1.0 LANGUAGES C CXX)

set(CMAKE_CXX_STANDARD 17)
set(CMAKE_CXX_STANDARD_REQUIRED ON)
set(CMAKE_CXX_EXTENSIONS OFF)
set(CMAKE_EXPORT_COMPILE_COMMANDS ON)
if(NOT CMAKE_BUILD_TYPE AND NOT CMAKE_CONFIGURATION_TYPES)
  set(CMAKE_BUILD_TYPE Release CACHE STRING "Build type" FORCE)
endif()
set(CMAKE_RUNTIME_OUTPUT_DIRECTORY ${CMAKE_BINARY_DIR}/bin)

option(SYMSCAPE_BUILD_TESTS "Build the test suite" ON)
option(SYMSCAPE_WERROR "Treat warnings in our own targets as errors" OFF)
set(SYMSCAPE_SANITIZERS "" CACHE STRING "Sanitizers for all targets, e.g. address;undefined or thread")

find_package(Threads REQUIRED)
find_package(Eigen3 3.4 REQUIRED NO_MODULE)
find_package(Ceres REQUIRED)
find_package(absl REQUIRED)
find_package(Protobuf REQUIRED)
find_package(gRPC CONFIG REQUIRED)
find_package(spdlog REQUIRED)
find_package(nlohmann_json 3 REQUIRED)
find_package(CLI11 REQUIRED)
find_package(ZLIB REQUIRED)
find_package(PCL 1.12 REQUIRED COMPONENTS common kdtree io)

if(SYMSCAPE_SANITIZERS)
  string(REPLACE ";" "," _san "${SYMSCAPE_SANITIZERS}")
  add_compile_options(-fsanitize=${_san} -fno-omit-frame-pointer -fno-sanitize-recover=undefined)
  add_link_options(-fsanitize=${_san})
  if("address" IN_LIST SYMSCAPE_SANITIZERS)
    # Eigen 3.4 (Memory.h) stops trusting glibc's 16-byte malloc alignment when
    # __SANITIZE_ADDRESS__ is defined and switches to its handmade allocator, which keeps an
    # offset byte in front of every block. Debian's Ceres and PCL are not sanitized and allocate
    # with plain malloc, so an Eigen object made in one and freed in our code (seen with Ceres'
    # GradientChecker::ProbeResults; PCL's point vectors use the same Eigen allocator) had its
    # free read before the block: ASan's heap-buffer-overflow in handmade_aligned_free. Both
    # sides must agree, and ASan's malloc is 16-byte aligned on x86-64 like glibc's, so Eigen
    # stays on malloc (ASan still checks those blocks: malloc is what it intercepts).
    add_compile_definitions(EIGEN_MALLOC_ALREADY_ALIGNED=1)
  endif()
endif()

# Warnings only on our own targets: Eigen, PCL and generated code are noisy.
function(symscape_set_warnings target)
  target_compile_options(${target} PRIVATE -Wall -Wextra -Wpedantic -Wshadow -Woverloaded-virtual
                                           -Wno-sign-compare)
  if(SYMSCAPE_WERROR)
    target_compile_options(${target} PRIVATE -Werror)
  endif()
endfunction()

add_subdirectory(proto)
add_subdirectory(model)
add_subdirectory(server)
add_subdirectory(client)

if(SYMSCAPE_BUILD_TESTS)
  enable_testing()
  find_package(GTest REQUIRED)
  include(GoogleTest)
  add_subdirectory(tests)
endif()
