#!/usr/bin/env bash
# Run ON the GPU machine after run_on_device.sh has unpacked the build: the time of each kernel a
# benchmark launches (Nsight Compute's gpu__time_duration, kernels serialized), grouped by name and
# grid (kernel_times.py): calls, mean and total microseconds, largest total first. The first launches are the benchmark's
# warm-up and first iterations, so a kernel's mean is its time at that shape.
#   KERNEL_TIMES: benchmark filters, one per line; KERNEL_LAUNCHES: launches profiled (300);
#   KERNEL_METRICS: more ncu metrics, comma-separated e.g.
#   dram__throughput.avg.pct_of_peak_sustained_elapsed,lts__throughput.avg.pct_of_peak_sustained_elapsed
#   (each metric a replay: slower); KERNEL_CLOCKS=none: the GPU's own clocks (boost) rather than
#   the base clocks ncu locks by default, so the times compare with `waffle segment`'s; KERNEL_COMMAND: a whole command to profile instead (e.g. a
#   `waffle train` run), its first KERNEL_SKIP launches (0) left out, cut at KERNEL_TIMEOUT s (400).
set -uo pipefail
here=$(cd "$(dirname "$0")" && pwd)
source "$here/ncu_env.sh"
metrics="gpu__time_duration.sum${KERNEL_METRICS:+,$KERNEL_METRICS}"
clocks="--clock-control ${KERNEL_CLOCKS:-base}"
if [ -n "${KERNEL_COMMAND:-}" ]; then
  echo "== $KERNEL_COMMAND"
  timeout "${KERNEL_TIMEOUT:-400}" "$NCU" --csv $clocks --metrics "$metrics" --launch-skip "${KERNEL_SKIP:-0}" --launch-count "${KERNEL_LAUNCHES:-300}" \
    $KERNEL_COMMAND 2>/dev/null | grep '^"' > /tmp/kt.csv
  python3 "$here/kernel_times.py" /tmp/kt.csv
fi
while read -r bench; do
  [ -z "$bench" ] && continue
  echo "== $bench"
  timeout 150 "$NCU" --csv $clocks --metrics "$metrics" --launch-count "${KERNEL_LAUNCHES:-300}" \
    build-gpu/dist/waffle_bench --benchmark_filter="$bench" --benchmark_min_time=0.01 2>/dev/null > /tmp/kt.csv
  python3 "$here/kernel_times.py" /tmp/kt.csv
done <<< "${KERNEL_TIMES:-}"
