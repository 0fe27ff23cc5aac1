# Defaults shared by the training comparisons (trajectory_parity.sh, learning_compare.sh), sourced
# from the repository root: the waffle binary, the SemanticKITTI root, the device, the Python with
# torch. Each may be set in the environment instead.
WAFFLE=${WAFFLE:-build-gpu/dist/waffle}
if [ -z "${DATA:-}" ]; then
  DATA=.devdata/semantickitti
  [ -d "$DATA" ] || DATA=../shared/data/semantickitti
fi
DEVICE=${DEVICE:-cuda}
PYTHON=${PYTHON:-python3}
