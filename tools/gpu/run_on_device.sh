#!/usr/bin/env bash
# Run ON the GPU machine (through the device tool), after tools/gpu/stage.sh here:
# prints the machine, runs every CUDA test, every CUDA benchmark, and the PyTorch reference
# timings in the same session, then a short table. Full logs and JSON go to $OUT.
#   WAFFLE_TEST_FILTER (default: every CUDA test; '-*' none), WAFFLE_TEST_FIRST (tests run before
#   those, in a process of their own), WAFFLE_BENCH_FILTER (default "cuda";
#   "none" skips), WAFFLE_BENCH_MIN_TIME (0.05 s), WAFFLE_SKIP_SEGMENT=1, WAFFLE_SKIP_TORCH=1,
#   WAFFLE_TORCH_ARGS, WAFFLE_LARGE=1 (the L48 F256 whole-scan parity check against PyTorch made
#   here), WAFFLE_TRAIN_STEPS=1 (training step time and peak memory, ours and PyTorch's),
#   WAFFLE_TRAIN_MODELS ("48 12"), WAFFLE_TRAIN_BATCHES ("1 4"), WAFFLE_TRAIN_GRID ("auto"; e.g.
#   "dense sparse": the B4 --tf32 step with each --grid), WAFFLE_TRAIN_FUSION ("auto"; e.g.
#   "on off": each of those with each --fusion), WAFFLE_TRAIN_RECOMPUTE (1: also
#   --recompute, strict and TF32), WAFFLE_LEARNING=1 (learning_compare.sh, EPOCHS=...), WAFFLE_TRAJECTORY=1 (trajectory_parity.sh),
#   WAFFLE_TRAIN_KERNELS=1 (ncu: every kernel of two L48 B4 training steps, grouped, issue 6),
#   WAFFLE_PROFILE_OPS=1 (--profile-ops tables: L48 inference and training, issue 6; inference in
#   WAFFLE_PROFILE_PREC, default fp16; training with WAFFLE_PROFILE_TRAIN_ARGS, e.g. --tf32), WAFFLE_PRECISIONS (segment's, default "strict tf32 fp16"),
#   WAFFLE_THREADS="1 2 4 8 16" (CPU thread scaling of L12 and L48 on this machine's cores, PyTorch
#   CPU beside it; the carried build's CPU kernels are x86-64-v3).
set -uo pipefail
source "$(dirname "$0")/device_env.sh"
echo "== machine"; nvidia-smi --query-gpu=name,driver_version,memory.total,clocks.max.sm --format=csv,noheader
nproc; python3 -c "import torch; print('torch', torch.__version__, torch.version.cuda)" 2>/dev/null

if [ "${WAFFLE_LARGE:-0}" = 1 ]; then
  echo "== L48 F256 whole scan against PyTorch (strict fp32 on this GPU)"
  python3 tools/reference/make_fixtures.py --data .devdata --large /tmp/large-fixture 2>&1 | tail -2
  WAFFLE_LARGE_FIXTURES=/tmp/large-fixture build-gpu/dist/waffle_tests --gtest_filter='ModelReferenceLarge.*' 2>&1 |
    grep -E "relative L2|OK|FAILED|Failure|Expected|actual" | tee "$OUT/large.log"
fi

if [ -n "${WAFFLE_TEST_FIRST:-}" ]; then  # new kernels' tests in their own process: a fault there spares the rest
  echo "== CUDA tests first: $WAFFLE_TEST_FIRST"
  build-gpu/dist/waffle_tests --gtest_filter="$WAFFLE_TEST_FIRST" > "$OUT/tests_first.log" 2>&1
  echo "tests exit $?"; grep -E "^\[  (PASSED|FAILED|SKIPPED) |FAILED  \]|bound|rror" "$OUT/tests_first.log" | tail -30
fi
echo "== CUDA tests"
[ "${WAFFLE_TEST_FILTER:-}" = "-*" ] || build-gpu/dist/waffle_tests --gtest_filter="${WAFFLE_TEST_FILTER:-*Cuda*:*CUDA*:*cuda*}" \
  --gtest_output=json:"$OUT/tests.json" > "$OUT/tests.log" 2>&1
echo "tests exit $?"; grep -E "^\[  (PASSED|FAILED|SKIPPED) |FAILED  \]" "$OUT/tests.log" | tail -40

echo "== CUDA benchmarks"
[ "${WAFFLE_BENCH_FILTER:-}" = none ] || build-gpu/dist/waffle_bench --benchmark_filter="${WAFFLE_BENCH_FILTER:-cuda}" \
  --benchmark_min_time="${WAFFLE_BENCH_MIN_TIME:-0.05}" \
  --benchmark_out="$OUT/bench.json" --benchmark_out_format=json > "$OUT/bench.log" 2>&1
echo "bench exit $?"

if [ "${WAFFLE_SKIP_SEGMENT:-0}" != 1 ] && [ -x build-gpu/dist/waffle ]; then
  echo "== waffle segment end to end (00/000000-000005, read -> labels written), placeholder weights"
  seg=.devdata/semantickitti/sequences/00
  for m in 12 48; do
    w=$(placeholder_weights $m)
    for prec in ${WAFFLE_PRECISIONS:-strict tf32 fp16}; do
      echo "-- WaffleAndRange L$m F256, cuda, $prec"
      build-gpu/dist/waffle segment --weights $w --input $seg --output /tmp/pred$m --device cuda \
        --precision $prec --label-map .devdata/semantic-kitti.yaml 2>&1 | grep -vE '^\[' | tail -12
    done
    echo "-- WaffleAndRange L$m F256, cuda, strict, time per block (synchronized, so a little slower)"
    build-gpu/dist/waffle segment --weights $w --input $seg --output /tmp/pred$m --device cuda \
      --label-map .devdata/semantic-kitti.yaml --profile 2>&1 | sed -n "/per stage/,/head/p"
  done 2>&1 | tee "$OUT/segment.log"
fi

if [ "${WAFFLE_SKIP_TORCH:-0}" != 1 ] && [ -f tools/reference/bench_ref.py ]; then
  echo "== PyTorch reference (same GPU, same session)"
  PYTHONUNBUFFERED=1 timeout "${WAFFLE_TORCH_TIMEOUT:-240}" python3 tools/reference/bench_ref.py \
    ${WAFFLE_TORCH_ARGS:---scan .devdata/semantickitti/sequences/00/velodyne/000000.bin} \
    --json "$OUT/torch.json" > "$OUT/torch.log" 2>&1
  echo "torch exit $?"; tail -25 "$OUT/torch.log"
fi
if [ "${WAFFLE_TRAIN_STEPS:-0}" = 1 ]; then
  echo "== training step, 20,000-point crops (ours: median of the steps after the first 3)"
  for m in ${WAFFLE_TRAIN_MODELS:-48 12}; do
    for b in ${WAFFLE_TRAIN_BATCHES:-1 4}; do
      echo "-- WaffleAndRange L$m F256, batch $b"
      build-gpu/dist/waffle train --config configs/WaffleAndRange-$m-256__kitti.yaml --data .devdata/semantickitti \
        --train-seqs 00,07 --val-seqs none --label-map .devdata/semantic-kitti.yaml --batch-size $b \
        --max-steps 12 --out /tmp/train-$m-$b-$RANDOM --device cuda --no-progress 2>&1 | grep -E "^run:|rror"
    done
    for grid in ${WAFFLE_TRAIN_GRID:-auto}; do
      for fusion in ${WAFFLE_TRAIN_FUSION:-auto}; do
        echo "-- WaffleAndRange L$m F256, batch 4, --tf32 --grid $grid --fusion $fusion"
        rm -rf /tmp/train-$m-t
        build-gpu/dist/waffle train --config configs/WaffleAndRange-$m-256__kitti.yaml --data .devdata/semantickitti \
          --train-seqs 00,07 --val-seqs none --label-map .devdata/semantic-kitti.yaml --batch-size 4 --tf32 \
          --grid $grid --fusion $fusion --max-steps 12 --out /tmp/train-$m-t --device cuda --no-progress 2>&1 | grep -E "^run:|rror"
      done
    done
    recompute_flags=("" --tf32); [ "${WAFFLE_TRAIN_RECOMPUTE:-1}" = 1 ] || recompute_flags=()
    for p in "${recompute_flags[@]}"; do
      echo "-- WaffleAndRange L$m F256, batch 4, --recompute $p"
      build-gpu/dist/waffle train --config configs/WaffleAndRange-$m-256__kitti.yaml --data .devdata/semantickitti \
        --train-seqs 00,07 --val-seqs none --label-map .devdata/semantic-kitti.yaml --batch-size 4 --recompute $p \
        --max-steps 12 --out /tmp/train-$m-r$p-$RANDOM --device cuda --no-progress 2>&1 | grep -E "^run:|rror"
    done
  done 2>&1 | tee "$OUT/train_steps.log"
  PYTHONUNBUFFERED=1 timeout 300 python3 tools/reference/bench_ref.py \
    --scan .devdata/semantickitti/sequences/00/velodyne/000000.bin --models "$(echo ${WAFFLE_TRAIN_MODELS:-48 12} | sed 's/\([0-9]*\)/war\1/g; s/ /,/g')" --train --no-forward \
    --runs 10 --warmup 3 --label-yaml .devdata/semantic-kitti.yaml --json "$OUT/torch_train.json" > "$OUT/torch_train.log" 2>&1
  echo "torch train exit $?"; tail -12 "$OUT/torch_train.log"
fi
if [ "${WAFFLE_LEARNING:-0}" = 1 ]; then  # issue 5: L12 on 00's labelled scans, validated on 07
  echo "== learning comparison (EPOCHS=${EPOCHS:-config})"
  OUT=/tmp/waffle-learning bash tools/reference/learning_compare.sh 2>&1 | grep "^==" | tee "$OUT/learning.log"
  mkdir -p "$OUT/learning" && cp /tmp/waffle-learning/learning/ours/metrics.csv "$OUT/learning/ours_metrics.csv" &&
    cp /tmp/waffle-learning/learning/ours/val_iou.csv "$OUT/learning/ours_val_iou.csv" &&
    cp /tmp/waffle-learning/learning/ref/metrics.csv "$OUT/learning/ref_metrics.csv"
fi
if [ "${WAFFLE_TRAJECTORY:-0}" = 1 ]; then  # issue 5: 100 AdamW steps against PyTorch
  echo "== trajectory parity"
  OUT=/tmp/waffle-traj bash tools/reference/trajectory_parity.sh 2>&1 | grep -vE "^\[" | tail -8 | tee "$OUT/trajectory.log"
  mkdir -p "$OUT/trajectory" && cp /tmp/waffle-traj/trajectory/ours/metrics.csv "$OUT/trajectory/ours_metrics.csv" &&
    cp /tmp/waffle-traj/trajectory/ref.csv "$OUT/trajectory/ref.csv"
fi
if [ "${WAFFLE_TRAIN_KERNELS:-0}" = 1 ]; then  # issue 6: every kernel of two L48 B4 training steps (ncu, ~90 s)
  echo "== kernel time of two training steps (L48 F256, B 4, ${WAFFLE_PROFILE_TRAIN_ARGS:---tf32}; ncu, clocks locked)"
  KERNEL_TIMEOUT=200 KERNEL_TOP=40 KERNEL_LAUNCHES=100000 KERNEL_COMMAND="build-gpu/dist/waffle train \
    --config configs/WaffleAndRange-48-256__kitti.yaml --data .devdata/semantickitti --train-seqs 00,07 --val-seqs none \
    --label-map .devdata/semantic-kitti.yaml --batch-size 4 --max-steps 2 --device cuda --no-progress \
    --out /tmp/train-kernels ${WAFFLE_PROFILE_TRAIN_ARGS:---tf32}" bash tools/gpu/kernel_times.sh | tee "$OUT/train_kernels.log"
fi
if [ "${WAFFLE_PROFILE_OPS:-0}" = 1 ]; then  # issue 6: where the GPU time goes, per op
  echo "== time per op: L48 F256 inference (${WAFFLE_PROFILE_PREC:-fp16}, scans 000000-000005) and training steps 4-6 (B=4, strict)"
  w=$(placeholder_weights 48)
  {
    build-gpu/dist/waffle segment --weights $w --input .devdata/semantickitti/sequences/00 --output /tmp/pred48 \
      --device cuda --precision ${WAFFLE_PROFILE_PREC:-fp16} --label-map .devdata/semantic-kitti.yaml --profile-ops 2>&1 |
      sed -n '/time per op/,/timed total/p'
    build-gpu/dist/waffle train --config configs/WaffleAndRange-48-256__kitti.yaml --data .devdata/semantickitti \
      --train-seqs 00,07 --val-seqs none --label-map .devdata/semantic-kitti.yaml --batch-size 4 --max-steps 6 \
      --out /tmp/train-prof-$RANDOM --device cuda --no-progress --profile-ops ${WAFFLE_PROFILE_TRAIN_ARGS:-} 2>&1 | sed -n '/time per op/,/timed total/p'
  } 2>&1 | tee "$OUT/profile_ops.log"
fi
if [ -n "${WAFFLE_THREADS:-}" ]; then  # issue 7: forward time against threads, ours and PyTorch's
  echo "== CPU thread scaling, scan 00/000000, placeholder weights"
  scan=.devdata/semantickitti/sequences/00/velodyne/000000.bin
  for m in 12 48; do
    w=$(placeholder_weights $m)
    for t in $WAFFLE_THREADS; do
      echo "-- WaffleAndRange L$m F256, cpu, $t thread(s)"
      OMP_NUM_THREADS=$t build-gpu/dist/waffle segment --weights $w --input $scan --output /tmp/predcpu.label \
        --device cpu --label-map .devdata/semantic-kitti.yaml 2>&1 | grep -E "after voxels"
      # PyTorch beside ours for L12 only: its L48 on one thread alone takes minutes of device time
      [ $m = 12 ] && PYTHONUNBUFFERED=1 timeout 300 python3 tools/reference/bench_ref.py --scan $scan --device cpu \
        --threads $t --models war$m --runs 1 --warmup 1 2>&1 | grep -vE "^scan|^device"
    done
  done 2>&1 | tee "$OUT/threads.log"
fi
if [ -f "$OUT/bench.json" ]; then  # absent when WAFFLE_BENCH_FILTER=none
  echo "== summary"
  python3 tools/gpu/summarize.py "$OUT/bench.json" | tee "$OUT/summary.txt"
fi
