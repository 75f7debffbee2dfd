cmake_minimum_required(VERSION 3.18...3.30)
project(endorecon_spatial LANGUAGES CXX)

set(CMAKE_CXX_STANDARD 17)
set(CMAKE_CXX_STANDARD_REQUIRED ON)
if (NOT CMAKE_BUILD_TYPE)
  set(CMAKE_BUILD_TYPE Release)
endif()

find_package(Python 3.11 COMPONENTS Interpreter Development.Module REQUIRED)
find_package(nanobind CONFIG REQUIRED)
find_package(Threads REQUIRED)

nanobind_add_module(_core NB_STATIC src/spatial/bindings.cpp)
target_include_directories(_core PRIVATE src/spatial)
target_link_libraries(_core PRIVATE Threads::Threads)
target_compile_options(_core PRIVATE $<$<CXX_COMPILER_ID:GNU,Clang>:-O3 -Wall -fno-math-errno>)
install(TARGETS _core LIBRARY DESTINATION pipeline/spatial)
