#!/usr/bin/env bash
# Sets up (packages + build) and runs the whole test suite with CTest. CUDA tests skip
# (reported as skipped, not passed) on machines without a GPU.
set -euo pipefail
cd "$(dirname "$0")/.."
scripts/setup.sh
cd build
ctest --output-on-failure -j"$(nproc)" --timeout 1800
