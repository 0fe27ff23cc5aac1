#!/usr/bin/env bash
# Run ON the GPU machine after run_on_device.sh has unpacked the build: Nsight Compute's
# speed-of-light, occupancy and warp-stall sections for the hot inference kernels, one launch
# each at the model's shapes (scan 00/000000), if the machine has ncu. The full report goes to
# $OUT/ncu.txt, the metric lines to stdout.
#   NCU_KERNELS: "kernel-regex|benchmark-filter" pairs, one per line (default below; "gemm"
#   catches cuBLASLt's first product of the fp16 channel mix).
set -uo pipefail
source "$(dirname "$0")/ncu_env.sh"
"$NCU" --version | tail -1
# Where this ncu has it, the sections' bodies too (the warp-stall reasons, the pipes' utilization).
DETAILS=(); "$NCU" --help 2>&1 | grep -q -- "--print-details" && DETAILS=(--print-details all)
KERNELS=${NCU_KERNELS:-"edge_conv_f16_k|BM_edge_conv_max_fwd_f16_cuda
dw3x3_pair_tile_k|BM_spatial_mix_last_stage_cuda/proj:0/stage:2/f16:1
scatter_chunks_last_k|BM_spatial_mix_last_stage_cuda/proj:0/stage:1/f16:1
gemm|BM_channel_mlp_last_fwd_f16_cuda"}
while IFS='|' read -r kernel bench; do
  echo "== $kernel ($bench)"
  timeout 120 "$NCU" --kernel-name "regex:$kernel" --launch-skip 1 --launch-count 1 \
    --section SpeedOfLight --section Occupancy --section LaunchStats --section WarpStateStats \
    --section MemoryWorkloadAnalysis --section ComputeWorkloadAnalysis --section InstructionStats \
    --section SchedulerStats "${DETAILS[@]}" build-gpu/dist/waffle_bench --benchmark_filter="$bench" \
    --benchmark_min_time=0.01 2>&1 | tee -a "$OUT/ncu.txt" |
    grep -E "==ERROR==|Section:|[A-Za-z].* {2,}[A-Za-z%/]+ +[0-9.,]+$|[A-Za-z].* {2,}[0-9.,]+$" | head -90
done <<< "$KERNELS"
