# The C ABI tests as a CMake project (tests/c_abi.rs configures and runs it): test_reb
# linked against failpatch::failpatch (shared) and failpatch::failpatch_static.
#
#   cmake -S tests/c -B build/c -Dfailpatch_DIR=$PWD/cmake [-DFAILPATCH_LIB_DIR=...]
#   cmake --build build/c && build/c/test_reb ... (arguments: see test_reb.c)
cmake_minimum_required(VERSION 3.16)
project(failpatch_c_tests LANGUAGES C)

set(CMAKE_C_STANDARD 11)
set(CMAKE_C_STANDARD_REQUIRED ON)
set(CMAKE_C_EXTENSIONS OFF)

find_package(failpatch CONFIG REQUIRED)
find_package(Threads REQUIRED)

foreach(kind shared static)
  if(kind STREQUAL "shared")
    set(name test_reb)
    set(lib failpatch::failpatch)
  else()
    set(name test_reb_static)
    set(lib failpatch::failpatch_static)
    if(NOT TARGET ${lib})
      message(FATAL_ERROR "libfailpatch.a was not found next to ${FAILPATCH_LIBRARY}")
    endif()
  endif()
  add_executable(${name} test_reb.c)
  target_link_libraries(${name} PRIVATE ${lib} Threads::Threads m)
  target_compile_options(${name} PRIVATE -Wall -Wextra -Werror -pedantic)
endforeach()
