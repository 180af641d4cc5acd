# CMake package of libfailpatch (the C ABI, include/failpatch.h; its C++ wrapper
# include/failpatch.hpp is in the same include directory):
#
#   find_package(failpatch CONFIG REQUIRED)          # with -Dfailpatch_DIR=<repo>/cmake
#   target_link_libraries(app PRIVATE failpatch::failpatch)
#
# Imported targets:
#   failpatch::failpatch         libfailpatch.so (shared; the default)
#   failpatch::failpatch_static  libfailpatch.a, with the system libraries Rust needs
#                                (defined when libfailpatch.a is found)
# Hints (CMake variables or environment variables of the same name):
#   FAILPATCH_ROOT     the source tree (include/ and target/) or an install prefix
#                      (include/ and lib/); default: the directory above this file
#   FAILPATCH_LIB_DIR  the directory holding libfailpatch.so / .a; default: the first of
#                      <root>/target/release, <root>/target/debug, <root>/lib that has it
# Result variables: failpatch_FOUND, failpatch_VERSION, FAILPATCH_INCLUDE_DIR,
# FAILPATCH_LIBRARY, FAILPATCH_STATIC_LIBRARY.
cmake_minimum_required(VERSION 3.16)

if(NOT DEFINED FAILPATCH_ROOT AND DEFINED ENV{FAILPATCH_ROOT})
  set(FAILPATCH_ROOT "$ENV{FAILPATCH_ROOT}")
endif()
if(NOT DEFINED FAILPATCH_ROOT)
  get_filename_component(FAILPATCH_ROOT "${CMAKE_CURRENT_LIST_DIR}/.." ABSOLUTE)
  # An install puts this file in <prefix>/lib/cmake/failpatch.
  if(NOT EXISTS "${FAILPATCH_ROOT}/include/failpatch.h")
    get_filename_component(FAILPATCH_ROOT "${CMAKE_CURRENT_LIST_DIR}/../../.." ABSOLUTE)
  endif()
endif()
if(NOT DEFINED FAILPATCH_LIB_DIR AND DEFINED ENV{FAILPATCH_LIB_DIR})
  set(FAILPATCH_LIB_DIR "$ENV{FAILPATCH_LIB_DIR}")
endif()

if(DEFINED FAILPATCH_LIB_DIR)
  set(_failpatch_lib_hints "${FAILPATCH_LIB_DIR}")
else()
  set(_failpatch_lib_hints
      "${FAILPATCH_ROOT}/target/release" "${FAILPATCH_ROOT}/target/debug" "${FAILPATCH_ROOT}/lib")
endif()

# NO_CACHE (CMake >= 3.21) lets a changed hint take effect without clearing the cache.
set(_failpatch_nocache "")
if(CMAKE_VERSION VERSION_GREATER_EQUAL 3.21)
  set(_failpatch_nocache NO_CACHE)
endif()
find_path(FAILPATCH_INCLUDE_DIR failpatch.h
          HINTS "${FAILPATCH_ROOT}/include" NO_DEFAULT_PATH ${_failpatch_nocache})
find_library(FAILPATCH_LIBRARY NAMES libfailpatch.so failpatch
             HINTS ${_failpatch_lib_hints} NO_DEFAULT_PATH ${_failpatch_nocache})
find_library(FAILPATCH_STATIC_LIBRARY NAMES libfailpatch.a
             HINTS ${_failpatch_lib_hints} NO_DEFAULT_PATH ${_failpatch_nocache})

# The version: VERSION of an install, or the workspace Cargo.toml of the source tree.
set(failpatch_VERSION "")
if(EXISTS "${CMAKE_CURRENT_LIST_DIR}/VERSION")
  file(STRINGS "${CMAKE_CURRENT_LIST_DIR}/VERSION" failpatch_VERSION LIMIT_COUNT 1)
elseif(EXISTS "${FAILPATCH_ROOT}/Cargo.toml")
  file(STRINGS "${FAILPATCH_ROOT}/Cargo.toml" _failpatch_version_line
       REGEX "^version = \"[0-9]+\\.[0-9]+\\.[0-9]+.*\"" LIMIT_COUNT 1)
  string(REGEX REPLACE "^version = \"([^\"]+)\".*" "\\1" failpatch_VERSION
         "${_failpatch_version_line}")
endif()

string(REPLACE ";" ", " _failpatch_where "${_failpatch_lib_hints}")
include(FindPackageHandleStandardArgs)
find_package_handle_standard_args(failpatch
  REQUIRED_VARS FAILPATCH_LIBRARY FAILPATCH_INCLUDE_DIR
  VERSION_VAR failpatch_VERSION
  REASON_FAILURE_MESSAGE
    "libfailpatch.so not found in ${_failpatch_where} (build it with `cargo build --release -p failpatch --lib`, or set FAILPATCH_LIB_DIR / FAILPATCH_ROOT)")

if(failpatch_FOUND AND NOT TARGET failpatch::failpatch)
  add_library(failpatch::failpatch SHARED IMPORTED)
  set_target_properties(failpatch::failpatch PROPERTIES
    IMPORTED_LOCATION "${FAILPATCH_LIBRARY}"
    # Rust's cdylib has no SONAME: link as -lfailpatch so that DT_NEEDED is
    # "libfailpatch.so" rather than the absolute build path.
    IMPORTED_NO_SONAME TRUE
    INTERFACE_INCLUDE_DIRECTORIES "${FAILPATCH_INCLUDE_DIR}")
endif()

if(failpatch_FOUND AND FAILPATCH_STATIC_LIBRARY AND NOT TARGET failpatch::failpatch_static)
  find_package(Threads REQUIRED)
  add_library(failpatch::failpatch_static STATIC IMPORTED)
  set_target_properties(failpatch::failpatch_static PROPERTIES
    IMPORTED_LOCATION "${FAILPATCH_STATIC_LIBRARY}"
    IMPORTED_LINK_INTERFACE_LANGUAGES "C"
    INTERFACE_INCLUDE_DIRECTORIES "${FAILPATCH_INCLUDE_DIR}"
    INTERFACE_LINK_LIBRARIES "Threads::Threads;${CMAKE_DL_LIBS};m"
    # tract's assembly kernels lack .note.GNU-stack: without this the program would get
    # an executable stack.
    INTERFACE_LINK_OPTIONS "LINKER:-z,noexecstack")
endif()

unset(_failpatch_lib_hints)
unset(_failpatch_nocache)
unset(_failpatch_where)
unset(_failpatch_version_line)
