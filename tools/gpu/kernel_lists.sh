#!/usr/bin/env bash
# Run ON the GPU machine: an L48 scan's kernels (TF32, then fp16) at the GPU's own clocks, each
# kernel's calls, mean and total (kernel_times.sh over `waffle segment --isolate-network`, whose
# repeats are in the totals: read the means), after the network's own timing. Under a
# minute a precision (session 23: 14-30 s).
# KERNEL_LIST_PRECISIONS ("tf32 fp16"), KERNEL_LAUNCHES (700: about
# the first two scans').
set -uo pipefail
source tools/gpu/device_env.sh
w=$(placeholder_weights 48)
seq=.devdata/semantickitti/sequences/00  # six scans: the first is the warm-up
for p in ${KERNEL_LIST_PRECISIONS:-tf32 fp16}; do
  $D/waffle segment --weights $w --input $seq --output /tmp/o_$p --device cuda --precision $p --isolate-network 2>&1 | grep -E '^  (network|total)'
  KERNEL_CLOCKS=none KERNEL_LAUNCHES=${KERNEL_LAUNCHES:-700} KERNEL_TIMEOUT=200 KERNEL_COMMAND="$D/waffle segment --weights $w --input $seq --output /tmp/k_$p --device cuda --precision $p --isolate-network" bash tools/gpu/kernel_times.sh > $OUT/kl_$p.log 2>&1
  echo "== $p"; head -32 $OUT/kl_$p.log | cut -c1-150
done
