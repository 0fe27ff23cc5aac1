# waffle: the WaffleAndRange LiDAR segmenter in C++ and CUDA.
# Always builds the CPU path; builds the CUDA path too when nvcc is found (WAFFLE_CUDA=AUTO),
# so CI compiles the CUDA code even on machines without a GPU.
cmake_minimum_required(VERSION 3.24)
project(waffle LANGUAGES CXX VERSION 0.1.0)

set(WAFFLE_CUDA "AUTO" CACHE STRING "Build the CUDA backend: AUTO, ON or OFF")
option(WAFFLE_BUILD_TESTS "Build the tests" ON)
option(WAFFLE_BUILD_BENCH "Build the benchmarks" ON)
option(WAFFLE_BUILD_TOOLS "Build the waffle command" ON)

set(CMAKE_CXX_STANDARD 20)
set(CMAKE_CXX_STANDARD_REQUIRED ON)
set(CMAKE_POSITION_INDEPENDENT_CODE ON)
if(NOT CMAKE_BUILD_TYPE AND NOT CMAKE_CONFIGURATION_TYPES)
  set(CMAKE_BUILD_TYPE Release CACHE STRING "" FORCE)
endif()

set(WAFFLE_HAVE_CUDA OFF)
if(NOT WAFFLE_CUDA STREQUAL "OFF")
  include(CheckLanguage)
  if(NOT CMAKE_CUDA_COMPILER AND EXISTS /usr/local/cuda/bin/nvcc)
    set(CMAKE_CUDA_COMPILER /usr/local/cuda/bin/nvcc)
  endif()
  check_language(CUDA)
  if(CMAKE_CUDA_COMPILER)
    set(WAFFLE_HAVE_CUDA ON)
  elseif(WAFFLE_CUDA STREQUAL "ON")
    message(FATAL_ERROR "WAFFLE_CUDA=ON but no CUDA compiler (nvcc) was found")
  endif()
endif()
if(WAFFLE_HAVE_CUDA)
  if(NOT CMAKE_CUDA_ARCHITECTURES)
    set(CMAKE_CUDA_ARCHITECTURES 90)  # the H100 we are lent; override for other GPUs
  endif()
  enable_language(CUDA)
  # CMake 3.25 cannot give nvcc 13 a C++20 flag; the .cu files need no more than C++17.
  set(CMAKE_CUDA_STANDARD 17)
  set(CMAKE_CUDA_STANDARD_REQUIRED ON)
  find_package(CUDAToolkit REQUIRED)
endif()
message(STATUS "waffle: CUDA backend ${WAFFLE_HAVE_CUDA}")

find_package(OpenMP REQUIRED COMPONENTS CXX)
find_package(Eigen3 3.3 REQUIRED NO_MODULE)

set(WAFFLE_WARNINGS -Wall -Wextra -Wpedantic -Wno-unused-parameter)
function(waffle_target_defaults tgt)
  target_compile_options(${tgt} PRIVATE
    $<$<COMPILE_LANGUAGE:CXX>:${WAFFLE_WARNINGS}>
    $<$<COMPILE_LANGUAGE:CUDA>:--expt-relaxed-constexpr -Xcompiler=-Wall,-Wno-unused-parameter>)
  target_include_directories(${tgt} PUBLIC $<BUILD_INTERFACE:${PROJECT_SOURCE_DIR}>)
  if(WAFFLE_HAVE_CUDA)
    target_compile_definitions(${tgt} PUBLIC WAFFLE_WITH_CUDA)
  endif()
endfunction()

# kernels <- engine <- layers/model <- tools; io uses engine only.
file(GLOB WAFFLE_KERNEL_CPU CONFIGURE_DEPENDS kernels/cpu/*.cpp)
file(GLOB WAFFLE_KERNEL_CUDA CONFIGURE_DEPENDS kernels/cuda/*.cu)
if(WAFFLE_HAVE_CUDA)
  list(FILTER WAFFLE_KERNEL_CPU EXCLUDE REGEX "no_cuda\\.cpp$")
  add_library(waffle_kernels STATIC ${WAFFLE_KERNEL_CPU} ${WAFFLE_KERNEL_CUDA})
  target_link_libraries(waffle_kernels PUBLIC CUDA::cudart_static CUDA::cublas CUDA::cublasLt)
  set_target_properties(waffle_kernels PROPERTIES CUDA_SEPARABLE_COMPILATION OFF)
else()
  add_library(waffle_kernels STATIC ${WAFFLE_KERNEL_CPU})
endif()
waffle_target_defaults(waffle_kernels)
target_link_libraries(waffle_kernels PUBLIC OpenMP::OpenMP_CXX Eigen3::Eigen)
# The CPU kernels' instruction set: Eigen's GEMM runs 2.8x faster with AVX-512 than with the
# SSE2 baseline here. "native" suits a build used where it is made (CI, a user's machine);
# a build carried to another machine takes a portable level (tools/gpu/stage.sh: x86-64-v3).
# No FMA contraction, so results do not depend on the level.
set(WAFFLE_CPU_ARCH "native" CACHE STRING "-march= for the CPU kernels (native, x86-64-v3, x86-64, ...)")
target_compile_options(waffle_kernels PRIVATE $<$<COMPILE_LANGUAGE:CXX>:-march=${WAFFLE_CPU_ARCH} -ffp-contract=off>)

file(GLOB WAFFLE_ENGINE_SRC CONFIGURE_DEPENDS engine/*.cpp engine/ops/*.cpp)
add_library(waffle_engine STATIC ${WAFFLE_ENGINE_SRC})
waffle_target_defaults(waffle_engine)
target_link_libraries(waffle_engine PUBLIC waffle_kernels)

file(GLOB WAFFLE_IO_SRC CONFIGURE_DEPENDS io/*.cpp)
if(WAFFLE_IO_SRC)
  find_package(nlohmann_json 3 REQUIRED)  # Debian: nlohmann-json3-dev (header-only)
  add_library(waffle_io STATIC ${WAFFLE_IO_SRC})
  waffle_target_defaults(waffle_io)
  target_link_libraries(waffle_io PUBLIC waffle_engine nlohmann_json::nlohmann_json)
  # yaml-cpp (Debian libyaml-cpp-dev) linked statically: the GPU machine has no libyaml-cpp.so.
  find_path(WAFFLE_YAML_CPP_INCLUDE yaml-cpp/yaml.h REQUIRED)
  find_library(WAFFLE_YAML_CPP_STATIC NAMES libyaml-cpp.a REQUIRED)
  target_include_directories(waffle_io PRIVATE ${WAFFLE_YAML_CPP_INCLUDE})
  target_link_libraries(waffle_io PRIVATE ${WAFFLE_YAML_CPP_STATIC})
  # libpng and zlib linked statically, like yaml-cpp: the GPU machine's image may lack them.
  find_library(WAFFLE_PNG_STATIC NAMES libpng16.a libpng.a REQUIRED)
  find_library(WAFFLE_ZLIB_STATIC NAMES libz.a REQUIRED)
  target_link_libraries(waffle_io PRIVATE ${WAFFLE_PNG_STATIC} ${WAFFLE_ZLIB_STATIC})
endif()

file(GLOB WAFFLE_MODEL_SRC CONFIGURE_DEPENDS layers/*.cpp model/*.cpp)
if(WAFFLE_MODEL_SRC)
  add_library(waffle_model STATIC ${WAFFLE_MODEL_SRC})
  waffle_target_defaults(waffle_model)
  target_link_libraries(waffle_model PUBLIC waffle_engine)
  # the config reader uses yaml-cpp too (found above, linked statically)
  target_include_directories(waffle_model PRIVATE ${WAFFLE_YAML_CPP_INCLUDE})
  target_link_libraries(waffle_model PRIVATE ${WAFFLE_YAML_CPP_STATIC})
  if(TARGET waffle_io)
    target_link_libraries(waffle_model PUBLIC waffle_io)
  endif()
endif()

if(WAFFLE_BUILD_TOOLS AND EXISTS ${PROJECT_SOURCE_DIR}/tools/CMakeLists.txt)
  add_subdirectory(tools)
endif()
if(WAFFLE_BUILD_TESTS)
  enable_testing()
  add_subdirectory(tests)
endif()
if(WAFFLE_BUILD_BENCH)
  add_subdirectory(bench)
endif()
