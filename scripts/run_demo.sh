#!/usr/bin/env bash
# The main job: set up, then segment the shipped real scan SemanticKITTI 00/000000 with the
# reduced WaffleAndRange model (L12 F256) and write demo/000000.label and demo/000000.png.
# Weights: configs/weights/WaffleAndRange-12-256__kitti-seq00.safetensors, trained by
# `waffle train` on the H100 on the 3 labelled scans of sequence 00 in ../shared/data (20 epochs,
# the authors' recipe; best validation mIoU 19.3 % on 07/000964; bench/RESULTS.md). Three scans
# make a small-data model: expect roads, cars and vegetation, not a benchmark result.
set -euo pipefail
cd "$(dirname "$0")/.."
scripts/setup.sh
scan=${1:-../shared/data/semantickitti/sequences/00/velodyne/000000.bin}
weights=${WAFFLE_WEIGHTS:-configs/weights/WaffleAndRange-12-256__kitti-seq00.safetensors}
mkdir -p demo
build/tools/waffle segment --weights "$weights" --input "$scan" --output demo/000000.label --png demo/000000.png
echo "demo: wrote demo/000000.label and demo/000000.png (weights $weights)"
