# Standalone build of the checkpoint/weight-file fuzzer (libFuzzer + ASan + UBSan), kept out of
# the main build so that it needs neither the engine nor OpenMP/Eigen: the readers it exercises
# (io/zip_reader, io/pickle*, io/torch_checkpoint, io/safetensors) use only engine headers.
# Configure with clang:  cmake -S tests/fuzz -B build-fuzz -DCMAKE_CXX_COMPILER=clang++
# (tests/fuzz/run_fuzz.sh does this).
cmake_minimum_required(VERSION 3.24)
project(waffle_fuzz LANGUAGES CXX)
set(CMAKE_CXX_STANDARD 20)
set(CMAKE_CXX_STANDARD_REQUIRED ON)
if(NOT CMAKE_CXX_COMPILER_ID MATCHES "Clang")
  message(FATAL_ERROR "the fuzzer needs clang (libFuzzer); configure with -DCMAKE_CXX_COMPILER=clang++")
endif()
get_filename_component(WAFFLE_ROOT "${CMAKE_CURRENT_SOURCE_DIR}/../.." ABSOLUTE)
set(SAN -fsanitize=fuzzer,address,undefined -fno-sanitize-recover=all)
add_executable(fuzz_checkpoint_reader
  fuzz_checkpoint_reader.cpp
  ${WAFFLE_ROOT}/io/zip_reader.cpp
  ${WAFFLE_ROOT}/io/pickle.cpp
  ${WAFFLE_ROOT}/io/pickle_globals.cpp
  ${WAFFLE_ROOT}/io/torch_checkpoint.cpp
  ${WAFFLE_ROOT}/io/safetensors.cpp)
target_include_directories(fuzz_checkpoint_reader PRIVATE ${WAFFLE_ROOT})
target_compile_options(fuzz_checkpoint_reader PRIVATE ${SAN} -g -O1 -fno-omit-frame-pointer
  -Wall -Wextra -Wpedantic -Wno-unused-parameter)
target_link_options(fuzz_checkpoint_reader PRIVATE ${SAN})
