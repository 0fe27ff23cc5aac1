# One test program: the op registry drives the gradient, CUDA-vs-CPU, determinism and
# coverage checks; other suites (io, model, ...) add their own test_*.cpp files here.
find_package(GTest REQUIRED)
file(GLOB WAFFLE_TEST_SRC CONFIGURE_DEPENDS *.cpp cases/*.cpp)
add_executable(waffle_tests ${WAFFLE_TEST_SRC})
waffle_target_defaults(waffle_tests)
target_link_libraries(waffle_tests PRIVATE waffle_engine GTest::gtest GTest::gtest_main)
foreach(lib waffle_io waffle_model)
  if(TARGET ${lib})
    target_link_libraries(waffle_tests PRIVATE ${lib})
  endif()
endforeach()
target_compile_definitions(waffle_tests PRIVATE
  WAFFLE_SOURCE_DIR_DEFAULT="${PROJECT_SOURCE_DIR}"
  WAFFLE_SHARED_DATA_DEFAULT="${PROJECT_SOURCE_DIR}/../shared/data")
target_compile_options(waffle_tests PRIVATE -include ${CMAKE_CURRENT_SOURCE_DIR}/test_paths.h)
include(GoogleTest)
gtest_discover_tests(waffle_tests DISCOVERY_TIMEOUT 60)
