# Top-level build used by scikit-build-core: the torch-free C++ core plus the nanobind module.
cmake_minimum_required(VERSION 3.18...3.31)
project(cokoslam LANGUAGES CXX)

set(CMAKE_CXX_STANDARD 17)
set(CMAKE_CXX_STANDARD_REQUIRED ON)
set(CMAKE_POSITION_INDEPENDENT_CODE ON)

add_subdirectory(cpp)

if(SKBUILD)
  find_package(Python 3.11 COMPONENTS Interpreter Development.Module REQUIRED)
  find_package(nanobind CONFIG REQUIRED)
  nanobind_add_module(_native NB_STATIC cpp/bindings/coko_native.cpp)
  target_link_libraries(_native PRIVATE cokoslam_core)
  install(TARGETS _native LIBRARY DESTINATION cokoslam/rasterizer)
endif()
