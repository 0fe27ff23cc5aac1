#!/usr/bin/env bash
# Run HERE (the machine without a GPU): builds the CUDA configuration into build-gpu/ and
# stages what the GPU machine needs into paths that travel with the device tool's `carry`:
#   build-gpu/dist.tar.xz  the test and benchmark programs, the waffle command, and the one shared
#                    library the GPU machine lacks (Debian Google Benchmark 1.7: libbenchmark.so.1debian),
#                    packed: the device tool carries at most 64 MiB with the tree
#   .devdata/        the real scans the CUDA tests and benchmarks read (a copy of ../shared/data;
#                    STAGE_DATA=kitti: only SemanticKITTI's, for tools/gpu/build_ab.sh's two builds)
# Then call the device tool with carry ["build-gpu/dist.tar.xz", ".devdata"] and the command
#   bash tools/gpu/run_on_device.sh
set -euo pipefail
cd "$(dirname "$0")/../.."
cmake -S . -B build-gpu -G Ninja -DCMAKE_BUILD_TYPE=Release -DWAFFLE_CUDA=ON -DWAFFLE_CPU_ARCH=x86-64-v3 >/dev/null
cmake --build build-gpu -j"$(nproc)"
rm -rf build-gpu/dist && mkdir -p build-gpu/dist/lib
cp build-gpu/tests/waffle_tests build-gpu/bench/waffle_bench build-gpu/dist/
[ -x build-gpu/tools/waffle ] && cp build-gpu/tools/waffle build-gpu/dist/
cp -L /usr/lib/x86_64-linux-gnu/libbenchmark.so.1debian build-gpu/dist/lib/
strip build-gpu/dist/waffle_* build-gpu/dist/waffle 2>/dev/null || true
tar -C build-gpu -cJf build-gpu/dist.tar.xz dist
data=../shared/data
rm -rf .devdata && mkdir -p .devdata
if [ "${STAGE_DATA:-all}" = kitti ]; then  # only the KITTI scans the networks' timings read (16 MB:
  cp -r "$data"/semantickitti "$data"/semantic-kitti.yaml .devdata/  # room to carry two builds)
  du -sh build-gpu/dist.tar.xz .devdata; exit 0
fi
cp -r "$data"/semantickitti "$data"/semantickitti_tiny "$data"/nuscenes_lidarseg "$data"/nuscenes_tiny \
      "$data"/nuscenes_mmdet3d_demo "$data"/semantic-kitti.yaml .devdata/
# Only the scans of KITTI object, RELLIS-3D and the Open3D .npy that the CUDA tests read (the
# device tool carries at most 64 MiB with the tree).
for f in kitti_object/training/velodyne_reduced/000008.bin kitti_object/training/velodyne/00000{0,1,2}.bin \
         rellis3d/example/000104.bin semantickitti_open3d_npy/kitti_01_points_000000.npy; do
  mkdir -p ".devdata/$(dirname $f)" && cp "$data/$f" ".devdata/$f"
done
du -sh build-gpu/dist.tar.xz .devdata
