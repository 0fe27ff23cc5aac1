#!/usr/bin/env bash
# Run ON the GPU machine (after tools/gpu/stage.sh here; carry build-gpu/dist.tar.xz): where the
# channel-mix kernels' warpgroups wait, by SASS instruction (ncu_source.sh), at the model's
# shape, TF32 (balanced, split reload) and fp16 (staggered), then the TF32 kernel's own time
# at 2 and 4 whole rounds of tiles (ncu_durations.sh): its per-round cost and intercept without
# the op's host work. ~3 minutes.
set -uo pipefail
here=$(cd "$(dirname "$0")" && pwd)
source "$here/device_env.sh"
echo "== TF32 channel mix, samples by instruction"
bash "$here/ncu_source.sh" channel_mlp_tf32_wgmma_k 'channel_mlp_last_tf32_variant.*split:1/balanced:1/rows:58568'
echo "== fp16 channel mix, samples by instruction"
bash "$here/ncu_source.sh" channel_mlp_wgmma_k 'channel_mlp_last_f16_variant.*cluster:1/stagger:1/balanced:0'
for r in 33792 67584; do
  echo "== TF32 channel mix alone, $r rows"
  bash "$here/ncu_durations.sh" channel_mlp_tf32_wgmma_k "channel_mlp_last_rows_cuda/f16:0/rows:$r/" 3
done
