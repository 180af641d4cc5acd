# The C++ controller example, built against libfailpatch through its CMake package.
#
#   cargo build --release -p failpatch --lib
#   cmake -S examples/cpp_controller -B build/cpp_controller -Dfailpatch_DIR=$PWD/cmake
#   cmake --build build/cpp_controller
#
# failpatch_DIR points at cmake/ of this repository (or <prefix>/lib/cmake/failpatch of an
# install). FAILPATCH_ROOT and FAILPATCH_LIB_DIR select the tree and the library
# directory (default: target/release, else target/debug); see cmake/failpatchConfig.cmake.
cmake_minimum_required(VERSION 3.16)
project(failpatch_cpp_controller LANGUAGES CXX)

set(CMAKE_CXX_STANDARD 17)
set(CMAKE_CXX_STANDARD_REQUIRED ON)
set(CMAKE_CXX_EXTENSIONS OFF)
if(NOT CMAKE_BUILD_TYPE AND NOT CMAKE_CONFIGURATION_TYPES)
  set(CMAKE_BUILD_TYPE Release)
endif()

find_package(failpatch CONFIG REQUIRED)
find_package(Threads REQUIRED)

add_executable(cpp_controller main.cpp)
target_link_libraries(cpp_controller PRIVATE failpatch::failpatch Threads::Threads)
target_compile_options(cpp_controller PRIVATE -Wall -Wextra)
