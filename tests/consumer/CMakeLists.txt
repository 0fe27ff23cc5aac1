# A product's view of waffle: a project that knows only an installed waffle. The ctest
# consumer_package (run_consumer_test.cmake) installs the build into a fresh prefix, copies this
# folder out of the source tree and builds it against that prefix. A product needs what the
# first block holds: find_package(waffle) and target_link_libraries(... waffle::waffle).
cmake_minimum_required(VERSION 3.24)
project(waffle_consumer LANGUAGES C CXX)  # CXX also for the C program: libwaffle is C++
find_package(waffle REQUIRED)
add_executable(segment_cpp segment.cpp)
target_link_libraries(segment_cpp PRIVATE waffle::waffle)          # libwaffle.so
add_executable(segment_c segment.c)
target_link_libraries(segment_c PRIVATE waffle::waffle)
add_executable(segment_c_static segment.c)
target_link_libraries(segment_c_static PRIVATE waffle::waffle_static)  # libwaffle.a
# The C program checks that the library is the version the package says it is.
target_compile_definitions(segment_c PRIVATE WAFFLE_PACKAGE_VERSION="${waffle_VERSION}")
target_compile_definitions(segment_c_static PRIVATE WAFFLE_PACKAGE_VERSION="${waffle_VERSION}")

# The test's checks: the package, its headers and its libraries all come from the prefix.
if(DEFINED WAFFLE_EXPECTED_PREFIX)
  get_filename_component(prefix "${WAFFLE_EXPECTED_PREFIX}" REALPATH)
  set(paths "${waffle_DIR}")
  foreach(tgt waffle::waffle_shared waffle::waffle_static)
    get_target_property(inc ${tgt} INTERFACE_INCLUDE_DIRECTORIES)
    get_target_property(configs ${tgt} IMPORTED_CONFIGURATIONS)
    list(APPEND paths ${inc})
    foreach(cfg ${configs})
      get_target_property(loc ${tgt} IMPORTED_LOCATION_${cfg})
      list(APPEND paths "${loc}")
    endforeach()
  endforeach()
  foreach(p ${paths})
    get_filename_component(real "${p}" REALPATH)
    string(FIND "${real}/" "${prefix}/" at)
    if(NOT at EQUAL 0)
      message(FATAL_ERROR "consumer: '${p}' is not under the install prefix '${prefix}'")
    endif()
  endforeach()
  message(STATUS "consumer: waffle ${waffle_VERSION} (CUDA ${waffle_WITH_CUDA}); every path under ${prefix}")
endif()
