#!/usr/bin/python3
"""Reference pre-processing for waffle (SPEC section 2), in numpy/scipy.

Follows /work/notes/preprocess_numerics.md bit for bit, so that integer outputs hash
identically on the C++ side:
  - features [N, 5] float32: intensity, x, y, z, radius = sqrtf((x*x + y*y) + z*z)
  - voxel indices: float32 (p - min) / float32(v) truncated to int (as the authors' code does),
    first point per voxel,
    output in np.unique(axis=0) lexicographic (q_x, q_y, q_z) order
  - crop in float64, plane cells in float64, range cells in float32 with glibc atan2f/asinf
    (called through ctypes: numpy's own float32 arctan2/arcsin differ from libm in the last ulp)
  - kNN (cKDTree): neighbours[0] = self, then the K nearest others
  - up-sampling: nearest kept point for every original point
  - batching with zero padding per SPEC 2.7
Shapes: points [N, 4] float32 (x, y, z, intensity); cells [P, N] int64; neighbours [K+1, N] int64;
batched network inputs feats [B, 5, N], cells [B, P, N], occupied [B, N], neighbors [B, K+1, N].

Command line:
  preprocess_ref.py SCAN [--format kitti_bin|nuscenes_bin] [--dataset semantickitti|nuscenes]
                         [--config model.yaml] [--knn]
prints the reference.tsv columns for that scan (plus kNN statistics with --knn).
"""
import argparse
import ctypes
import math
import os
import sys

import numpy as np
from scipy.spatial import cKDTree

# ----------------------------------------------------------------------------------------------
# Dataset presets (box and plane grids in the order along z, along y, along x; range defaults).
# SemanticKITTI: SPEC 2.3/2.4. nuScenes: valeoai/WaffleIron configs/WaffleIron-48-384__nuscenes.yaml
# (box [-50, -50, -5] .. [50, 50, 5], grids 166x166, 166x16, 166x16).
# Range image: the released WaffleAndRange code's values H=32, W=1024, +10/-30 deg (SPEC 2.4).
# ----------------------------------------------------------------------------------------------
RANGE_DEFAULT = {"height": 32, "width": 1024, "fov_up": 10.0, "fov_down": -30.0}

DATASETS = {
    "semantickitti": {
        "lo": (-50.0, -50.0, -3.0), "hi": (50.0, 50.0, 2.0),
        "projections": [("z", (250, 250)), ("y", (250, 12)), ("x", (250, 12)),
                        ("range", (64, 1024))],
    },
    "nuscenes": {
        "lo": (-50.0, -50.0, -5.0), "hi": (50.0, 50.0, 5.0),
        "projections": [("z", (166, 166)), ("y", (166, 16)), ("x", (166, 16)),
                        ("range", (32, 1024))],
    },
}

# Plane projection -> the two axes kept ("along z" keeps (x, y), ...), SPEC 2.4.
PLANE_AXES = {"z": (0, 1), "y": (0, 2), "x": (1, 2)}

VOXEL_SIZE = 0.1
NUM_NEIGHBORS = 16


# ----------------------------------------------------------------------------------------------
# Loading
# ----------------------------------------------------------------------------------------------
def load_scan(path, fmt=None):
    """Return [N, 4] float32 (x, y, z, intensity). kitti_bin: 4 floats/point; nuscenes_bin: 5."""
    if fmt is None:
        fmt = guess_format(path)
    raw = np.fromfile(path, dtype="<f4")
    width = {"kitti_bin": 4, "nuscenes_bin": 5}[fmt]
    if raw.size % width != 0:
        raise ValueError(f"load_scan: {path} holds {raw.size} floats, not a multiple of {width} "
                         f"({fmt}); pick the right --format")
    return np.ascontiguousarray(raw.reshape(-1, width)[:, :4].astype(np.float32))


def guess_format(path):
    p = path.replace("\\", "/")
    if "nuscenes" in p or p.endswith(".pcd.bin"):
        return "nuscenes_bin"
    return "kitti_bin"


def guess_dataset(fmt):
    return "nuscenes" if fmt == "nuscenes_bin" else "semantickitti"


# ----------------------------------------------------------------------------------------------
# Steps
# ----------------------------------------------------------------------------------------------
def point_features(points):
    """[N, 4] float32 -> [N, 5] float32: intensity, x, y, z, radius (float32 arithmetic)."""
    p = np.asarray(points, dtype=np.float32)
    x, y, z, i = p[:, 0], p[:, 1], p[:, 2], p[:, 3]
    radius = np.sqrt((x * x + y * y) + z * z).astype(np.float32)
    return np.stack([i, x, y, z, radius], axis=1).astype(np.float32)


def voxel_coords(xyz, voxel_size=VOXEL_SIZE):
    """Integer voxel coordinates [N, 3] int64: float32 division truncated, as the authors'
    code does ((pc - pc.min(0)) / voxel_size).astype(int); it reproduces their 58,568 points
    for scan 00/000000, where numpy's floor_divide would give 58,567."""
    xyz = np.asarray(xyz, dtype=np.float32)
    shifted = (xyz - xyz.min(axis=0, keepdims=True)).astype(np.float32)
    q = shifted / np.float32(voxel_size)
    assert q.dtype == np.float32
    return q.astype(np.int64)


def voxelize(xyz, voxel_size=VOXEL_SIZE):
    """Indices of the first point of each occupied voxel, in lexicographic voxel order."""
    if len(xyz) == 0:
        return np.zeros(0, dtype=np.int64)
    q = voxel_coords(xyz, voxel_size)
    _, first = np.unique(q, axis=0, return_index=True)
    return first.astype(np.int64)


def crop_mask(xyz, lo, hi, eps=1e-4):
    """Strictly inside (lo + eps, hi - eps) on every axis, in float64."""
    p = np.asarray(xyz, dtype=np.float64)
    keep = np.ones(len(p), dtype=bool)
    for a in range(3):
        keep &= (p[:, a] > float(lo[a]) + eps) & (p[:, a] < float(hi[a]) - eps)
    return keep


def plane_cells(xyz, lo, hi, axis, grid):
    """Cell index q0 * G1 + q1 on the plane of projection `axis` ('z' | 'y' | 'x'), float64."""
    a0, a1 = PLANE_AXES[axis]
    p = np.asarray(xyz, dtype=np.float64)
    qs = []
    for a, g in ((a0, grid[0]), (a1, grid[1])):
        res = (float(hi[a]) - float(lo[a])) / float(g)
        q = np.trunc((p[:, a] - float(lo[a])) / res).astype(np.int64)
        qs.append(np.clip(q, 0, g - 1))
    return qs[0] * int(grid[1]) + qs[1]


_LIBM = None


def _libm():
    global _LIBM
    if _LIBM is None:
        lib = ctypes.CDLL("libm.so.6")
        for name, nargs in (("atan2f", 2), ("asinf", 1)):
            f = getattr(lib, name)
            f.restype = ctypes.c_float
            f.argtypes = [ctypes.c_float] * nargs
        _LIBM = lib
    return _LIBM


def range_cells(xyz, height=32, width=1024, fov_up=10.0, fov_down=-30.0):
    """Range-image cell v * W + u, float32 arithmetic with glibc atan2f / asinf."""
    p = np.asarray(xyz, dtype=np.float32)
    x, y, z = p[:, 0], p[:, 1], p[:, 2]
    lib = _libm()
    f32 = np.float32
    pi_f = f32(math.pi)
    up = f32(fov_up * math.pi / 180.0)
    down = f32(fov_down * math.pi / 180.0)
    fov = np.add(np.abs(up), np.abs(down), dtype=np.float32)  # fabsf(up) + fabsf(down)
    depth = np.sqrt((x * x + y * y) + z * z).astype(np.float32)
    atan2f, asinf = lib.atan2f, lib.asinf
    yaw = np.array([-atan2f(b, a) for a, b in zip(x.tolist(), y.tolist())], dtype=np.float32)
    ratio = np.divide(z, np.where(depth > 0, depth, f32(1)), dtype=np.float32)
    pitch = np.array([asinf(r) for r in ratio.tolist()], dtype=np.float32)
    pitch = np.where(depth > 0, pitch, f32(0)).astype(np.float32)
    u = (f32(0.5) * (yaw / pi_f + f32(1.0))).astype(np.float32) * f32(width)
    v = (f32(1.0) - (pitch + np.abs(down)) / fov).astype(np.float32) * f32(height)
    assert u.dtype == np.float32 and v.dtype == np.float32
    u = np.clip(np.floor(u).astype(np.int64), 0, width - 1)
    v = np.clip(np.floor(v).astype(np.int64), 0, height - 1)
    return v * int(width) + u


def knn(xyz, k=NUM_NEIGHBORS):
    """[k+1, N] int64: row 0 = the point itself, rows 1..k = its k nearest other points."""
    xyz = np.asarray(xyz, dtype=np.float64)
    n = len(xyz)
    if n <= k:
        raise ValueError(f"knn: need more than k={k} points, got {n}")
    _, idx = cKDTree(xyz).query(xyz, k=k + 1)
    idx = idx.astype(np.int64)
    self_idx = np.arange(n, dtype=np.int64)
    bad = np.nonzero(idx[:, 0] != self_idx)[0]
    for r in bad:  # only with duplicate points (cannot happen after voxelization)
        others = [j for j in idx[r] if j != r][:k]
        if len(others) < k:
            _, extra = cKDTree(xyz).query(xyz[r], k=k + 2)
            others = [j for j in extra if j != r][:k]
        idx[r] = [r] + others
    return np.ascontiguousarray(idx.T)


def upsample_nearest(orig_xyz, kept_xyz):
    """Nearest kept point (index into kept) and its float64 distance, for every original point."""
    tree = cKDTree(np.asarray(kept_xyz, dtype=np.float64))
    dist, idx = tree.query(np.asarray(orig_xyz, dtype=np.float64), k=1)
    return idx.astype(np.int64), dist.astype(np.float64)


def fnv1a_int32(values):
    """FNV-1a 64-bit over the little-endian int32 bytes of `values`; 16 lowercase hex digits."""
    data = np.ascontiguousarray(np.asarray(values).astype("<i4")).tobytes()
    h = 0xCBF29CE484222325
    prime = 0x100000001B3
    mask = 0xFFFFFFFFFFFFFFFF
    for b in data:
        h = ((h ^ b) * prime) & mask
    return f"{h:016x}"


# ----------------------------------------------------------------------------------------------
# Whole pipeline
# ----------------------------------------------------------------------------------------------
def scene_params(dataset=None, config=None):
    """Box, projections and range image from a dataset preset or a ModelConfig (waffle_ref)."""
    if config is not None:
        return {"lo": tuple(config.fov_lo), "hi": tuple(config.fov_hi),
                "projections": list(config.projections), "range_image": dict(config.range_image),
                "voxel_size": config.voxel_size, "neighbors": config.neighbors}
    d = DATASETS[dataset]
    return {"lo": d["lo"], "hi": d["hi"], "projections": d["projections"],
            "range_image": dict(RANGE_DEFAULT), "voxel_size": VOXEL_SIZE,
            "neighbors": NUM_NEIGHBORS}


def compute_cells(xyz, params):
    """[P, N] int64 cell indices for every projection of params, in config order."""
    rows = []
    for kind, grid in params["projections"]:
        if kind == "range":
            r = params["range_image"]
            rows.append(range_cells(xyz, r["height"], r["width"], r["fov_up"], r["fov_down"]))
        else:
            rows.append(plane_cells(xyz, params["lo"], params["hi"], kind, grid))
    return np.stack(rows, axis=0) if rows else np.zeros((0, len(xyz)), dtype=np.int64)


def preprocess(points, params, with_knn=True, with_upsample=True):
    """SPEC 2.1-2.6 on one scan. Returns a dict of numpy arrays (see keys below)."""
    points = np.asarray(points, dtype=np.float32)
    feats_all = point_features(points)
    vox = voxelize(points[:, :3], params["voxel_size"])
    keep = crop_mask(points[vox, :3], params["lo"], params["hi"])
    kept = vox[keep]
    xyz = points[kept, :3]
    out = {
        "num_points": len(points),
        "num_voxels": len(vox),
        "kept": kept,                         # original indices of kept points, output order
        "xyz": xyz,                           # [N, 3] float32
        "feats": feats_all[kept],             # [N, 5] float32
        "cells": compute_cells(xyz, params),  # [P, N] int64
    }
    if with_knn:
        out["neighbors"] = knn(xyz, params["neighbors"])
    if with_upsample and len(kept) > 0:
        out["up_index"], out["up_dist"] = upsample_nearest(points[:, :3], xyz)
    return out


def subset(sample, idx, params):
    """Restrict a pre-processed sample to points idx; cells kept, neighbours recomputed."""
    idx = np.asarray(idx, dtype=np.int64)
    xyz = sample["xyz"][idx]
    return {"kept": sample["kept"][idx], "xyz": xyz, "feats": sample["feats"][idx],
            "cells": sample["cells"][:, idx], "neighbors": knn(xyz, params["neighbors"])}


def nearest_crop(xyz, center, count):
    """Indices of the `count` points nearest (squared xyz distance, stable) to center."""
    d = np.square(np.asarray(xyz, dtype=np.float64) - np.asarray(center, np.float64)).sum(1)
    return np.argsort(d, kind="stable")[:count]


def collate(samples):
    """Zero-pad to the largest N (SPEC 2.7): feats 0, cells 0, occupied 0, neighbours N_max-1."""
    nmax = max(len(s["xyz"]) for s in samples)
    b = len(samples)
    p = samples[0]["cells"].shape[0]
    kk = samples[0]["neighbors"].shape[0]
    feats = np.zeros((b, 5, nmax), dtype=np.float32)
    cells = np.zeros((b, p, nmax), dtype=np.int64)
    occupied = np.zeros((b, nmax), dtype=np.float32)
    neighbors = np.full((b, kk, nmax), nmax - 1, dtype=np.int64)
    for i, s in enumerate(samples):
        n = len(s["xyz"])
        feats[i, :, :n] = s["feats"].T
        cells[i, :, :n] = s["cells"]
        occupied[i, :n] = 1.0
        neighbors[i, :, :n] = s["neighbors"]
    return {"feats": feats, "cells": cells, "occupied": occupied, "neighbors": neighbors}


# ----------------------------------------------------------------------------------------------
# reference.tsv rows
# ----------------------------------------------------------------------------------------------
TSV_HEADER = ["scan", "format", "dataset", "points", "voxels", "kept", "hash_kept",
              "hash_cell0", "hash_cell1", "hash_cell2", "hash_cell3", "up_dist_sum"]


def tsv_row(path, rel, fmt, dataset):
    points = load_scan(path, fmt)
    params = scene_params(dataset)
    s = preprocess(points, params, with_knn=False, with_upsample=True)
    cells = s["cells"]
    up = "%.17g" % float(np.sum(s["up_dist"])) if "up_dist" in s else "nan"
    return [rel, fmt, dataset, str(s["num_points"]), str(s["num_voxels"]), str(len(s["kept"])),
            fnv1a_int32(s["kept"])] + [fnv1a_int32(cells[i]) for i in range(4)] + [up]


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("scan")
    ap.add_argument("--format", choices=["kitti_bin", "nuscenes_bin"])
    ap.add_argument("--dataset", choices=sorted(DATASETS))
    ap.add_argument("--config", help="authors' YAML config (box, grids, range image from it)")
    ap.add_argument("--knn", action="store_true", help="also run the kNN and print statistics")
    a = ap.parse_args(argv)
    fmt = a.format or guess_format(a.scan)
    dataset = a.dataset or guess_dataset(fmt)
    if a.config:
        sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
        from waffle_ref import load_config
        params = scene_params(config=load_config(a.config))
    else:
        params = scene_params(dataset)
    points = load_scan(a.scan, fmt)
    s = preprocess(points, params, with_knn=a.knn)
    print("\t".join(["points", "voxels", "kept", "hash_kept"] +
                    [f"hash_cell{i}" for i in range(len(s["cells"]))] + ["up_dist_sum"]))
    up = "%.17g" % float(np.sum(s["up_dist"])) if "up_dist" in s else "nan"
    print("\t".join([str(s["num_points"]), str(s["num_voxels"]), str(len(s["kept"])),
                     fnv1a_int32(s["kept"])] + [fnv1a_int32(c) for c in s["cells"]] + [up]))
    if a.knn:
        nb = s["neighbors"]
        d = np.sqrt(np.square(s["xyz"][nb[1:]].astype(np.float64) -
                              s["xyz"][None].astype(np.float64)).sum(-1))
        print(f"knn: K={nb.shape[0] - 1} mean distance {d.mean():.6f} max {d.max():.6f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
