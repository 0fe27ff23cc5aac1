# ctest consumer_package: `cmake --install` of the just-built waffle into a fresh temporary
# prefix, then tests/consumer (copied out of the source tree) configured, built with the same
# generator and C++ compiler against that prefix alone, and run on the first points of a real
# scan: the C++ and the C program (shared and static library) must print the same labels.
# Also checks that nothing installed or compiled points back into the source or build tree.
# cmake -DWAFFLE_BUILD= -DWAFFLE_SOURCE= -DWAFFLE_DATA= -DGENERATOR= -DMAKE_PROGRAM= -DCXX=
#       -DBUILD_TYPE= -DPOINTS= -P run_consumer_test.cmake
# The environment's WAFFLE_SOURCE and WAFFLE_DATA override the repository and the shared data,
# as for the other tests (tests/test_paths.h).
cmake_minimum_required(VERSION 3.24)
foreach(v WAFFLE_SOURCE WAFFLE_DATA)
  if(DEFINED ENV{${v}})
    set(${v} "$ENV{${v}}")
  endif()
endforeach()
set(WEIGHTS "${WAFFLE_SOURCE}/tests/fixtures/model/wi_l4_f32_ln.weights.safetensors")  # L4 F32
set(SCAN "${WAFFLE_DATA}/semantickitti/sequences/00/velodyne/000000.bin")

function(run what)
  execute_process(COMMAND ${ARGN} RESULT_VARIABLE rc OUTPUT_VARIABLE out ERROR_VARIABLE err)
  if(NOT rc EQUAL 0)
    message(FATAL_ERROR "consumer: ${what} failed (${rc}); kept ${work}\n${out}\n${err}")
  endif()
  set(out "${out}" PARENT_SCOPE)
endfunction()

# A fresh folder outside both trees (they must not be prefixes of anything the consumer uses).
if(DEFINED ENV{TMPDIR})
  set(tmp "$ENV{TMPDIR}")
else()
  set(tmp /tmp)
endif()
string(RANDOM LENGTH 10 tag)
set(work "${tmp}/waffle_consumer_${tag}")
file(REMOVE_RECURSE "${work}")
set(prefix "${work}/prefix")

run("cmake --install" "${CMAKE_COMMAND}" --install "${WAFFLE_BUILD}" --prefix "${prefix}")
file(COPY "${WAFFLE_SOURCE}/tests/consumer/CMakeLists.txt" "${WAFFLE_SOURCE}/tests/consumer/segment.cpp"
          "${WAFFLE_SOURCE}/tests/consumer/segment.c" DESTINATION "${work}/src")
run("configuring the consumer" "${CMAKE_COMMAND}" -S "${work}/src" -B "${work}/build" -G "${GENERATOR}"
    "-DCMAKE_MAKE_PROGRAM=${MAKE_PROGRAM}" "-DCMAKE_CXX_COMPILER=${CXX}" "-DCMAKE_BUILD_TYPE=${BUILD_TYPE}"
    "-DCMAKE_PREFIX_PATH=${prefix}" "-DWAFFLE_EXPECTED_PREFIX=${prefix}"
    -DCMAKE_EXPORT_COMPILE_COMMANDS=ON -DCMAKE_FIND_USE_PACKAGE_REGISTRY=OFF)
run("building the consumer" "${CMAKE_COMMAND}" --build "${work}/build")

# No path into the source or build tree in the package, the headers or the consumer's commands.
file(GLOB_RECURSE installed "${prefix}/*.cmake" "${prefix}/*.h")
foreach(f ${installed} "${work}/build/compile_commands.json" "${work}/build/build.ninja")
  if(EXISTS "${f}")
    file(READ "${f}" text)
    foreach(tree "${WAFFLE_SOURCE}" "${WAFFLE_BUILD}")
      string(FIND "${text}" "${tree}" at)
      if(NOT at EQUAL -1)
        message(FATAL_ERROR "consumer: ${f} names '${tree}'; kept ${work}")
      endif()
    endforeach()
  endif()
endforeach()

set(first "")
foreach(prog segment_cpp segment_c segment_c_static)
  run("${prog}" "${work}/build/${prog}" "${WEIGHTS}" "${SCAN}" "${POINTS}")
  message(STATUS "${prog}: ${out}")
  if(NOT out MATCHES "^points ${POINTS} classes [0-9]+ labelled ${POINTS} histogram( [0-9]+)+\n$")
    message(FATAL_ERROR "consumer: ${prog} printed '${out}', not every one of ${POINTS} points labelled")
  endif()
  if(first STREQUAL "")
    set(first "${out}")
  elseif(NOT out STREQUAL first)
    message(FATAL_ERROR "consumer: ${prog} printed '${out}', segment_cpp '${first}'")
  endif()
endforeach()
file(REMOVE_RECURSE "${work}")
