#!/usr/bin/env bash
# Sets up (packages + build) and runs the whole test suite with CTest. CUDA tests skip
# (reported as skipped, not passed) on machines without a GPU.
set -euo pipefail
cd "$(dirname "$0")/.."
scripts/setup.sh
# A short libFuzzer run of the checkpoint readers (ASan + UBSan), before the test runner so that
# CTest's summary stays the last line. Long runs: tests/fuzz/FUZZ_RESULTS.md.
tests/fuzz/run_fuzz.sh "${WAFFLE_FUZZ_SECONDS:-60}"
cd build
ctest --output-on-failure -j"$(nproc)" --timeout 1800
