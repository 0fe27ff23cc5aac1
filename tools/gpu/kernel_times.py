#!/usr/bin/env python3
"""Reads Nsight Compute's --csv output (one row a metric a launch) and prints,
per kernel name and grid, the calls, mean and total microseconds (gpu__time_duration.sum), and the mean of every other
metric asked for (e.g. DRAM, L2 and SM throughput in % of peak), largest total first
(the KERNEL_TOP largest, 25), then the sum over every launch."""
import collections
import csv
import os
import sys


def short_name(full):
    # "void ns::(anonymous namespace)::name_k<T>(args)" (ncu writes "<unnamed>" for the anonymous
    # namespace): the name without namespaces, templates or arguments
    name = full.replace("(anonymous namespace)::", "").replace("<unnamed>::", "").replace("void ", "")
    return name.split("(")[0].split("<")[0].split("::")[-1][-36:]


def to_us(value, unit):
    u = unit.lower()
    return value / 1000 if u.startswith("n") else value * 1000 if u.startswith("m") else value


def main(path):
    rows = [r for r in csv.reader(open(path)) if len(r) > 10]
    if len(rows) < 2:
        print("  (no kernels profiled)")
        return
    head = rows[0]
    col = {k: head.index(k) for k in ("ID", "Kernel Name", "Grid Size", "Metric Name", "Metric Unit", "Metric Value")}
    launches = collections.OrderedDict()  # ID -> (name, {metric: value})
    for r in rows[1:]:
        try:
            v = float(r[col["Metric Value"]].replace(",", ""))
        except ValueError:
            continue
        metric = r[col["Metric Name"]]
        if metric == "gpu__time_duration.sum":
            v = to_us(v, r[col["Metric Unit"]])
        grid = r[col["Grid Size"]].replace(" ", "").replace(",1)", ")")  # calls of one kernel told apart by grid
        entry = launches.setdefault(r[col["ID"]], (short_name(r[col["Kernel Name"]]) + " " + grid, {}))
        entry[1][metric] = v
    others = sorted({m for _, ms in launches.values() for m in ms} - {"gpu__time_duration.sum"})
    by_name = collections.defaultdict(list)
    for name, ms in launches.values():
        by_name[name].append(ms)
    labels = [m.split("__")[0] + "%" if "pct" in m else m[:10] for m in others]
    print(f"  {'kernel':48s} {'calls':>5s} {'mean us':>8s} {'total us':>9s} " + " ".join(f"{l:>7s}" for l in labels))
    total = lambda ms: sum(m.get("gpu__time_duration.sum", 0) for m in ms)
    top = int(os.environ.get("KERNEL_TOP", "25"))
    for name, ms in sorted(by_name.items(), key=lambda kv: -total(kv[1]))[:top]:
        mean = lambda k: sum(m.get(k, 0) for m in ms) / len(ms)
        print(f"  {name:48s} {len(ms):5d} {mean('gpu__time_duration.sum'):8.1f} {total(ms):9.1f} "
              + " ".join(f"{mean(k):7.1f}" for k in others))
    every = [ms for _, ms in launches.values()]
    print(f"  {'all ' + str(len(by_name)) + ' kernels':48s} {len(every):5d} {'':8s} {total(every):9.1f}")


if __name__ == "__main__":
    main(sys.argv[1])
