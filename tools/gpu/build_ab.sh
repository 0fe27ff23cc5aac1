#!/usr/bin/env bash
# Run ON the GPU machine: two builds side by side in one call, for a change that has no switch
# (a kernel's bookkeeping, say). Here: `cp build-gpu/dist.tar.xz build-gpu/dist-old.tar.xz`
# before the change, STAGE_DATA=kitti tools/gpu/stage.sh after it (the tree, two builds and all the
# scans pass the 64 MiB the tool carries); carry both tarballs and .devdata. (With the old build
# gone: `git worktree add /tmp/w-old REV && /tmp/w-old/tools/gpu/stage.sh`, then copy its
# build-gpu/dist.tar.xz here as build-gpu/dist-old.tar.xz.) Runs the
# new build's tests of the channel mixes (BUILD_AB_TESTS, a gtest filter), both builds'
# channel-mix benchmarks after the networks (BUILD_AB_BENCH, a regex; none skips; BUILD_AB_BENCH_TIMEOUT s
# a build, 45), the L48 networks alone on scan
# 00/000000-000005 alternated old, new, old, new (TF32 and fp16; their labels compared across
# the builds), and the PyTorch reference
# in the same call (BUILD_AB_TORCH=0 skips it). ~5 minutes.
set -uo pipefail
source "$(dirname "$0")/device_env.sh"
OLD=build-gpu/dist-old
rm -rf "$OLD" && mkdir -p "$OLD" && tar -C "$OLD" --strip-components=1 -xJf build-gpu/dist-old.tar.xz
nvidia-smi --query-gpu=name,driver_version,clocks.max.sm --format=csv,noheader; date -u +%T
tests=${BUILD_AB_TESTS:-ChannelMlpTf32.*:Fp16Trunk.ChannelMlp*:GatheredResidual.*}  # (no real scans needed)
echo "== new build's tests: $tests"
timeout ${BUILD_AB_TESTS_TIMEOUT:-150} $D/waffle_tests --gtest_filter="$tests" > "$OUT/tests.log" 2>&1; rc=$?; echo "exit $rc"
grep -E "^\[  (PASSED|FAILED|SKIPPED)|FAILED  \]|Failure|all scans" "$OUT/tests.log" | head -30
# A test that ran out its time may be a kernel that never returns: the networks would too (60 s
# each), so the call ends here with the last test that started.
if [ $rc = 124 ]; then grep "^\[ RUN" "$OUT/tests.log" | tail -1; echo "tests timed out: no networks run"; exit 1; fi
w=$(placeholder_weights 48)
seg=.devdata/semantickitti/sequences/00
# BUILD_AB_EXTRA: environments for more forms of the new build, '|' between them (switches' A/Bs),
# e.g. 'WAFFLE_TF32_SPLIT_RELOAD=0|WAFFLE_PDL=1'; their labels are compared too.
IFS='|' read -ra extras <<< "${BUILD_AB_EXTRA:-}"
forms="old new"; for i in "${!extras[@]}"; do forms="$forms extra$i"; done
# BUILD_AB_NETWORKS=0 skips the networks (a second call for the benchmarks, BUILD_AB_TESTS='-*').
for p in $([ "${BUILD_AB_NETWORKS:-1}" = 1 ] && echo tf32 fp16); do
  for b in $forms $forms; do
    dir=$D; [ $b = old ] && dir=$OLD
    env_=""; [ "${b#extra}" != "$b" ] && env_=${extras[${b#extra}]}
    echo "-- L48 $p, the network alone, $b build${env_:+ ($env_)}"
    rm -rf /tmp/p48_${p}_$b
    env $env_ timeout 60 $dir/waffle segment --weights $w --input $seg \
      --output /tmp/p48_${p}_$b --device cuda --precision $p --isolate-network 2>&1 | grep -E '^  (network|total)|rror'
  done
  # The same labels from both builds: a change meant to keep the bits keeps them.
  for b in ${forms#old }; do
    diff -rq /tmp/p48_${p}_old /tmp/p48_${p}_$b > /dev/null && echo "   $p labels: old and $b the same" ||
      echo "   $p labels: old and $b DIFFER"
  done
done
bench=${BUILD_AB_BENCH:-channel_mlp_last_(tf32|f16)_variant_cuda/.*(balanced:1/rows:58568|stagger:1/balanced:1)|gathered_channel_mlp_(tf32|f16)_cuda/proj:0/gather:1}
[ "$bench" = none ] || for b in old new; do
  dir=$D; [ $b = old ] && dir=$OLD
  LD_LIBRARY_PATH=$PWD/$dir/lib:$LD_LIBRARY_PATH timeout ${BUILD_AB_BENCH_TIMEOUT:-45} $dir/waffle_bench --benchmark_filter="$bench" \
    --benchmark_min_time=0.1 --benchmark_repetitions=3 --benchmark_report_aggregates_only=true \
    --benchmark_out="$OUT/bench_$b.json" --benchmark_out_format=json > "$OUT/bench_$b.log" 2>&1
  echo "== benchmarks, $b build: exit $?"; grep -E "median|rror" "$OUT/bench_$b.log" | cut -c1-110
done
if [ "${BUILD_AB_TORCH:-1}" = 1 ]; then
  date -u +%T; echo "== PyTorch reference, L48 (same GPU, same call)"
  PYTHONUNBUFFERED=1 timeout 120 python3 tools/reference/bench_ref.py --scan $seg/velodyne/000000.bin \
    --models war48 --runs 5 --warmup 2 > "$OUT/torch.log" 2>&1
  echo "exit $?"; tail -8 "$OUT/torch.log"
fi
date -u +%T
