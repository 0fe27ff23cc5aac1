// Test paths: environment first, then the paths this build was configured with.
#include <cstdlib>

const char* waffle_source_dir() {
  const char* e = std::getenv("WAFFLE_SOURCE");
  return e && *e ? e : WAFFLE_SOURCE_DIR_DEFAULT;
}
const char* waffle_shared_data_dir() {
  const char* e = std::getenv("WAFFLE_DATA");
  return e && *e ? e : WAFFLE_SHARED_DATA_DEFAULT;
}
