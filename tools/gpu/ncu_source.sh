#!/usr/bin/env bash
# Run ON the GPU machine after the build is unpacked: where in its code one kernel's warps wait --
# ncu's warp-state sampling per SASS instruction (the SourceCounters section): the samples' shares
# by kind of instruction and the 25 instructions with the most, for the first launch of kernel $1 (a
# regex) in the benchmarks $2 (a filter). A fused kernel's stalls by line say which wait
# (a slice's barrier, the products', the tile's loads, an epilogue's) holds its warpgroups.
set -uo pipefail
here=$(cd "$(dirname "$0")" && pwd)
source "$here/ncu_env.sh"
# (Only the CSV comes back in $OUT: the device tool returns a limited count of files.)
name="source_$(echo "$1" | tr -c 'a-zA-Z0-9_\n' _)"; rep="/tmp/$name"
timeout 120 "$NCU" --kernel-name "regex:$1" --launch-count 1 --section SourceCounters --section WarpStateStats \
  --import-source no -f -o "$rep" build-gpu/dist/waffle_bench --benchmark_filter="$2" --benchmark_min_time=0.01 \
  > "$rep.log" 2>&1 || { echo "  ncu failed:"; tail -5 "$rep.log"; exit 0; }
"$NCU" --import "$rep.ncu-rep" --page source --print-source sass --csv > "$OUT/$name.csv" 2> "$rep.err" ||
  { echo "  ncu --page source failed:"; tail -5 "$rep.err"; exit 0; }
python3 - "$OUT/$name.csv" <<'PY'
import csv, sys
rows = list(csv.reader(open(sys.argv[1])))
head = next((i for i, r in enumerate(rows) if any("Source" in c for c in r)), None)
if head is None: print("  no source table:", rows[:3]); sys.exit()
cols = rows[head]; body = [r for r in rows[head + 1:] if len(r) == len(cols)]
src = next(i for i, c in enumerate(cols) if "Source" in c)
samp = [i for i, c in enumerate(cols) if "Sampling" in c and "All" in c] or [i for i, c in enumerate(cols) if "Sampling" in c]
if not samp: print("  columns:", cols); sys.exit()
k = samp[0]
def num(v):
    try: return float(v.replace(",", ""))
    except ValueError: return 0.0
total = sum(num(r[k]) for r in body) or 1.0
print(f"  {len(body)} SASS instructions, {total:.0f} samples ({cols[k]})")
# By kind of instruction: the mbarrier waits (try-wait and its retry branch), the products'
# issue and waits, barriers, fences, memory, fp and integer work (session 22 read them by hand).
import re
kinds = {}
pending = set()  # the predicates of try-waits whose retry branch is still to come
for r in body:
    text = r[src].strip()
    guard = re.match(r"^@!?(U?P\w+)\s+", text)
    op = text[guard.end():].split(" ")[0] if guard else text.split(" ")[0]
    if op.startswith("SYNCS.PHASECHK"):
        kind = "mbarrier waits"
        m = re.search(r"TRYWAIT (U?P\w+),", text)
        if m: pending.add(m.group(1))
    elif op == "BRA" and guard and text.startswith("@!") and guard.group(1) in pending:
        kind = "mbarrier waits"; pending.discard(guard.group(1))
    elif op.startswith("WARPGROUP.DEPBAR"): kind = "products' waits"
    elif op.startswith("HGMMA"): kind = "products' issue"
    elif op.startswith("BAR.") or op in ("BSYNC", "BSSY", "WARPSYNC.ALL"): kind = "barriers, convergence"
    elif op.startswith(("FENCE", "MEMBAR")): kind = "fences"
    elif op.startswith(("LDS", "STS", "LDG", "STG", "UTMA", "SYNCS.ARRIVE")): kind = "memory, TMA, arrivals"
    elif op.startswith(("FADD", "FMUL", "FFMA", "FSETP", "FMNMX", "F2F", "HADD2", "HFMA2", "HMUL2")): kind = "fp arithmetic"
    else: kind = "integer, moves, branches"
    kinds[kind] = kinds.get(kind, 0) + num(r[k])
for kind, v in sorted(kinds.items(), key=lambda e: -e[1]):
    print(f"  {100 * v / total:5.1f} %  {kind}")
print("  the 25 instructions with the most samples:")
for r in sorted(body, key=lambda r: -num(r[k]))[:25]:
    addr = r[cols.index("Address")] if "Address" in cols else ""
    print(f"  {100 * num(r[k]) / total:5.1f} %  {addr:>6s}  {r[src][:90]}")
PY
