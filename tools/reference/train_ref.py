#!/usr/bin/python3
"""PyTorch reference for training parity (issue 5), on the reference network of waffle_ref.py
and the loss of losses_ref.py (CE ignore 255 + lovasz x Lovasz-softmax on softmax
probabilities, both over the valid points of the whole batch).

  train_ref.py grad [--data /work/shared/data] [--out tests/fixtures/train]
      Gradient-parity fixtures: for fixed weights and a fixed batch of two real crops (no
      randomness: drop 0, no augmentation), one train-mode forward (BatchNorm batch
      statistics), the loss and every parameter's gradient, and the running statistics after
      the pass. Deterministic: one CPU thread, strict fp32; running it twice gives the same bytes.
  train_ref.py trajectory --config C --init W.safetensors --data ROOT/semantickitti --seqs 00,07
                          [--steps 100] [--device cuda] --out ref.csv
      The data stream of `waffle train --no-augment --deterministic-order` (scans in order,
      first point per voxel, crop to the max_points points nearest the sensor), AdamW and the
      authors' per-iteration WarmupCosine schedule; writes step,epoch,loss,ce,lovasz,lr.
  train_ref.py recipe --config C --data ROOT/semantickitti --train-seqs 00 --val-seqs 07
                      [--epochs E] [--device cuda] [--seed S] --out DIR
      The authors' full recipe in PyTorch (random voxel point, random 20k crop, rotations, flip,
      scale, DropPath, AdamW, WarmupCosine), validation on whole scans up-sampled to every
      point, each epoch: DIR/metrics.csv (epoch,step,loss,val_miou,seconds) and
      DIR/model.safetensors. The baseline for `waffle train` with the same arguments.
  train_ref.py compare OURS/metrics.csv ref.csv [--tol 0.01]
      Per-step relative loss difference; exit 1 when any step differs by more than tol.
Shapes as waffle_ref.py: feats [B, 5, N], cells [B, P, N], occupied [B, N], neighbors
[B, K+1, N]; labels [B, N] (255 = ignored and padding).
"""
import argparse
import csv
import glob
import math
import os
import sys

import numpy as np
import torch
import torch.nn.functional as F
import yaml

HERE = os.path.dirname(os.path.abspath(__file__))
REPO = os.path.dirname(os.path.dirname(HERE))
sys.path.insert(0, HERE)
import losses_ref  # noqa: E402
import make_fixtures as mf  # noqa: E402
import preprocess_ref as pre  # noqa: E402
import safetensors_io as st  # noqa: E402
import waffle_ref as wr  # noqa: E402

LABEL_YAML = os.path.join(REPO, "configs", "semantic-kitti.yaml")
GRAD_CASES = {
    # name: arch, F, L, seed, scan, crop sizes
    "war_l4_f32": ("waffleandrange", 32, 4, 505, "semantickitti/sequences/00/velodyne/000000.bin", (900, 600)),
    "wi_l4_f32": ("waffleiron", 32, 4, 606, "semantickitti/sequences/00/velodyne/000001.bin", (900, 600)),
}


def learning_map(path=LABEL_YAML):
    with open(path) as f:
        lm = yaml.safe_load(f)["learning_map"]
    lut = np.full(65536, 0, dtype=np.int64)
    for k, v in lm.items():
        lut[int(k)] = int(v)
    return lut


def kitti_train_labels(label_path, lut):
    """uint32 .label -> training ids (learning_map - 1, -1 -> 255), int64 [N]."""
    raw = np.fromfile(label_path, dtype="<u4") & 0xFFFF
    t = lut[raw] - 1
    t[t < 0] = 255
    return t.astype(np.int64)


def batch_loss(logits, labels, sizes, lovasz_weight):
    """CE + w x Lovasz over the real points of every sample (padding excluded)."""
    flat = torch.cat([logits[b, :, :n].T for b, n in enumerate(sizes)], dim=0)
    lab = torch.cat([labels[b, :n] for b, n in enumerate(sizes)], dim=0)
    ce = F.cross_entropy(flat, lab, ignore_index=losses_ref.IGNORE)
    lov = losses_ref.lovasz_softmax(F.softmax(flat, dim=1), lab, losses_ref.IGNORE)
    return ce + lovasz_weight * lov, ce, lov


def labels_tensor(samples, nmax):
    out = np.full((len(samples), nmax), 255, dtype=np.int64)
    for i, s in enumerate(samples):
        out[i, :len(s["labels"])] = s["labels"]
    return out


# ----------------------------------------------------------------------------------------------
# Gradient fixtures
# ----------------------------------------------------------------------------------------------
def grad_yaml(name, arch, channels, depth):
    text = mf.case_yaml(name, arch, channels, depth, False)
    text = text.replace("  drop: 0.2\n", "  drop: 0.0\n")
    return text.replace("Written by tools/reference/make_fixtures.py", "Written by tools/reference/train_ref.py")


def make_grad_case(data, outdir, name, arch, channels, depth, seed, scan, sizes, lut):
    text = grad_yaml(name, arch, channels, depth)
    cfg = wr.parse_config(text)
    assert cfg.drop == 0.0 and cfg.arch == arch
    params = pre.scene_params(config=cfg)
    points = pre.load_scan(os.path.join(data, scan), "kitti_bin")
    labels_all = kitti_train_labels(os.path.join(data, scan.replace("velodyne", "labels")
                                                 .replace(".bin", ".label")), lut)
    full = pre.preprocess(points, params, with_knn=False, with_upsample=False)
    rng = np.random.default_rng(seed)
    samples, centers = [], []
    for count in sizes:
        s, c = mf.crop_sample(full, params, rng, count)
        s["cells"] = pre.compute_cells(s["xyz"], params)
        s["labels"] = labels_all[s["kept"]]
        samples.append(s)
        centers.append(c)
    batch = pre.collate(samples)
    inputs = mf.to_torch(batch)
    labels = torch.from_numpy(labels_tensor(samples, max(sizes)))
    torch.manual_seed(seed)
    model = wr.build_model(cfg)
    mf.randomize(model, inputs, seed)  # random weights, norm affines, LayerScale, BN statistics
    weights = {k: v.detach().clone() for k, v in model.state_dict().items()}
    model.train()
    model.zero_grad(set_to_none=True)
    logits = model(*inputs)
    w = float(cfg.raw["loss"]["lovasz"])
    loss, ce, lov = batch_loss(logits, labels, sizes, w)
    loss.backward()
    tensors = {"weights." + k: v.numpy() for k, v in weights.items()}
    tensors.update({"feats": batch["feats"], "cells": batch["cells"].astype(np.int32),
                    "occupied": batch["occupied"], "neighbors": batch["neighbors"].astype(np.int32),
                    "labels": labels.numpy().astype(np.int32)})
    for k, p in model.named_parameters():
        tensors["grad." + k] = p.grad.detach().numpy().astype(np.float32)
    # The same pass in float64: the exact gradient, against which fp32 rounding is measured
    # (some gradients are ill-conditioned in fp32, e.g. the input norm's through the neighbour
    # differences, and the bias of conv2.0 is analytically zero: BatchNorm(F) follows).
    m64 = wr.build_model(cfg)
    m64.load_state_dict(weights)
    m64 = m64.double().train()
    inputs64 = (inputs[0].double(), inputs[1], inputs[2].double(), inputs[3])
    loss64, _, _ = batch_loss(m64(*inputs64), labels, sizes, w)
    loss64.backward()
    for k, p in m64.named_parameters():
        tensors["grad64." + k] = p.grad.detach().numpy().astype(np.float32)
    for k, b in model.state_dict().items():
        if k.endswith("running_mean") or k.endswith("running_var"):
            tensors["running." + k] = b.detach().numpy().astype(np.float32)
    present = sorted(set(int(v) for v in labels.flatten().tolist()) - {255})
    meta = {"format": "waffle-grad-1", "case": name, "config": text, "scan": scan,
            "points": " ".join(str(n) for n in sizes),
            "crop_center": ";".join(" ".join("%.9g" % v for v in c) for c in centers),
            "loss": "%.17g" % float(loss), "loss64": "%.17g" % float(loss64), "ce": "%.17g" % float(ce), "lovasz": "%.17g" % float(lov),
            "classes_present": " ".join(map(str, present)), "torch": torch.__version__}
    path = os.path.join(outdir, f"{name}.grad.safetensors")
    st.write(path, tensors, meta)
    gmax = max(float(p.grad.abs().max()) for p in model.parameters())
    print(f"  {name}: {wr.count_parameters(model)} parameters, loss {float(loss):.6f} (ce {float(ce):.6f}, "
          f"lovasz {float(lov):.6f}), {len(present)} classes, max |grad| {gmax:.3g}", flush=True)


def cmd_grad(a):
    torch.set_num_threads(1)
    torch.use_deterministic_algorithms(True)
    os.makedirs(a.out, exist_ok=True)
    lut = learning_map()
    for name, (arch, f, depth, seed, scan, sizes) in GRAD_CASES.items():
        make_grad_case(a.data, a.out, name, arch, f, depth, seed, scan, sizes, lut)
    return 0


# ----------------------------------------------------------------------------------------------
# Trajectory (100 AdamW steps, fixed data stream)
# ----------------------------------------------------------------------------------------------
def labeled_scans(root, seqs):
    """(scan, label) of every labeled scan of the sequences, in sequence then name order."""
    out = []
    for s in seqs:
        for p in sorted(glob.glob(os.path.join(root, "sequences", s, "velodyne", "*.bin"))):
            lab = os.path.join(root, "sequences", s, "labels", os.path.basename(p)[:-4] + ".label")
            if os.path.exists(lab):
                out.append((p, lab))
    return out


def deterministic_sample(scan, label, params, max_points, lut):
    """waffle's --no-augment training sample: first point per voxel, the max_points points
    nearest the origin (float32 squared distance, stable), features, FOV crop, cells, kNN."""
    points = pre.load_scan(scan, "kitti_bin")
    labels = kitti_train_labels(label, lut)
    vox = pre.voxelize(points[:, :3], params["voxel_size"])
    xyz = points[vox, :3]
    if max_points > 0 and len(vox) > max_points:
        x, y, z = xyz[:, 0], xyz[:, 1], xyz[:, 2]
        d = ((x * x + y * y) + z * z).astype(np.float32)
        vox = vox[np.argsort(d, kind="stable")[:max_points]]
    keep = pre.crop_mask(points[vox, :3], params["lo"], params["hi"])
    kept = vox[keep]
    xyz = points[kept, :3]
    return {"xyz": xyz, "feats": pre.point_features(points[kept]), "cells": pre.compute_cells(xyz, params),
            "neighbors": pre.knn(xyz, params["neighbors"]), "labels": labels[kept]}


class WarmupCosine:
    """The authors' LambdaLR factor (WaffleIron utils/scheduler.py)."""

    def __init__(self, warmup_end, max_iter, factor_min):
        self.warmup_end, self.max_iter, self.factor_min = warmup_end, max_iter, factor_min

    def __call__(self, it):
        if it < self.warmup_end:
            return it / self.warmup_end
        t = (it - self.warmup_end) / (self.max_iter - self.warmup_end) * math.pi
        return self.factor_min + 0.5 * (1 - self.factor_min) * (1 + math.cos(t))


def cmd_trajectory(a):
    torch.backends.cuda.matmul.allow_tf32 = False
    torch.backends.cudnn.allow_tf32 = False
    torch.use_deterministic_algorithms(True, warn_only=True)
    dev = torch.device(a.device)
    with open(a.config) as f:
        text = f.read()
    cfg = wr.parse_config(text)
    if cfg.drop != 0:
        raise SystemExit(f"{a.config}: waffleiron.drop is {cfg.drop}; trajectory parity needs drop 0 "
                         "(DropPath draws differ between the two implementations)")
    raw = cfg.raw
    bs, max_points = int(raw["dataloader"]["batch_size"]), int(raw["dataloader"]["max_points"])
    lr, wd = float(raw["optim"]["lr"]), float(raw["optim"]["weight_decay"])
    sch = raw["scheduler"]
    model = wr.build_model(cfg)
    tensors, _ = st.read(a.init)
    model.load_state_dict({k: torch.from_numpy(np.array(v)) for k, v in tensors.items()})
    model.to(dev).train()
    params = pre.scene_params(config=cfg)
    lut = learning_map()
    scans = labeled_scans(a.data, [s.strip() for s in a.seqs.split(",")])
    spe = len(scans) // bs
    if spe == 0:
        raise SystemExit(f"{len(scans)} labeled scans cannot fill a batch of {bs}")
    opt = torch.optim.AdamW(model.parameters(), lr=lr, weight_decay=wd, betas=(0.9, 0.999), eps=1e-8)
    sched = torch.optim.lr_scheduler.LambdaLR(
        opt, WarmupCosine(int(sch["epoch_warmup"]) * spe, int(sch["max_epoch"]) * spe, float(sch["min_lr"]) / lr))
    cache = {}
    rows = []
    for step in range(a.steps):
        epoch, j = divmod(step, spe)
        samples = []
        for i in range(j * bs, (j + 1) * bs):
            if i not in cache:
                cache[i] = deterministic_sample(*scans[i], params, max_points, lut)
            samples.append(cache[i])
        batch = pre.collate(samples)
        inputs = [t.to(dev) for t in mf.to_torch(batch)]
        sizes = [len(s["xyz"]) for s in samples]
        labels = torch.from_numpy(labels_tensor(samples, max(sizes))).to(dev)
        cur_lr = opt.param_groups[0]["lr"]
        opt.zero_grad(set_to_none=True)
        loss, ce, lov = batch_loss(model(*inputs), labels, sizes, float(raw["loss"]["lovasz"]))
        loss.backward()
        opt.step()
        sched.step()
        rows.append((step + 1, epoch, float(loss), float(ce), float(lov), cur_lr))
        print(f"step {step + 1}: loss {float(loss):.6f} lr {cur_lr:.3e}", flush=True)
    with open(a.out, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["step", "epoch", "loss", "ce", "lovasz", "lr"])
        for r in rows:
            w.writerow([r[0], r[1]] + ["%.9g" % v for v in r[2:]])
    return 0


# ----------------------------------------------------------------------------------------------
# The full recipe (augmentations on), for the learning comparison
# ----------------------------------------------------------------------------------------------
def augment_ops(raw):
    """The `augmentations` section as (kind, args) in file order (the authors' launch_train)."""
    ops = []
    for key, v in (raw.get("augmentations") or {}).items():
        if key == "rotation":
            for d in v[0]:
                ops.append(("rot", {2: (0, 1), 1: (0, 2), 0: (1, 2), 6: (4, 5)}[int(d)]))
        elif key == "flip_xy":
            ops.append(("flip", None))
        elif key == "scale":
            ops.append(("scale", (list(v[0]), float(v[1]))))
        elif key in ("instance_cutmix", "polarmix", "instance_classes"):
            if v and key != "instance_classes":
                print(f"note: {key} not implemented in this reference (waffle has it, model/mix.h); "
                      "training without it")
        else:
            raise SystemExit(f"unknown augmentation {key}")
    return ops


def recipe_sample(points, labels, params, max_points, ops, gen):
    """One training sample as the authors' PCDataset.__getitem__ + transforms make it.
    Columns: 0-2 coordinates, 3-7 features (intensity, x, y, z, radius)."""
    pc = np.concatenate([points[:, :3], pre.point_features(points)], axis=1).astype(np.float32)
    perm = torch.randperm(len(pc), generator=gen).numpy()
    pc, labels = pc[perm], labels[perm]
    vox = pre.voxelize(pc[:, :3], params["voxel_size"])
    pc, labels = pc[vox], labels[vox]
    if max_points > 0 and len(pc) > max_points:
        c = pc[int(torch.randint(len(pc), (1,), generator=gen))][:3]
        idx = np.argsort(np.square(pc[:, :3] - c).sum(1))[:max_points]
        pc, labels = pc[idx], labels[idx]
    for kind, arg in ops:
        if kind == "rot":
            theta = float((2 * torch.rand(1, generator=gen)[0] - 1) * np.pi)
            rot = np.array([[np.cos(theta), np.sin(theta)], [-np.sin(theta), np.cos(theta)]])
            pc[:, arg] = pc[:, arg] @ rot
        elif kind == "flip":
            if torch.rand(1, generator=gen) < 2 / 3:
                pc[:, int(torch.randint(2, (1,), generator=gen)[0])] *= -1.0
        else:
            pc[:, arg[0]] *= 1 + (2 * torch.rand(1, generator=gen).item() - 1) * arg[1]
    keep = pre.crop_mask(pc[:, :3], params["lo"], params["hi"])
    pc, labels = pc[keep], labels[keep]
    xyz = np.ascontiguousarray(pc[:, :3])
    return {"xyz": xyz, "feats": np.ascontiguousarray(pc[:, 3:]), "cells": pre.compute_cells(xyz, params),
            "neighbors": pre.knn(xyz, params["neighbors"]), "labels": labels}


@torch.no_grad()
def validate(model, scans, params, lut, classes, dev):
    model.eval()
    conf = np.zeros((classes, classes), dtype=np.int64)
    for scan, label in scans:
        points = pre.load_scan(scan, "kitti_bin")
        labels = kitti_train_labels(label, lut)
        s = pre.preprocess(points, params, with_knn=True, with_upsample=True)
        inputs = [t.to(dev) for t in mf.to_torch(pre.collate([s]))]
        pred = model(*inputs)[0].argmax(0).cpu().numpy()[s["up_index"]]
        valid = labels != 255
        np.add.at(conf, (labels[valid], pred[valid]), 1)
    model.train()
    tp = np.diag(conf).astype(np.float64)
    union = conf.sum(0) + conf.sum(1) - np.diag(conf)
    iou = np.where(union > 0, tp / np.maximum(union, 1), np.nan)
    return float(np.nanmean(iou)), iou


def cmd_recipe(a):
    import time
    dev = torch.device(a.device)
    torch.manual_seed(a.seed)
    with open(a.config) as f:
        text = f.read()
    cfg = wr.parse_config(text)
    raw = cfg.raw
    bs, max_points = int(raw["dataloader"]["batch_size"]), int(raw["dataloader"]["max_points"])
    lr, wd = float(raw["optim"]["lr"]), float(raw["optim"]["weight_decay"])
    sch = raw["scheduler"]
    epochs = a.epochs or int(sch["max_epoch"])
    params = pre.scene_params(config=cfg)
    lut = learning_map()
    train = labeled_scans(a.data, a.train_seqs.split(","))
    val = labeled_scans(a.data, a.val_seqs.split(",")) if a.val_seqs != "none" else []
    spe = len(train) // bs
    # waffle's make_schedule: --epochs scales the warm-up by epochs / max_epoch.
    warm = int(sch["epoch_warmup"]) * (epochs / int(sch["max_epoch"]) if a.epochs else 1.0)
    warm_it = min(epochs * spe, int(math.floor(warm * spe + 0.5)))
    model = wr.build_model(cfg).to(dev).train()
    opt = torch.optim.AdamW(model.parameters(), lr=lr, weight_decay=wd, betas=(0.9, 0.999), eps=1e-8)
    sched = torch.optim.lr_scheduler.LambdaLR(
        opt, WarmupCosine(warm_it, epochs * spe, float(sch["min_lr"]) / lr))
    ops = augment_ops(raw)
    gen = torch.Generator().manual_seed(a.seed)
    os.makedirs(a.out, exist_ok=True)
    rows, t0, step = [], time.time(), 0
    w = float(raw["loss"]["lovasz"])
    for epoch in range(epochs):
        order = torch.randperm(len(train), generator=gen).tolist()
        losses = []
        for j in range(spe):
            samples = []
            for i in order[j * bs:(j + 1) * bs]:
                pts = pre.load_scan(train[i][0], "kitti_bin")
                samples.append(recipe_sample(pts, kitti_train_labels(train[i][1], lut), params, max_points,
                                             ops, gen))
            batch = pre.collate(samples)
            sizes = [len(s["xyz"]) for s in samples]
            inputs = [t.to(dev) for t in mf.to_torch(batch)]
            labels = torch.from_numpy(labels_tensor(samples, max(sizes))).to(dev)
            opt.zero_grad(set_to_none=True)
            loss, _, _ = batch_loss(model(*inputs), labels, sizes, w)
            if not torch.isfinite(loss):
                raise SystemExit(f"loss {float(loss)} at step {step}")
            loss.backward()
            opt.step()
            sched.step()
            losses.append(float(loss))
            step += 1
        miou = validate(model, val, params, lut, cfg.nb_class, dev)[0] if val else float("nan")
        rows.append((epoch, step, float(np.mean(losses)), 100 * miou, time.time() - t0))
        print(f"epoch {epoch + 1}/{epochs}: loss {rows[-1][2]:.4f}, val mIoU {100 * miou:.2f}%, "
              f"{rows[-1][4]:.0f} s", flush=True)
        with open(os.path.join(a.out, "metrics.csv"), "w", newline="") as f:
            wr_ = csv.writer(f)
            wr_.writerow(["epoch", "step", "loss", "val_miou", "seconds"])
            for r in rows:
                wr_.writerow([r[0], r[1]] + ["%.6g" % v for v in r[2:]])
        st.write_weights(os.path.join(a.out, "model.safetensors"),
                         {k: v.detach().cpu() for k, v in model.state_dict().items()}, text)
    return 0


def read_losses(path):
    out = {}
    with open(path) as f:
        for r in csv.DictReader(f):
            if r.get("loss"):
                out[int(r["step"])] = (float(r["loss"]), float(r["lr"]))
    return out


def cmd_compare(a):
    ours, ref = read_losses(a.ours), read_losses(a.ref)
    steps = sorted(set(ours) & set(ref))
    if not steps:
        raise SystemExit("compare: no common steps")
    worst, worst_step, bad = 0.0, None, 0
    for s in steps:
        rel = abs(ours[s][0] - ref[s][0]) / max(abs(ref[s][0]), 1e-12)
        lr_rel = abs(ours[s][1] - ref[s][1]) / max(abs(ref[s][1]), 1e-12)
        if rel > worst:
            worst, worst_step = rel, s
        if rel > a.tol or (ref[s][1] > 0 and lr_rel > 1e-6):
            bad += 1
    print(f"{len(steps)} common steps; max relative loss difference {worst:.3e} at step {worst_step}; "
          f"{bad} steps over tol {a.tol} (or lr mismatch)")
    for s in sorted(set(steps[:3] + steps[-3:])):
        print(f"  step {s}: ours {ours[s][0]:.6f}  ref {ref[s][0]:.6f}  lr {ours[s][1]:.4e} / {ref[s][1]:.4e}")
    return 1 if bad else 0


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    sub = ap.add_subparsers(dest="cmd", required=True)
    g = sub.add_parser("grad")
    g.add_argument("--data", default=os.environ.get("WAFFLE_SHARED_DATA", "/work/shared/data"))
    g.add_argument("--out", default=os.path.join(REPO, "tests", "fixtures", "train"))
    t = sub.add_parser("trajectory")
    t.add_argument("--config", required=True)
    t.add_argument("--init", required=True, help="initial weights (waffle init output)")
    t.add_argument("--data", required=True, help="SemanticKITTI root (holding sequences/)")
    t.add_argument("--seqs", default="00")
    t.add_argument("--steps", type=int, default=100)
    t.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    t.add_argument("--out", required=True)
    r = sub.add_parser("recipe")
    r.add_argument("--config", required=True)
    r.add_argument("--data", required=True, help="SemanticKITTI root (holding sequences/)")
    r.add_argument("--train-seqs", default="00")
    r.add_argument("--val-seqs", default="07")
    r.add_argument("--epochs", type=int, default=0, help="0: the config's max_epoch")
    r.add_argument("--seed", type=int, default=0)
    r.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    r.add_argument("--out", required=True)
    c = sub.add_parser("compare")
    c.add_argument("ours")
    c.add_argument("ref")
    c.add_argument("--tol", type=float, default=0.01)
    a = ap.parse_args(argv)
    return {"grad": cmd_grad, "trajectory": cmd_trajectory, "recipe": cmd_recipe, "compare": cmd_compare}[a.cmd](a)


if __name__ == "__main__":
    sys.exit(main())
