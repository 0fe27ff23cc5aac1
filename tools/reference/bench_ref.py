#!/usr/bin/python3
"""Benchmark of the PyTorch reference (the baseline our engine is held against; BASELINES.md).

Inference: eval mode, BatchNorm/LayerScale folded, batch 1, the whole pre-processed scan; modes
  fp32        TF32 convolutions on (PyTorch's default: cudnn.allow_tf32 = True)
  fp32_strict TF32 off (cudnn and matmul)
  fp16        torch.autocast float16 (TF32 default for what stays fp32)
  compiled_fp32 / compiled_fp16   the same through torch.compile (--compile)
Training (--train): forward + CE + Lovasz-softmax + backward + AdamW on 20,000-point crops
(nearest to random points, seeded), batch sizes --batches, fp32 and (CUDA) fp16 AMP.
Timing: CUDA events (perf_counter on CPU), median of --runs after --warmup; peak memory from
torch.cuda.max_memory_allocated (CPU: process max RSS). Prints a table, writes --json.
  GPU: python bench_ref.py --scan .../00/velodyne/000000.bin [--compile] [--train] --json out.json
  CPU smoke test: /usr/bin/python3 bench_ref.py --scan ... --device cpu --depth 1 --channels 32 \
      --runs 3 --warmup 1 --train --train-points 2000
Pre-processing (voxelize, crop, cells, kNN) runs once on the CPU and is not timed.
"""
import argparse
import contextlib
import json
import os
import resource
import statistics
import sys
import time

import numpy as np
import torch
import yaml

HERE = os.path.dirname(os.path.abspath(__file__))
REPO = os.path.dirname(os.path.dirname(HERE))
sys.path.insert(0, HERE)
import losses_ref  # noqa: E402
import preprocess_ref as pre  # noqa: E402
import waffle_ref as wr  # noqa: E402

MODELS = {  # name -> (config file, depth override)
    "war48": ("WaffleAndRange-48-256__kitti.yaml", None),
    "war12": ("WaffleAndRange-12-256__kitti.yaml", None),
    "wi48": ("WaffleIron-48-256__kitti.yaml", None),
    "wi12": ("WaffleIron-48-256__kitti.yaml", 12),
}


def set_tf32(on):
    """on: PyTorch's default (TF32 in cuDNN convolutions, not in matmul); off: strict fp32."""
    torch.backends.cudnn.allow_tf32 = bool(on)
    torch.backends.cuda.matmul.allow_tf32 = False


def restore_defaults():
    torch.backends.cudnn.allow_tf32 = True      # PyTorch defaults
    torch.backends.cuda.matmul.allow_tf32 = False


def sync(dev):
    if dev.type == "cuda":
        torch.cuda.synchronize(dev)


def reset_peak(dev):
    if dev.type == "cuda":
        torch.cuda.empty_cache()
        torch.cuda.reset_peak_memory_stats(dev)


def peak_bytes(dev):
    if dev.type == "cuda":
        return int(torch.cuda.max_memory_allocated(dev))
    return int(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss) * 1024  # Linux: KiB


def time_fn(fn, dev, warmup, runs):
    for _ in range(warmup):
        fn()
    sync(dev)
    times = []
    for _ in range(runs):
        if dev.type == "cuda":
            e0, e1 = torch.cuda.Event(enable_timing=True), torch.cuda.Event(enable_timing=True)
            e0.record()
            fn()
            e1.record()
            e1.synchronize()
            times.append(e0.elapsed_time(e1))
        else:
            t0 = time.perf_counter()
            fn()
            times.append((time.perf_counter() - t0) * 1e3)
    return statistics.median(times), min(times)


def autocast(dev, enabled):
    if not enabled:
        return contextlib.nullcontext()
    return torch.autocast(device_type=dev.type, dtype=torch.float16)


def grad_scaler(dev, enabled):
    amp = getattr(torch, "amp", None)
    if amp is not None and hasattr(amp, "GradScaler"):
        try:
            return amp.GradScaler(dev.type, enabled=enabled)
        except TypeError:
            pass
    return torch.cuda.amp.GradScaler(enabled=enabled)


def load_labels(scan, n_points, label_yaml, rng, nb_class):
    """SemanticKITTI labels (SPEC 5) next to the scan, else seeded random ones."""
    path = scan.replace("/velodyne/", "/labels/")[:-4] + ".label"
    if os.path.exists(path) and label_yaml and os.path.exists(label_yaml):
        with open(label_yaml) as f:
            lmap = yaml.safe_load(f)["learning_map"]
        lut = np.zeros(max(lmap) + 1, dtype=np.int64)
        for k, v in lmap.items():
            lut[k] = v
        raw = np.fromfile(path, dtype="<u4") & 0xFFFF
        lab = lut[np.minimum(raw, len(lut) - 1)] - 1
        lab[lab < 0] = 255
        return lab, path
    return rng.integers(0, nb_class, n_points).astype(np.int64), "random"


def model_config(name, args):
    fname, depth = MODELS[name]
    cfg = wr.load_config(os.path.join(args.configs, fname))
    if depth is not None:
        cfg.depth = depth
    if args.depth is not None:
        cfg.depth = args.depth
    if args.channels is not None:
        cfg.channels = args.channels
    arch = "WaffleAndRange" if cfg.arch == "waffleandrange" else "WaffleIron"
    return cfg, f"{arch} L{cfg.depth} F{cfg.channels}"


def to_dev(batch, dev):
    return (torch.from_numpy(batch["feats"]).to(dev), torch.from_numpy(batch["cells"]).to(dev),
            torch.from_numpy(batch["occupied"]).to(dev),
            torch.from_numpy(batch["neighbors"]).to(dev))


def bench_inference(cfg, label, full, dev, args, results):
    torch.manual_seed(0)
    model = wr.build_model(cfg).eval()
    folded = wr.fold_model(model).to(dev).eval()
    folded.waffleiron.check_inputs = False
    sample = dict(full, cells=pre.compute_cells(full["xyz"], pre.scene_params(config=cfg)))
    inputs = to_dev(pre.collate([sample]), dev)
    modes = [("fp32", True, False, False)]
    if dev.type == "cuda":
        modes += [("fp32_strict", False, False, False), ("fp16", True, True, False)]
        if args.compile:
            if hasattr(torch, "compile"):
                modes += [("compiled_fp32", True, False, True), ("compiled_fp16", True, True, True)]
            else:
                print(f"torch {torch.__version__} has no torch.compile: compiled modes skipped")
    compiled = None
    for mode, tf32, half, comp in modes:
        set_tf32(tf32)
        net = folded
        if comp:
            compiled = compiled or torch.compile(folded)
            net = compiled

        def fwd():
            with torch.no_grad(), autocast(dev, half):
                return net(*inputs)
        reset_peak(dev)
        med, best = time_fn(fwd, dev, args.warmup, args.runs)
        rec = {"model": label, "kind": "forward", "mode": mode, "batch": 1,
               "points": int(inputs[0].shape[-1]), "median_ms": med, "min_ms": best,
               "peak_bytes": peak_bytes(dev)}
        results.append(rec)
        print_row(rec)
    restore_defaults()
    del folded, compiled, model
    if dev.type == "cuda":
        torch.cuda.empty_cache()


def bench_train(cfg, label, full, labels, dev, args, results):
    rng = np.random.default_rng(1234)
    params = pre.scene_params(config=cfg)
    lovasz = float(cfg.raw.get("loss", {}).get("lovasz", 1.0))
    for bsz in args.batches:
        crops, labs = [], []
        for _ in range(bsz):
            center = full["xyz"][int(rng.integers(len(full["xyz"])))]
            idx = pre.nearest_crop(full["xyz"], center, min(args.train_points, len(full["xyz"])))
            s = pre.subset(full, idx, params)
            s["cells"] = pre.compute_cells(s["xyz"], params)
            crops.append(s)
            labs.append(labels[s["kept"]])
        batch = pre.collate(crops)
        inputs = to_dev(batch, dev)
        valid = torch.from_numpy(batch["occupied"] > 0).to(dev)
        target = torch.from_numpy(np.concatenate(labs)).to(dev)
        for amp in ([False, True] if dev.type == "cuda" else [False]):
            torch.manual_seed(0)
            model = wr.build_model(cfg).to(dev).train()
            model.waffleiron.check_inputs = False
            optim_cfg = cfg.raw.get("optim", {})
            opt = torch.optim.AdamW(model.parameters(), lr=float(optim_cfg.get("lr", 1e-3)),
                                    weight_decay=float(optim_cfg.get("weight_decay", 3e-3)))
            scaler = grad_scaler(dev, amp)

            def step():
                opt.zero_grad(set_to_none=True)
                with autocast(dev, amp):
                    out = model(*inputs)
                logits = out.permute(0, 2, 1)[valid]      # [P, C], real points only
                loss = losses_ref.seg_loss(logits, target, lovasz)
                scaler.scale(loss).backward()
                scaler.step(opt)
                scaler.update()
            reset_peak(dev)
            med, best = time_fn(step, dev, args.warmup, args.runs)
            rec = {"model": label, "kind": "train_step", "mode": "fp16_amp" if amp else "fp32",
                   "batch": bsz, "points": int(valid.sum()), "median_ms": med, "min_ms": best,
                   "peak_bytes": peak_bytes(dev)}
            results.append(rec)
            print_row(rec)
            del model, opt
            if dev.type == "cuda":
                torch.cuda.empty_cache()


def print_row(r):
    print(f"{r['model']:<26} {r['kind']:<10} {r['mode']:<14} B={r['batch']:<2} "
          f"N={r['points']:<7} median {r['median_ms']:9.2f} ms  min {r['min_ms']:9.2f} ms  "
          f"peak {r['peak_bytes'] / 1e9:6.2f} GB", flush=True)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--scan", required=True, help="SemanticKITTI .bin, e.g. 00/velodyne/000000")
    ap.add_argument("--device", default="cuda")
    ap.add_argument("--models", default="war48,war12,wi48,wi12")
    ap.add_argument("--configs", default=os.path.join(REPO, "configs"))
    ap.add_argument("--depth", type=int, help="override L (e.g. 1 for a CPU smoke test)")
    ap.add_argument("--channels", type=int, help="override F")
    ap.add_argument("--runs", type=int, default=20)
    ap.add_argument("--warmup", type=int, default=5)
    ap.add_argument("--compile", action="store_true")
    ap.add_argument("--train", action="store_true")
    ap.add_argument("--no-forward", action="store_true", help="skip the inference benchmark")
    ap.add_argument("--batches", type=int, nargs="+", default=[1, 4])
    ap.add_argument("--train-points", type=int, default=20000)
    ap.add_argument("--label-yaml", default=None, help="semantic-kitti.yaml (default: searched "
                    "upwards from the scan)")
    ap.add_argument("--threads", type=int, help="torch CPU threads")
    ap.add_argument("--json", default=None)
    a = ap.parse_args(argv)
    if a.threads:
        torch.set_num_threads(a.threads)
    dev = torch.device(a.device)
    if dev.type == "cuda" and not torch.cuda.is_available():
        ap.error("CUDA is not available here; use --device cpu")
    if a.label_yaml is None:
        d = os.path.dirname(os.path.abspath(a.scan))
        while d != "/" and not os.path.exists(os.path.join(d, "semantic-kitti.yaml")):
            d = os.path.dirname(d)
        a.label_yaml = os.path.join(d, "semantic-kitti.yaml")
    t0 = time.perf_counter()
    points = pre.load_scan(a.scan, "kitti_bin")
    base = pre.scene_params("semantickitti")
    full = pre.preprocess(points, base, with_knn=True, with_upsample=False)
    print(f"scan {a.scan}: {len(points)} points -> {len(full['xyz'])} after voxels + crop; "
          f"pre-processing (numpy + cKDTree, untimed) {time.perf_counter() - t0:.2f} s")
    labels, label_src = load_labels(a.scan, len(points), a.label_yaml,
                                    np.random.default_rng(7), 19)
    device_name = torch.cuda.get_device_name(dev) if dev.type == "cuda" else "cpu"
    print(f"device {device_name}, torch {torch.__version__}, labels: {label_src}")
    results = []
    for name in a.models.split(","):
        cfg, label = model_config(name, a)
        if not a.no_forward:
            bench_inference(cfg, label, full, dev, a, results)
        if a.train:
            bench_train(cfg, label, full, labels, dev, a, results)
    if a.json:
        with open(a.json, "w") as f:
            json.dump({"device": device_name, "torch": torch.__version__, "scan": a.scan,
                       "points": len(full["xyz"]), "runs": a.runs, "warmup": a.warmup,
                       "results": results}, f, indent=1)
        print(f"wrote {a.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
