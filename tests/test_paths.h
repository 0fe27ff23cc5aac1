// Where tests find the repository (fixtures) and the shared real scans. Force-included into
// every test file by tests/CMakeLists.txt, so WAFFLE_SOURCE_DIR and WAFFLE_SHARED_DATA can be
// used as strings. The environment (WAFFLE_SOURCE, WAFFLE_DATA) overrides the build-time
// paths, so a build carried to another machine (the GPU box) still finds its data.
#pragma once

const char* waffle_source_dir();
const char* waffle_shared_data_dir();

#define WAFFLE_SOURCE_DIR waffle_source_dir()
#define WAFFLE_SHARED_DATA waffle_shared_data_dir()
