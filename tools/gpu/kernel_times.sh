#!/usr/bin/env bash
# Run ON the GPU machine after run_on_device.sh has unpacked the build: the time of each kernel a
# benchmark launches (Nsight Compute's gpu__time_duration, kernels serialized), grouped by name:
# calls, mean and total microseconds, largest total first. The first launches are the benchmark's
# warm-up and first iterations, so a kernel's mean is its time at that shape.
#   KERNEL_TIMES: benchmark filters, one per line; KERNEL_LAUNCHES: launches profiled (300).
set -uo pipefail
source "$(dirname "$0")/ncu_env.sh"
while read -r bench; do
  [ -z "$bench" ] && continue
  echo "== $bench"
  timeout 150 "$NCU" --csv --metrics gpu__time_duration.sum --launch-count "${KERNEL_LAUNCHES:-300}" \
    build-gpu/dist/waffle_bench --benchmark_filter="$bench" --benchmark_min_time=0.01 2>/dev/null > /tmp/kt.csv
  python3 - /tmp/kt.csv <<'PY'
import csv, sys, collections
rows = [r for r in csv.reader(open(sys.argv[1])) if len(r) > 10]
if not rows: print("  (no kernels profiled)"); sys.exit()
head = rows[0]; name_i = head.index("Kernel Name"); val_i = head.index("Metric Value"); unit_i = head.index("Metric Unit")
t = collections.defaultdict(list)
for r in rows[1:]:
    v = float(r[val_i].replace(",", "")); u = r[unit_i].lower()
    us = v / 1000 if u.startswith("n") else v * 1000 if u.startswith("m") else v / 1e3 if u in ("", "cycle") else v
    # "void ns::(anonymous namespace)::name_k<T>(args)" (ncu writes "<unnamed>" for the anonymous
    # namespace): the name without namespaces, templates or arguments
    name = r[name_i].replace("(anonymous namespace)::", "").replace("<unnamed>::", "").replace("void ", "")
    t[name.split("(")[0].split("<")[0].split("::")[-1][-60:]].append(us)
print(f"  {'kernel':60s} {'calls':>5s} {'mean us':>9s} {'total us':>10s}")
for k, v in sorted(t.items(), key=lambda kv: -sum(kv[1]))[:25]:
    print(f"  {k:60s} {len(v):5d} {sum(v)/len(v):9.1f} {sum(v):10.1f}")
PY
done <<< "${KERNEL_TIMES:-}"
