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

# The installed package as a product sees it (tests/consumer/run_consumer_test.cmake).
if(TARGET waffle_shared)
  add_test(NAME consumer_package COMMAND ${CMAKE_COMMAND}
    -DWAFFLE_BUILD=${PROJECT_BINARY_DIR} -DWAFFLE_SOURCE=${PROJECT_SOURCE_DIR}
    -DGENERATOR=${CMAKE_GENERATOR} -DMAKE_PROGRAM=${CMAKE_MAKE_PROGRAM} -DCXX=${CMAKE_CXX_COMPILER}
    -DBUILD_TYPE=${CMAKE_BUILD_TYPE} -DPOINTS=4000 -DWAFFLE_DATA=${PROJECT_SOURCE_DIR}/../shared/data
    -P ${CMAKE_CURRENT_SOURCE_DIR}/consumer/run_consumer_test.cmake)
  set_tests_properties(consumer_package PROPERTIES TIMEOUT 600)
endif()
