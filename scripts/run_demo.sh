#!/usr/bin/env bash
# The main job: set up, then segment the shipped real scan SemanticKITTI 00/000000 with the
# reduced WaffleAndRange model (L12 F256) and write demo/000000.label and demo/000000.png.
# The weights are PLACEHOLDERS (seeded random initialisation) until trained weights ship, so
# the picture shows the pipeline working, not a useful segmentation.
set -euo pipefail
cd "$(dirname "$0")/.."
scripts/setup.sh
scan=${1:-../shared/data/semantickitti/sequences/00/velodyne/000000.bin}
mkdir -p demo
weights=demo/placeholder-WaffleAndRange-12-256.safetensors
[ -f "$weights" ] || build/tools/waffle init --config configs/WaffleAndRange-12-256__kitti.yaml -o "$weights" --seed 0
build/tools/waffle segment --weights "$weights" --input "$scan" --output demo/000000.label --png demo/000000.png
echo "demo: wrote demo/000000.label and demo/000000.png (placeholder weights)"
