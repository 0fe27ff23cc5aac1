# Google Benchmark: BM_<kernel>_<cpu|cuda> at the model's real shapes, one file per family.
find_package(benchmark REQUIRED)
file(GLOB WAFFLE_BENCH_SRC CONFIGURE_DEPENDS *.cpp)
add_executable(waffle_bench ${WAFFLE_BENCH_SRC})
waffle_target_defaults(waffle_bench)
target_link_libraries(waffle_bench PRIVATE waffle_engine benchmark::benchmark)
foreach(lib waffle_io waffle_model)
  if(TARGET ${lib})
    target_link_libraries(waffle_bench PRIVATE ${lib})
  endif()
endforeach()
# Real scans for the benchmarks (override at run time with the WAFFLE_DATA environment variable).
target_compile_definitions(waffle_bench PRIVATE WAFFLE_SHARED_DATA="${PROJECT_SOURCE_DIR}/../shared/data"
                                               WAFFLE_SOURCE_DIR="${PROJECT_SOURCE_DIR}")

# Optional: cuDNN's depth-wise conv against ours (bench/cudnn/). Its own program, so that
# waffle_bench never needs libcudnn at run time; built only when cuDNN is installed.
if(WAFFLE_HAVE_CUDA)
  find_path(WAFFLE_CUDNN_INCLUDE cudnn.h HINTS ${CUDAToolkit_INCLUDE_DIRS})
  find_library(WAFFLE_CUDNN_LIBRARY cudnn HINTS ${CUDAToolkit_LIBRARY_DIR})
  if(WAFFLE_CUDNN_INCLUDE AND WAFFLE_CUDNN_LIBRARY)
    add_executable(waffle_bench_cudnn bench_main.cpp cudnn/bench_conv_dw_cudnn.cpp)
    waffle_target_defaults(waffle_bench_cudnn)
    target_include_directories(waffle_bench_cudnn PRIVATE ${WAFFLE_CUDNN_INCLUDE})
    target_link_libraries(waffle_bench_cudnn PRIVATE waffle_engine benchmark::benchmark ${WAFFLE_CUDNN_LIBRARY})
    message(STATUS "waffle: cuDNN comparison benchmark (waffle_bench_cudnn) with ${WAFFLE_CUDNN_LIBRARY}")
  endif()
endif()
