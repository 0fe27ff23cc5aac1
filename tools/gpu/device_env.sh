# Sourced by the scripts that run ON the GPU machine: the repository root as the working folder,
# $OUT, the carried build unpacked (build-gpu/dist.tar.xz from tools/gpu/stage.sh, where it is
# newer than the unpacked one), its libraries and the carried data in the environment, and
# $D, the unpacked build.
cd "$(dirname "${BASH_SOURCE[0]}")/../.."
OUT=${OUT:-/tmp/waffle-out}; mkdir -p "$OUT"
if [ -f build-gpu/dist.tar.xz ] && [ build-gpu/dist.tar.xz -nt build-gpu/dist/waffle_tests ]; then
  rm -rf build-gpu/dist && tar -C build-gpu -xJf build-gpu/dist.tar.xz && touch build-gpu/dist/waffle_tests
fi
export WAFFLE_SOURCE=$PWD WAFFLE_DATA=$PWD/.devdata LD_LIBRARY_PATH=$PWD/build-gpu/dist/lib:${LD_LIBRARY_PATH:-}
D=build-gpu/dist
# placeholder_weights L: the L-layer KITTI model's placeholder weights made by $D at
# /tmp/wL.safetensors (each call: a warm machine's /tmp may hold another build's), its path.
placeholder_weights() {
  local w=/tmp/w$1.safetensors
  $D/waffle init --config configs/WaffleAndRange-$1-256__kitti.yaml -o $w > /dev/null && echo $w
}
