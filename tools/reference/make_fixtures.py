#!/usr/bin/python3
"""Regenerate waffle's reference fixtures (deterministic: running it twice gives identical bytes).

  /usr/bin/python3 tools/reference/make_fixtures.py [--data /work/shared/data] [--only tsv|model]

Writes
  tests/fixtures/preprocess/reference.tsv   one row per real SemanticKITTI / nuScenes scan
                                            (columns: /work/notes/preprocess_numerics.md)
  tests/fixtures/model/<case>.weights.safetensors   random weights + non-trivial BN statistics
  tests/fixtures/model/<case>.yaml                  the case's config, authors' format
  tests/fixtures/model/<case>.io.safetensors        inputs and eval-mode logits on a real crop
--large DIR writes war_l48_f256 (the whole scan, L48 F256) for the one-off check on the GPU.
Cases: war_l8_f64 (WaffleAndRange L8 F64), wi_l8_f64 (WaffleIron L8 F64), wi_l4_f32_ln
(WaffleIron L4 F32, LayerNorm), and war_l8_f64_b2 (batch of two crops, weights of war_l8_f64).
Model work runs on one CPU thread in strict fp32 so the bytes do not depend on the machine's
thread count.
"""
import argparse
import glob
import os
import sys

import numpy as np
import torch

HERE = os.path.dirname(os.path.abspath(__file__))
REPO = os.path.dirname(os.path.dirname(HERE))
sys.path.insert(0, HERE)
import preprocess_ref as pre  # noqa: E402
import safetensors_io as st  # noqa: E402
import waffle_ref as wr  # noqa: E402

SCAN_00 = "semantickitti/sequences/00/velodyne/000000.bin"
CROP_POINTS = 3000
BATCH_POINTS = (1200, 700)


# ----------------------------------------------------------------------------------------------
# Pre-processing table
# ----------------------------------------------------------------------------------------------
def list_scans(data):
    """(relative path, format, dataset) of every real scan the table covers, in a fixed order."""
    kitti = ["semantickitti/sequences/*/velodyne/*.bin",
             "semantickitti_tiny/sequences/*/velodyne/*.bin",
             "kitti_object/training/velodyne*/*.bin"]
    nusc = ["nuscenes_lidarseg/data/*/points.bin",
            "nuscenes_tiny/samples/LIDAR_TOP/*.pcd.bin",
            "nuscenes_mmdet3d_demo/samples/LIDAR_TOP/*.pcd.bin"]
    out = []
    for patterns, fmt, ds in ((kitti, "kitti_bin", "semantickitti"),
                              (nusc, "nuscenes_bin", "nuscenes")):
        for pat in patterns:
            for p in sorted(glob.glob(os.path.join(data, pat))):
                out.append((os.path.relpath(p, data), fmt, ds))
    return out


def make_tsv(data, path):
    rows = ["\t".join(pre.TSV_HEADER)]
    for rel, fmt, ds in list_scans(data):
        rows.append("\t".join(pre.tsv_row(os.path.join(data, rel), rel, fmt, ds)))
        print("  " + rows[-1], flush=True)
    with open(path, "w") as f:
        f.write("\n".join(rows) + "\n")
    return len(rows) - 1


# ----------------------------------------------------------------------------------------------
# Model cases
# ----------------------------------------------------------------------------------------------
CASES = {
    "war_l8_f64": {"arch": "waffleandrange", "F": 64, "L": 8, "ln": False, "seed": 101},
    "wi_l8_f64": {"arch": "waffleiron", "F": 64, "L": 8, "ln": False, "seed": 202},
    "wi_l4_f32_ln": {"arch": "waffleiron", "F": 32, "L": 4, "ln": True, "seed": 303},
}


def case_yaml(name, arch, channels, depth, layer_norm):
    """Authors'-format config text (SemanticKITTI box and grids, 19 classes)."""
    war = arch == "waffleandrange"
    fov = ("    - [-50, -50, -3, 100000]\n    - [50, 50, 2, 1000000]\n" if war else
           "    - [-50, -50, -3]\n    - [50, 50, 2]\n")
    dims = "    - 3\n    - 2\n    - 1\n" + ("    - 0\n" if war else "")
    grids = ("    - [250, 250]\n    - [250,  12]\n    - [250,  12]\n" +
             ("    - [64, 1024]\n" if war else ""))
    ln = ("  layer_norm: true  # waffle extension: LayerNorm over channels in the backbone\n"
          if layer_norm else "")
    head = ("WaffleAndRange (head classif(tokens + local))" if war else
            "WaffleIron (head classif(tokens))")
    return (f"# Test fixture {name}: {head}, L{depth} F{channels}, SemanticKITTI.\n"
            f"# Written by tools/reference/make_fixtures.py; authors' key layout (SPEC 4).\n"
            f"waffleiron:\n  nb_channels: {channels}\n  depth: {depth}\n  fov_xyz:\n{fov}"
            f"  dim_proj:\n{dims}  grids_size:\n{grids}  drop: 0.2\n{ln}\n"
            "classif:\n  nb_class: 19\n\n"
            "embedding:\n  input_feat:\n    - \"intensity\"\n    - \"xyz\"\n    - \"radius\"\n"
            "  size_input: 5\n  neighbors: 16\n  voxel_size: 0.1\n\n"
            f"dataloader:\n  batch_size: {1 if war else 4}\n  num_workers: 5\n"
            "  max_points: 20000\n\n"
            "augmentations:\n  rotation:\n    - [2, 6]\n  flip_xy: null\n  scale:\n"
            "    - [4, 5, 6, 7]\n    - 0.1\n  instance_cutmix: False\n\n"
            "loss:\n  lovasz: 1.0\n\n"
            f"optim:\n  lr: {'.002' if war else '.001'}\n  weight_decay: 0.003\n\n"
            "scheduler:\n  min_lr: 0.00001\n  max_epoch: 45\n  epoch_warmup: 4\n")


def to_torch(batch):
    return (torch.from_numpy(batch["feats"]), torch.from_numpy(batch["cells"]),
            torch.from_numpy(batch["occupied"]), torch.from_numpy(batch["neighbors"]))


@torch.no_grad()
def randomize(model, inputs, seed):
    """Random weights, then BatchNorm running stats from a train-mode pass on `inputs`
    (realistic scales), perturbed so that eval mode differs from batch statistics."""
    g = torch.Generator().manual_seed(seed)

    def uniform(shape, lo, hi):
        return lo + (hi - lo) * torch.rand(shape, generator=g)

    for name, m in model.named_modules():
        if isinstance(m, (torch.nn.modules.batchnorm._BatchNorm, torch.nn.LayerNorm)):
            m.weight.copy_(uniform(m.weight.shape, 0.5, 1.5))
            m.bias.copy_(0.2 * torch.randn(m.bias.shape, generator=g))
        elif isinstance(m, (torch.nn.Conv1d, torch.nn.Conv2d)):
            if name.endswith("scale"):  # LayerScale: signed, moderate
                w = m.weight
                sign = torch.where(torch.rand(w.shape, generator=g) < 0.5, -1.0, 1.0)
                w.copy_(sign * uniform(w.shape, 0.05, 0.5))
                continue
            # uniform(-b, b), b = 1 / sqrt(fan_in): the range of PyTorch's default bias init
            b = 1.0 / np.sqrt(m.weight.shape[1] * int(np.prod(m.weight.shape[2:])))
            m.weight.copy_(uniform(m.weight.shape, -b, b))
            if m.bias is not None:
                m.bias.copy_(uniform(m.bias.shape, -b, b))
    bns = [m for m in model.modules() if isinstance(m, torch.nn.modules.batchnorm._BatchNorm)]
    for m in bns:
        m.reset_running_stats()
        m.momentum = None  # cumulative average over the calibration pass
    model.train()
    for m in model.modules():
        if isinstance(m, wr.DropPath):
            m.eval()
    model(*inputs)
    for m in bns:
        std = torch.sqrt(m.running_var)
        m.running_mean.add_(0.2 * std * torch.randn(m.running_mean.shape, generator=g))
        m.running_var.mul_(uniform(m.running_var.shape, 0.6, 1.6))
        m.num_batches_tracked.fill_(int(torch.randint(100, 100000, (1,), generator=g)))
        m.momentum = 0.1
    model.eval()


def crop_sample(full, params, rng, count):
    center = full["xyz"][int(rng.integers(len(full["xyz"])))]
    idx = pre.nearest_crop(full["xyz"], center, count)
    return pre.subset(full, idx, params), center


def io_tensors(batch, logits, folded, sources):
    return {
        "feats": batch["feats"].astype(np.float32),
        "cells": batch["cells"].astype(np.int32),
        "occupied": batch["occupied"].astype(np.float32),
        "neighbors": batch["neighbors"].astype(np.int32),
        "logits": logits.numpy().astype(np.float32),
        "logits_folded": folded.numpy().astype(np.float32),
        "source_index": sources.astype(np.int32),
    }


def source_rows(samples, nmax):
    out = np.full((len(samples), nmax), -1, dtype=np.int64)
    for i, s in enumerate(samples):
        out[i, :len(s["kept"])] = s["kept"]
    return out


def make_models(data, outdir):
    torch.set_num_threads(1)
    torch.use_deterministic_algorithms(True)
    points = pre.load_scan(os.path.join(data, SCAN_00), "kitti_bin")
    params = pre.scene_params("semantickitti")
    full = pre.preprocess(points, params, with_knn=False, with_upsample=False)
    written = []
    for name, c in CASES.items():
        text = case_yaml(name, c["arch"], c["F"], c["L"], c["ln"])
        cfg = wr.parse_config(text)
        assert cfg.arch == c["arch"] and cfg.layer_norm == c["ln"]
        case_params = pre.scene_params(config=cfg)
        rng = np.random.default_rng(c["seed"])
        sample, center = crop_sample(full, params, rng, CROP_POINTS)
        sample["cells"] = pre.compute_cells(sample["xyz"], case_params)
        batch = pre.collate([sample])
        inputs = to_torch(batch)
        torch.manual_seed(c["seed"])
        model = wr.build_model(cfg)
        randomize(model, inputs, c["seed"])
        with torch.no_grad():
            logits = model(*inputs)
        folded, err = wr.check_folding(model, inputs)
        # Round trip through our safetensors writer must give the same logits bit for bit.
        wpath = os.path.join(outdir, f"{name}.weights.safetensors")
        st.write_weights(wpath, model.state_dict(), text)
        tensors, meta = st.read(wpath)
        assert meta["config"] == text and meta["format"] == st.FORMAT_WEIGHTS
        m2 = wr.build_model(wr.parse_config(meta["config"]))
        m2.load_state_dict({k: torch.from_numpy(v) for k, v in tensors.items()})
        with torch.no_grad():
            assert torch.equal(m2.eval()(*inputs), logits), "weights round trip changed logits"
        with open(os.path.join(outdir, f"{name}.yaml"), "w") as f:
            f.write(text)
        meta_io = {"format": "waffle-io-1", "case": name, "scan": SCAN_00,
                   "crop_center": " ".join("%.9g" % v for v in center),
                   "points": str(CROP_POINTS), "fold_max_rel_err": "%.3g" % err,
                   "torch": torch.__version__}
        st.write(os.path.join(outdir, f"{name}.io.safetensors"),
                 io_tensors(batch, logits, folded, source_rows([sample], CROP_POINTS)), meta_io)
        print(f"  {name}: {wr.count_parameters(model)} parameters, |logits| max "
              f"{float(logits.abs().max()):.3f}, fold rel err {err:.2e}, "
              f"eval-vs-train differ {train_eval_gap(model, inputs):.3f}", flush=True)
        written.append(name)
        if name == "war_l8_f64":
            written.append(make_batch_case(full, params, cfg, model, outdir))
    return written


@torch.no_grad()
def train_eval_gap(model, inputs):
    """Relative difference of train-mode (batch statistics, no DropPath) and eval-mode logits."""
    ev = model.eval()(*inputs)
    model.train()
    for m in model.modules():
        if isinstance(m, wr.DropPath):
            m.eval()
    bns = [m for m in model.modules() if isinstance(m, torch.nn.modules.batchnorm._BatchNorm)]
    saved = [(m.running_mean.clone(), m.running_var.clone(), m.num_batches_tracked.clone())
             for m in bns]
    tr = model(*inputs)
    for m, (a, b, n) in zip(bns, saved):
        m.running_mean.copy_(a), m.running_var.copy_(b), m.num_batches_tracked.copy_(n)
    model.eval()
    return float((tr - ev).abs().max() / ev.abs().max())


def make_batch_case(full, params, cfg, model, outdir):
    """Two crops of different sizes around different centres, zero-padded (SPEC 2.7)."""
    name = "war_l8_f64_b2"
    rng = np.random.default_rng(404)
    samples, centers = [], []
    case_params = pre.scene_params(config=cfg)
    for count in BATCH_POINTS:
        s, c = crop_sample(full, params, rng, count)
        s["cells"] = pre.compute_cells(s["xyz"], case_params)
        samples.append(s)
        centers.append(c)
    batch = pre.collate(samples)
    inputs = to_torch(batch)
    with torch.no_grad():
        logits = model.eval()(*inputs)
    folded, err = wr.check_folding(model, inputs)
    # Eval mode is per point, so each sample's valid columns must match a batch-of-one run.
    for i, s in enumerate(samples):
        with torch.no_grad():
            one = model(*to_torch(pre.collate([s])))
        n = len(s["xyz"])
        gap = float((one[0] - logits[i, :, :n]).abs().max() / one.abs().max())
        assert gap < 1e-5, f"batch case: sample {i} differs from its batch-of-one run by {gap}"
    meta_io = {"format": "waffle-io-1", "case": name, "weights": "war_l8_f64", "scan": SCAN_00,
               "crop_center": ";".join(" ".join("%.9g" % v for v in c) for c in centers),
               "points": " ".join(str(n) for n in BATCH_POINTS),
               "fold_max_rel_err": "%.3g" % err, "torch": torch.__version__}
    st.write(os.path.join(outdir, f"{name}.io.safetensors"),
             io_tensors(batch, logits, folded, source_rows(samples, max(BATCH_POINTS))), meta_io)
    print(f"  {name}: batch {BATCH_POINTS}, fold rel err {err:.2e}", flush=True)
    return name


def make_large(data, outdir, device):
    """war_l48_f256 on the whole scan 00/000000 (58,568 points), for the one L48 F256 check on
    the GPU machine (too large to commit): strict fp32 (no TF32). Weights and the BatchNorm
    calibration pass on the CPU (as for the small cases), logits on `device`."""
    torch.backends.cudnn.allow_tf32 = False
    torch.backends.cuda.matmul.allow_tf32 = False
    name, seed = "war_l48_f256", 505
    points = pre.load_scan(os.path.join(data, SCAN_00), "kitti_bin")
    text = case_yaml(name, "waffleandrange", 256, 48, False)
    cfg = wr.parse_config(text)
    params = pre.scene_params(config=cfg)
    full = pre.preprocess(points, params, with_knn=True, with_upsample=False)
    batch = pre.collate([full])
    dev = torch.device(device)
    torch.manual_seed(seed)
    model = wr.build_model(cfg)
    randomize(model, to_torch(batch), seed)
    model = model.to(dev)
    inputs = tuple(t.to(dev) for t in to_torch(batch))
    with torch.no_grad():
        logits = model(*inputs).cpu()
    folded, err = wr.check_folding(model, inputs)
    st.write_weights(os.path.join(outdir, f"{name}.weights.safetensors"),
                     {k: v.cpu() for k, v in model.state_dict().items()}, text)
    with open(os.path.join(outdir, f"{name}.yaml"), "w") as f:
        f.write(text)
    meta_io = {"format": "waffle-io-1", "case": name, "scan": SCAN_00, "points": str(len(full["xyz"])),
               "fold_max_rel_err": "%.3g" % err, "torch": torch.__version__, "device": device}
    st.write(os.path.join(outdir, f"{name}.io.safetensors"),
             io_tensors(batch, logits, folded.cpu(), source_rows([full], len(full["xyz"]))), meta_io)
    print(f"  {name}: {len(full['xyz'])} points on {device}, |logits| max {float(logits.abs().max()):.3f}, "
          f"fold rel err {err:.2e}", flush=True)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--data", default=os.environ.get("WAFFLE_SHARED_DATA", "/work/shared/data"))
    ap.add_argument("--out", default=os.path.join(REPO, "tests", "fixtures"))
    ap.add_argument("--only", choices=["tsv", "model"])
    ap.add_argument("--large", metavar="DIR", help="only write the L48 F256 whole-scan case to DIR "
                    "(the GPU machine's check; test: WAFFLE_LARGE_FIXTURES=DIR waffle_tests "
                    "--gtest_filter=ModelReferenceLarge.*)")
    ap.add_argument("--device", default="cuda", help="for --large")
    a = ap.parse_args(argv)
    if a.large:
        os.makedirs(a.large, exist_ok=True)
        make_large(a.data, a.large, a.device)
        return 0
    if a.only in (None, "tsv"):
        os.makedirs(os.path.join(a.out, "preprocess"), exist_ok=True)
        n = make_tsv(a.data, os.path.join(a.out, "preprocess", "reference.tsv"))
        print(f"reference.tsv: {n} scans")
    if a.only in (None, "model"):
        os.makedirs(os.path.join(a.out, "model"), exist_ok=True)
        names = make_models(a.data, os.path.join(a.out, "model"))
        print(f"model fixtures: {', '.join(names)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
