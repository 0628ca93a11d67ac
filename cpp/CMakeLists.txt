# Standalone torch-free C++17 core. Builds and tests without Python:
#   cmake -S cpp -B build/cpp -DCOKO_BUILD_TESTS=ON && cmake --build build/cpp && ctest --test-dir build/cpp
cmake_minimum_required(VERSION 3.18...3.31)
project(cokoslam_core LANGUAGES CXX)

set(CMAKE_CXX_STANDARD 17)
set(CMAKE_CXX_STANDARD_REQUIRED ON)
set(CMAKE_POSITION_INDEPENDENT_CODE ON)
if(NOT CMAKE_BUILD_TYPE)
  set(CMAKE_BUILD_TYPE Release)
endif()

option(COKO_BUILD_TESTS "Build the C++ unit tests (GoogleTest)" OFF)

find_package(OpenMP REQUIRED COMPONENTS CXX)

file(GLOB_RECURSE COKO_CORE_SOURCES CONFIGURE_DEPENDS ${CMAKE_CURRENT_SOURCE_DIR}/cokoslam/*.cpp)
add_library(cokoslam_core STATIC ${COKO_CORE_SOURCES})
target_include_directories(cokoslam_core PUBLIC ${CMAKE_CURRENT_SOURCE_DIR})
target_link_libraries(cokoslam_core PUBLIC OpenMP::OpenMP_CXX)
# The kernels' floating-point options on the command line, not only in their files' `#pragma GCC
# optimize`: GCC 12 does not apply the pragma's no-math-errno to the inlined lane helpers (a small
# test: with or without a target attribute), so every lane's sqrt was a scalar sqrtss with an errno
# fallback call; with the flag it is one vsqrtps. no-math-errno and no-trapping-math change no
# computed value (errno and FP flags are never read); fp-contract=off: multiply-adds fuse only
# where the source asks (mul_add), alike in every variant.
target_compile_options(cokoslam_core PRIVATE -O3 -Wall -Wextra)
if(CMAKE_CXX_COMPILER_ID MATCHES "GNU|Clang")
  target_compile_options(cokoslam_core PRIVATE -fno-math-errno -fno-trapping-math -ffp-contract=off)
endif()

if(COKO_BUILD_TESTS)
  enable_testing()
  find_package(GTest REQUIRED)
  file(GLOB COKO_TEST_SOURCES CONFIGURE_DEPENDS ${CMAKE_CURRENT_SOURCE_DIR}/tests/*.cpp)
  add_executable(cokoslam_core_tests ${COKO_TEST_SOURCES})
  target_link_libraries(cokoslam_core_tests PRIVATE cokoslam_core GTest::gtest GTest::gtest_main)
  include(GoogleTest)
  gtest_discover_tests(cokoslam_core_tests)
endif()
