#!/usr/bin/env bash
# Run ON the GPU machine (device tool, after tools/gpu/stage.sh here; carry build-gpu/dist.tar.xz
# and .devdata): the channel mixes' balanced tiles against their tiles in turn -- TF32
# (WAFFLE_TF32_BALANCED, on by default since session 21) and fp16 (WAFFLE_WGMMA_BALANCED, off
# by default until measured): their tests, the kernels alone and gathered, and the L48 networks
# alone on scan 00/000000-000005, each off then on in one call; and the TF32 kernel's weights
# kept by the model (WAFFLE_TF32_WEIGHTS_ONCE, on by default since session 21, not yet run
# there) against remade each call, with their tests. ~3 minutes.
set -uo pipefail
source "$(dirname "$0")/device_env.sh"
nvidia-smi --query-gpu=name,driver_version --format=csv,noheader; date -u +%T
timeout 120 $D/waffle_tests --gtest_filter='ChannelMlpTf32.*:Fp16Trunk.ChannelMlpWgmma*:GatheredResidual.*Wgmma*:CudaFastMode.*:CudaSpin.*' 2>&1 |
  grep -E "OK \]|FAILED|Failure|Expected|SKIPPED|balanced\)|all scans" | head -40
bench() {  # NAME FILTER [ENV]: the benchmarks' medians
  env ${3:-} timeout 60 $D/waffle_bench --benchmark_filter="$2" --benchmark_min_time=0.1 --benchmark_repetitions=3 \
    --benchmark_report_aggregates_only=true --benchmark_out="$OUT/$1.json" --benchmark_out_format=json > "$OUT/$1.log" 2>&1
  echo "$1 (${3:-default}): exit $?"; grep -E "median" "$OUT/$1.log" | cut -c1-110
}
bench variant 'channel_mlp_last_(tf32|f16)_variant'
bench rows 'channel_mlp_last_rows'  # 2, 3, 3.47, 4 rounds, the GPU's time alone (session 21 counted the host's too)
for v in 0 1; do bench gathered_$v 'gathered_channel_mlp_(tf32|f16)' "WAFFLE_TF32_BALANCED=$v WAFFLE_WGMMA_BALANCED=$v"; done
w=$(placeholder_weights 48)
segment() {  # PRECISION ENV...: the L48 network alone on 00/000000-000005
  local p=$1; shift
  echo "-- L48 $p, the network alone, $*"
  env "$@" timeout 60 $D/waffle segment --weights $w --input .devdata/semantickitti/sequences/00 --output /tmp/p48 \
    --device cuda --precision $p --isolate-network 2>&1 | grep -E '^  (network|total)|rror'
}
for v in 0 1 0 1; do segment tf32 WAFFLE_TF32_BALANCED=$v; done
for v in 0 1 0 1; do segment tf32 WAFFLE_TF32_WEIGHTS_ONCE=$v; done  # the model's weight copy, made once or each call
for v in 0 1 0 1; do segment fp16 WAFFLE_WGMMA_BALANCED=$v; done
date -u +%T
