#!/usr/bin/env bash
# Run ON the GPU machine (device tool, after tools/gpu/stage.sh here), a shorter call than
# run_on_device.sh for one kernel change: its tests first, its benchmarks, `waffle segment`
# (fp16 with the new kernels on, off, on again: WAFFLE_WGMMA, WAFFLE_PAIR_CHANNELS; TF32 on, off;
# then fp16 and TF32 with --isolate-network, the forward's own time) on
# 00/000000-000005,
# the PyTorch reference in the same call, then one shard of the CUDA suite.
#   AB_TESTS (gtest filter), AB_BENCH (benchmark regex; "none" skips), AB_MODELS ("48 12"; "none"),
#   AB_TESTS_TIMEOUT / AB_BENCH_TIMEOUT (seconds, 150 / 120: the registry's model-sized
#   DeterministicOnCuda cases take 3-7 s each, a benchmark family ~8 s to prepare),
#   AB_SHARD ("0/2": shard 0 of 2; "none" skips), AB_SHARD_TIMEOUT (seconds, 220), AB_TORCH (1),
#   AB_NEW / AB_OLD (the environments of segment's A/B).
set -uo pipefail
source "$(dirname "$0")/device_env.sh"
AB_NEW=${AB_NEW:-WAFFLE_WGMMA=channel_mix WAFFLE_PAIR_CHANNELS=64}
AB_OLD=${AB_OLD:-WAFFLE_WGMMA=0 WAFFLE_PAIR_CHANNELS=32}
nvidia-smi --query-gpu=name,driver_version --format=csv,noheader; date -u +%T
if [ -n "${AB_TESTS:-}" ]; then
  echo "== tests: $AB_TESTS"
  timeout "${AB_TESTS_TIMEOUT:-150}" $D/waffle_tests --gtest_filter="$AB_TESTS" > "$OUT/tests_ab.log" 2>&1; echo "exit $?"
  grep -E "^\[  (PASSED|FAILED|SKIPPED)|FAILED  \]|through|fp16 B|Failure|rror" "$OUT/tests_ab.log" | head -40
fi
if [ "${AB_BENCH:-none}" != none ]; then
  echo "== benchmarks: $AB_BENCH"
  timeout "${AB_BENCH_TIMEOUT:-120}" $D/waffle_bench --benchmark_filter="$AB_BENCH" --benchmark_min_time=0.1 --benchmark_repetitions=3 \
    --benchmark_report_aggregates_only=true --benchmark_out="$OUT/bench_ab.json" --benchmark_out_format=json \
    > "$OUT/bench_ab.log" 2>&1
  grep -E "median|rror" "$OUT/bench_ab.log" | cut -c1-130
fi
seg=.devdata/semantickitti/sequences/00
[ "${AB_MODELS:-}" = none ] || echo "== waffle segment, 00/000000-000005, placeholder weights"
for m in $([ "${AB_MODELS:-}" = none ] || echo ${AB_MODELS:-48 12}); do
  w=$(placeholder_weights $m)
  run() { timeout 60 $D/waffle segment --weights $w --input $seg --output /tmp/p$m --device cuda --precision "$1" \
            ${2:-} --label-map .devdata/semantic-kitti.yaml 2>&1 | grep -E '^  (pre-process|network|up-sample|total)|rror'; }
  for v in "$AB_NEW" "$AB_OLD" "$AB_NEW"; do  # the new kernels against the earlier ones
    echo "-- L$m fp16, $v"; (export $v; run fp16)
  done
  for v in "$AB_NEW" "$AB_OLD"; do echo "-- L$m tf32, $v"; (export $v; run tf32); done
  for p in fp16 tf32; do echo "-- L$m $p, the network alone (--isolate-network)"; run $p --isolate-network; done
done 2>&1 | tee "$OUT/segment_ab.log"
if [ "${AB_TORCH:-1}" = 1 ]; then
  date -u +%T; echo "== PyTorch reference (same GPU, same call)"
  PYTHONUNBUFFERED=1 timeout 100 python3 tools/reference/bench_ref.py --scan $seg/velodyne/000000.bin \
    --models "$(m=${AB_MODELS:-48 12}; [ "$m" = none ] && m="48 12"; echo $m | sed 's/\([0-9]*\)/war\1/g; s/ /,/g')" --runs 5 --warmup 2 > "$OUT/torch.log" 2>&1
  echo "exit $?"; tail -8 "$OUT/torch.log"
fi
if [ "${AB_SHARD:-0/2}" != none ]; then
  i=${AB_SHARD%/*}; n=${AB_SHARD#*/}
  date -u +%T; echo "== CUDA suite, shard $i of $n"
  GTEST_TOTAL_SHARDS=$n GTEST_SHARD_INDEX=$i timeout "${AB_SHARD_TIMEOUT:-220}" $D/waffle_tests \
    --gtest_filter='*Cuda*:*CUDA*:*cuda*' --gtest_output=json:"$OUT/shard$i.json" > "$OUT/shard$i.log" 2>&1
  echo "exit $?"; grep -E "^\[  (PASSED|FAILED)|FAILED  \]" "$OUT/shard$i.log" | tail -8
fi
date -u +%T
