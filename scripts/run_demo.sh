#!/usr/bin/env bash
# The main job. Until the model lands this is the engine's benchmark suite on this machine
# (CUDA benchmarks report "no CUDA device" without a GPU).
set -euo pipefail
cd "$(dirname "$0")/.."
scripts/setup.sh
./build/bench/waffle_bench --benchmark_min_time=0.2
