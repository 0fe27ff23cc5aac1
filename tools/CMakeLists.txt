# The `waffle` command: one dispatcher (waffle_main.cpp) and one file per subcommand.
file(GLOB WAFFLE_TOOL_SRC CONFIGURE_DEPENDS *.cpp)
add_executable(waffle ${WAFFLE_TOOL_SRC})
waffle_target_defaults(waffle)
target_link_libraries(waffle PRIVATE waffle_model waffle_io)
