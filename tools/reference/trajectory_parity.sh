#!/usr/bin/env bash
# Trajectory parity (issue 5): STEPS AdamW steps of a small model (WaffleAndRange L4 F64, drop 0)
# on the real labeled scans of SEQS, from the same initial weights and the same data stream
# (no augmentation, first point per voxel, crop to the 20,000 points nearest the sensor, scans
# in order), with waffle and with the PyTorch reference; the loss curves must agree within 1%
# at every step (and the learning rates exactly).
# Run from anywhere; on the GPU machine after tools/gpu/stage.sh the defaults fit:
#   OUT=/tmp/waffle-out tools/reference/trajectory_parity.sh
# Environment: WAFFLE (binary, default build-gpu/dist/waffle), DATA (SemanticKITTI root,
# default .devdata/semantickitti, else ../shared/data/semantickitti), SEQS (00,07), STEPS (100),
# DEVICE (cuda), PYTHON (python3; here /usr/bin/python3 is the one with torch), TOL (0.01).
# CPU smoke run: DEVICE=cpu STEPS=3 WAFFLE=build/tools/waffle PYTHON=/usr/bin/python3 ...
set -euo pipefail
cd "$(dirname "$0")/../.."
OUT=${OUT:-/tmp/waffle-out}/trajectory
source tools/reference/run_defaults.sh
SEQS=${SEQS:-00,07}
STEPS=${STEPS:-100}
TOL=${TOL:-0.01}
CONFIG=tests/fixtures/train/trajectory_war_l4_f64.yaml
mkdir -p "$OUT"
rm -rf "$OUT/ours"

echo "== initial weights"
"$WAFFLE" init --config "$CONFIG" -o "$OUT/init.safetensors" --seed 1
echo "== waffle ($DEVICE)"
t0=$(date +%s.%N)
"$WAFFLE" train --config "$CONFIG" --data "$DATA" --train-seqs "$SEQS" --val-seqs none \
  --label-map configs/semantic-kitti.yaml --init "$OUT/init.safetensors" --max-steps "$STEPS" \
  --no-augment --deterministic-order --out "$OUT/ours" --device "$DEVICE" --no-progress
t1=$(date +%s.%N)
echo "== PyTorch reference ($DEVICE)"
PYTHONUNBUFFERED=1 "$PYTHON" tools/reference/train_ref.py trajectory --config "$CONFIG" \
  --init "$OUT/init.safetensors" --data "$DATA" --seqs "$SEQS" --steps "$STEPS" --device "$DEVICE" \
  --out "$OUT/ref.csv" | tail -3
t2=$(date +%s.%N)
echo "== wall clock: waffle $(awk "BEGIN{printf \"%.1f\", $t1 - $t0}") s, PyTorch $(awk "BEGIN{printf \"%.1f\", $t2 - $t1}") s (incl. pre-processing)"
echo "== compare"
"$PYTHON" tools/reference/train_ref.py compare "$OUT/ours/metrics.csv" "$OUT/ref.csv" --tol "$TOL"
