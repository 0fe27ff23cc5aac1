#!/usr/bin/env bash
# The learning comparison of issue 5: the same recipe (the config's augmentations, crops,
# DropPath, AdamW, warm-up + cosine over EPOCHS epochs) trained by waffle and by the PyTorch
# reference on the labeled scans of TRAIN_SEQS, validated on VAL_SEQS (whole scans, predictions
# up-sampled to every point); prints both final mIoUs and wall-clock times.
# On the GPU machine after tools/gpu/stage.sh:  OUT=/tmp/waffle-out tools/reference/learning_compare.sh
# Environment: CONFIG (configs/WaffleAndRange-12-256__kitti.yaml), EPOCHS (the config's max_epoch
# when empty), TRAIN_SEQS (00), VAL_SEQS (07), SEED (0), WAFFLE, DATA, DEVICE, PYTHON as in
# trajectory_parity.sh. The two runs draw different random numbers: compare the mIoUs, not the curves.
set -euo pipefail
cd "$(dirname "$0")/../.."
OUT=${OUT:-/tmp/waffle-out}/learning
source tools/reference/run_defaults.sh
CONFIG=${CONFIG:-configs/WaffleAndRange-12-256__kitti.yaml}
TRAIN_SEQS=${TRAIN_SEQS:-00}
VAL_SEQS=${VAL_SEQS:-07}
SEED=${SEED:-0}
EPOCHS_ARG=()
[ -n "${EPOCHS:-}" ] && EPOCHS_ARG=(--epochs "$EPOCHS")
mkdir -p "$OUT"
rm -rf "$OUT/ours" "$OUT/ref"

t0=$(date +%s.%N)
"$WAFFLE" train --config "$CONFIG" --data "$DATA" --train-seqs "$TRAIN_SEQS" --val-seqs "$VAL_SEQS" \
  --label-map configs/semantic-kitti.yaml --out "$OUT/ours" --device "$DEVICE" --seed "$SEED" \
  --no-progress "${EPOCHS_ARG[@]}" | tail -6
t1=$(date +%s.%N)
PYTHONUNBUFFERED=1 "$PYTHON" tools/reference/train_ref.py recipe --config "$CONFIG" --data "$DATA" \
  --train-seqs "$TRAIN_SEQS" --val-seqs "$VAL_SEQS" --device "$DEVICE" --seed "$SEED" --out "$OUT/ref" \
  "${EPOCHS_ARG[@]}" | tail -3
t2=$(date +%s.%N)
echo "== waffle:  final val mIoU $(tail -1 "$OUT/ours/val_iou.csv" | cut -d, -f3) %, $(awk "BEGIN{printf \"%.1f\", $t1 - $t0}") s"
echo "== PyTorch: final val mIoU $(tail -1 "$OUT/ref/metrics.csv" | cut -d, -f4) %, $(awk "BEGIN{printf \"%.1f\", $t2 - $t1}") s"
