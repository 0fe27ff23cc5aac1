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
  # Hopper's warpgroup-product kernels need its arch-specific code (sm_90a), which runs on
  # compute capability 9.0 only: they build apart, always for 90a, and the host takes them on
  # such a device (kernels/fused.h, wgmma_on); the others keep CMAKE_CUDA_ARCHITECTURES.
  set(WAFFLE_KERNEL_SM90A kernels/cuda/channel_mlp_last_wgmma.cu kernels/cuda/channel_mlp_last_tf32_wgmma.cu
                          kernels/cuda/edge_conv_wgmma.cu kernels/cuda/edge_conv_tf32_wgmma.cu
                          kernels/cuda/peak_wgmma.cu kernels/cuda/wgmma_switch.cu)
  list(FILTER WAFFLE_KERNEL_CUDA EXCLUDE REGEX "(_wgmma|wgmma_switch)\\.cu$")
  add_library(waffle_kernels_sm90a OBJECT ${WAFFLE_KERNEL_SM90A})
  set_target_properties(waffle_kernels_sm90a PROPERTIES CUDA_ARCHITECTURES 90a)
  target_compile_definitions(waffle_kernels_sm90a PRIVATE WAFFLE_WGMMA)
  waffle_target_defaults(waffle_kernels_sm90a)
  add_library(waffle_kernels STATIC ${WAFFLE_KERNEL_CPU} ${WAFFLE_KERNEL_CUDA} $<TARGET_OBJECTS:waffle_kernels_sm90a>)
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
  set_property(SOURCE model/waffle_c.cpp APPEND PROPERTY COMPILE_DEFINITIONS
               WAFFLE_VERSION_STRING="${PROJECT_VERSION}")
endif()

# The library a product links, libwaffle.a and libwaffle.so, and `cmake --install` with a CMake
# package (find_package(waffle) + waffle::waffle). Both are made of the object files of the
# internal libraries above, so nothing is compiled twice: the default build only gains an
# archive and one shared link.
option(WAFFLE_BUILD_LIBRARY "Build libwaffle.a and libwaffle.so and their install rules" ON)
if(WAFFLE_BUILD_LIBRARY AND TARGET waffle_model AND TARGET waffle_io)
  include(GNUInstallDirs)
  include(CMakePackageConfigHelpers)
  set(WAFFLE_OBJECTS)
  set(WAFFLE_PARTS waffle_kernels waffle_engine waffle_io waffle_model)
  if(TARGET waffle_kernels_sm90a)
    list(APPEND WAFFLE_PARTS waffle_kernels_sm90a)
  endif()
  foreach(part ${WAFFLE_PARTS})
    list(APPEND WAFFLE_OBJECTS $<TARGET_OBJECTS:${part}>)
  endforeach()
  add_library(waffle_static STATIC ${WAFFLE_OBJECTS})
  add_library(waffle_shared SHARED ${WAFFLE_OBJECTS})
  set_target_properties(waffle_static waffle_shared PROPERTIES OUTPUT_NAME waffle LINKER_LANGUAGE CXX)
  set_target_properties(waffle_static PROPERTIES EXPORT_NAME waffle_static)
  set_target_properties(waffle_shared PROPERTIES EXPORT_NAME waffle_shared
                        VERSION ${PROJECT_VERSION} SOVERSION ${PROJECT_VERSION_MAJOR}.${PROJECT_VERSION_MINOR})

  # What users of the package need beyond libwaffle: one line per dependency of the internal
  # libraries, giving the package config's find_dependency() arguments ("" for none, e.g. for a
  # plain library path) and what both libraries link, e.g. for Debian's OpenBLAS:
  #   waffle_package_dependency("BLAS" BLAS::BLAS)
  # A dependency left out here fails libwaffle.so's link (--no-undefined) and the consumer test.
  set(WAFFLE_PACKAGE_DEPS "")
  macro(waffle_package_dependency find_args)
    if(NOT "${find_args}" STREQUAL "")
      string(APPEND WAFFLE_PACKAGE_DEPS "find_dependency(${find_args})\n")
    endif()
    target_link_libraries(waffle_static PRIVATE ${ARGN})  # exported as $<LINK_ONLY:...>
    target_link_libraries(waffle_shared PRIVATE ${ARGN})
  endmacro()
  waffle_package_dependency("OpenMP COMPONENTS CXX" OpenMP::OpenMP_CXX)
  if(WAFFLE_HAVE_CUDA)
    waffle_package_dependency("CUDAToolkit" CUDA::cudart_static CUDA::cublas CUDA::cublasLt)
  endif()

  # yaml-cpp, libpng and zlib, linked statically in-tree, travel inside libwaffle.a (their
  # members are added by a GNU ar MRI script after it is archived), so its users need neither.
  # Debian's libyaml-cpp.a and libpng16.a are not position-independent, so libwaffle.so links
  # their shared libraries (runtime packages libyaml-cpp0.7, libpng16-16, zlib1g).
  set(WAFFLE_BUNDLED ${WAFFLE_YAML_CPP_STATIC} ${WAFFLE_PNG_STATIC} ${WAFFLE_ZLIB_STATIC})
  find_library(WAFFLE_YAML_CPP_SHARED NAMES libyaml-cpp.so REQUIRED)
  find_library(WAFFLE_PNG_SHARED NAMES libpng16.so libpng.so REQUIRED)
  find_library(WAFFLE_ZLIB_SHARED NAMES libz.so REQUIRED)
  target_link_libraries(waffle_shared PRIVATE ${WAFFLE_YAML_CPP_SHARED} ${WAFFLE_PNG_SHARED}
                        ${WAFFLE_ZLIB_SHARED})
  # What static archives it takes in (cudart_static) stays hidden; and it is complete, every
  # symbol resolved at its link (not under sanitizers: clang leaves their runtime to the program).
  target_link_options(waffle_shared PRIVATE -Wl,--exclude-libs,ALL)
  if(NOT CMAKE_CXX_FLAGS MATCHES "-fsanitize")
    target_link_options(waffle_shared PRIVATE -Wl,--no-undefined)
  endif()
  set(mri "create $<TARGET_FILE:waffle_static>.tmp\naddlib $<TARGET_FILE:waffle_static>\n")
  foreach(lib ${WAFFLE_BUNDLED})
    string(APPEND mri "addlib ${lib}\n")
  endforeach()
  file(GENERATE OUTPUT ${PROJECT_BINARY_DIR}/waffle_static_bundle.mri CONTENT "${mri}save\nend\n")
  file(WRITE ${PROJECT_BINARY_DIR}/waffle_static_bundle.cmake
       "execute_process(COMMAND \"${CMAKE_AR}\" -M INPUT_FILE \"\${MRI}\" COMMAND_ERROR_IS_FATAL ANY)\n"
       "file(RENAME \"\${LIB}.tmp\" \"\${LIB}\")\n")
  add_custom_command(TARGET waffle_static POST_BUILD
    COMMAND ${CMAKE_COMMAND} -DMRI=${PROJECT_BINARY_DIR}/waffle_static_bundle.mri
            -DLIB=$<TARGET_FILE:waffle_static> -P ${PROJECT_BINARY_DIR}/waffle_static_bundle.cmake
    VERBATIM)

  # Installed headers: model/pipeline.h and what it includes, transitively (checked by the
  # consumer test, which compiles against the install prefix only), plus the C API as
  # waffle.h. Not the whole tree: the rest is internal and free to change. They go under
  # include/waffle/ so that engine/ and model/ do not land in a shared include folder; the
  # targets put include/waffle on the path, so a user writes #include "model/pipeline.h"
  # (as in-tree) and #include <waffle.h>.
  set(WAFFLE_INSTALL_INCLUDE ${CMAKE_INSTALL_INCLUDEDIR}/waffle)
  foreach(h model/pipeline.h model/block_times.h model/config.h engine/dtype.h engine/state_dict.h engine/tensor.h
            engine/error.h)
    get_filename_component(dir ${h} DIRECTORY)
    install(FILES ${h} DESTINATION ${WAFFLE_INSTALL_INCLUDE}/${dir})
  endforeach()
  install(FILES model/waffle_c.h DESTINATION ${WAFFLE_INSTALL_INCLUDE} RENAME waffle.h)
  foreach(lib waffle_static waffle_shared)
    target_include_directories(${lib} INTERFACE $<INSTALL_INTERFACE:${WAFFLE_INSTALL_INCLUDE}>)
    target_compile_features(${lib} INTERFACE cxx_std_17)
    if(WAFFLE_HAVE_CUDA)
      target_compile_definitions(${lib} INTERFACE WAFFLE_WITH_CUDA)
    endif()
  endforeach()
  install(TARGETS waffle_static waffle_shared EXPORT waffleTargets
          ARCHIVE DESTINATION ${CMAKE_INSTALL_LIBDIR} LIBRARY DESTINATION ${CMAKE_INSTALL_LIBDIR})
  set(WAFFLE_CMAKE_DIR ${CMAKE_INSTALL_LIBDIR}/cmake/waffle)
  install(EXPORT waffleTargets NAMESPACE waffle:: DESTINATION ${WAFFLE_CMAKE_DIR})
  file(CONFIGURE OUTPUT ${PROJECT_BINARY_DIR}/waffleConfig.cmake @ONLY CONTENT [=[
# The waffle package (written by waffle's CMakeLists.txt):
#   find_package(waffle REQUIRED)
#   target_link_libraries(app PRIVATE waffle::waffle)
# waffle::waffle is libwaffle.so (waffle::waffle_shared), or libwaffle.a (waffle::waffle_static)
# when waffle_USE_STATIC is ON; a C program links through the C++ linker: project(app C CXX).
# waffle_WITH_CUDA says whether this waffle has its CUDA backend.
include(CMakeFindDependencyMacro)
@WAFFLE_PACKAGE_DEPS@
include("${CMAKE_CURRENT_LIST_DIR}/waffleTargets.cmake")
set(waffle_WITH_CUDA @WAFFLE_HAVE_CUDA@)
if(NOT TARGET waffle::waffle)
  add_library(waffle::waffle INTERFACE IMPORTED)
  if(waffle_USE_STATIC)
    set_target_properties(waffle::waffle PROPERTIES INTERFACE_LINK_LIBRARIES waffle::waffle_static)
  else()
    set_target_properties(waffle::waffle PROPERTIES INTERFACE_LINK_LIBRARIES waffle::waffle_shared)
  endif()
endif()
]=])
  # 0.x: a minor version may break the API.
  write_basic_package_version_file(${PROJECT_BINARY_DIR}/waffleConfigVersion.cmake
                                   COMPATIBILITY SameMinorVersion)
  install(FILES ${PROJECT_BINARY_DIR}/waffleConfig.cmake ${PROJECT_BINARY_DIR}/waffleConfigVersion.cmake
          DESTINATION ${WAFFLE_CMAKE_DIR})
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
