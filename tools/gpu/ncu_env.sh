# Sourced by the ncu scripts ON the GPU machine (after run_on_device.sh has unpacked the build):
# the repository root as the working folder, $OUT, the carried libraries and data, and $NCU (the
# script exits 0 with a line when the machine has no Nsight Compute).
cd "$(dirname "${BASH_SOURCE[0]}")/../.."
OUT=${OUT:-/tmp/waffle-out}; mkdir -p "$OUT"
export LD_LIBRARY_PATH=$PWD/build-gpu/dist/lib:${LD_LIBRARY_PATH:-} WAFFLE_SOURCE=$PWD WAFFLE_DATA=$PWD/.devdata
NCU=$(command -v ncu || ls /usr/local/cuda/bin/ncu /opt/nvidia/nsight-compute/*/ncu 2>/dev/null | head -1)
if [ -z "$NCU" ]; then echo "no ncu on this machine"; exit 0; fi
