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
target_compile_definitions(waffle_bench PRIVATE WAFFLE_SHARED_DATA="${PROJECT_SOURCE_DIR}/../shared/data")
