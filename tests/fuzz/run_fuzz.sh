#!/usr/bin/env bash
# Builds tests/fuzz/fuzz_checkpoint_reader (clang, libFuzzer + ASan + UBSan) and runs it for
# SECONDS, seeded from the real fixtures (tests/fixtures/pth) and tests/fuzz/seeds. Quiet: prints
# one summary line, or on a finding the tail of the log and the reproducer's path.
# Usage: tests/fuzz/run_fuzz.sh SECONDS [BUILD_DIR]     (BUILD_DIR defaults to build-fuzz/)
# Re-run a reproducer: BUILD_DIR/fuzz_checkpoint_reader BUILD_DIR/artifacts/crash-...
set -euo pipefail
secs=${1:?usage: run_fuzz.sh SECONDS [BUILD_DIR]}
here=$(cd "$(dirname "$0")" && pwd)
root=$(cd "$here/../.." && pwd)
build=${2:-$root/build-fuzz}
if ! command -v clang++ >/dev/null 2>&1; then
  echo "run_fuzz.sh: clang++ not found; install it with: apt-get install clang libclang-rt-14-dev" >&2
  exit 2
fi
mkdir -p "$build/corpus" "$build/artifacts"
gen=()
command -v ninja >/dev/null 2>&1 && gen=(-G Ninja)
if ! { cmake -S "$here" -B "$build" "${gen[@]}" -DCMAKE_CXX_COMPILER=clang++ \
         -DCMAKE_BUILD_TYPE=RelWithDebInfo && cmake --build "$build" -j 2; } >"$build/build.log" 2>&1; then
  tail -n 40 "$build/build.log" >&2
  echo "run_fuzz.sh: build failed (full log: $build/build.log)" >&2
  exit 2
fi
log="$build/fuzz.log"
set +e
"$build/fuzz_checkpoint_reader" -max_total_time="$secs" -timeout=10 -rss_limit_mb=2048 \
  -max_len=131072 -dict="$here/checkpoint.dict" -artifact_prefix="$build/artifacts/" \
  -print_final_stats=1 -print_funcs=0 "$build/corpus" "$root/tests/fixtures/pth" "$here/seeds" >"$log" 2>&1
rc=$?
set -e
execs=$(grep -o 'stat::number_of_executed_units: *[0-9]*' "$log" | grep -o '[0-9]*$' || true)
if [ "$rc" -ne 0 ]; then
  tail -n 60 "$log" >&2
  echo "run_fuzz.sh: FINDING after ${execs:-?} executions (exit $rc); reproducers in $build/artifacts/, log $log" >&2
  exit 1
fi
echo "fuzz: ${execs:-?} executions in ${secs}s, corpus $(ls "$build/corpus" | wc -l) files, no findings"
