#!/usr/bin/python3
"""Independent float64 numpy forward of the network (SPEC section 3), no torch.

Reads each tests/fixtures/model/<case>.io.safetensors with its weights and config, recomputes the
logits from the stored inputs, and compares with the stored fp32 torch logits (unfolded and
folded). This checks waffle_ref.py and the fixture files against a second implementation.
  /usr/bin/python3 tools/reference/check_ref.py [fixture dir]
Shapes per sample: x [C, N]; cells [P, N]; neighbors [K+1, N]; grids [C, H, W].
"""
import glob
import os
import sys

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, HERE)
import safetensors_io as st  # noqa: E402
from waffle_config import parse_config  # noqa: E402

EPS = 1e-5


def batchnorm(w, p, x):
    """Eval-mode BatchNorm over axis 0 of x (any trailing shape)."""
    shape = (-1,) + (1,) * (x.ndim - 1)
    s = w[p + ".weight"] / np.sqrt(w[p + ".running_var"] + EPS)
    return (x - w[p + ".running_mean"].reshape(shape)) * s.reshape(shape) + \
        w[p + ".bias"].reshape(shape)


def layernorm(w, p, x):
    mu = x.mean(axis=0, keepdims=True)
    var = ((x - mu) ** 2).mean(axis=0, keepdims=True)
    return (x - mu) / np.sqrt(var + EPS) * w[p + ".weight"][:, None] + w[p + ".bias"][:, None]


def norm(w, p, x, ln):
    return layernorm(w, p, x) if ln else batchnorm(w, p, x)


def conv1x1(w, p, x, bias=True):
    """Weight [O, I, 1(, 1)] on x [I, ...]."""
    wt = w[p + ".weight"].reshape(w[p + ".weight"].shape[0], -1)
    y = np.tensordot(wt, x, axes=(1, 0))
    if bias:
        y += w[p + ".bias"].reshape((-1,) + (1,) * (x.ndim - 1))
    return y


def dwconv3x3(w, p, g):
    """Depth-wise 3x3 cross-correlation, padding 1, bias; g [C, H, W]."""
    c, h, wd = g.shape
    k = w[p + ".weight"][:, 0]
    pad = np.zeros((c, h + 2, wd + 2))
    pad[:, 1:-1, 1:-1] = g
    out = np.broadcast_to(w[p + ".bias"][:, None, None], g.shape).copy()
    for dy in range(3):
        for dx in range(3):
            out += k[:, dy, dx][:, None, None] * pad[:, dy:dy + h, dx:dx + wd]
    return out


def forward_one(w, cfg, x, cells, occ, nbr):
    relu = lambda a: np.maximum(a, 0)  # noqa: E731
    # Embedding
    xn = batchnorm(w, "embed.norm", x)
    point = conv1x1(w, "embed.conv1", xn)
    rel = xn[:, nbr[1:].T] - xn[:, :, None]                        # [5, N, K]
    h = batchnorm(w, "embed.conv2.0", rel)
    h = relu(batchnorm(w, "embed.conv2.2", conv1x1(w, "embed.conv2.1", h, bias=False)))
    local = conv1x1(w, "embed.conv2.4", h, bias=False).max(axis=2)
    tokens = conv1x1(w, "embed.final", np.concatenate([point, local], 0))
    # Backbone
    grids = [g for _, g in cfg.projections]
    for d in range(cfg.depth):
        pi = d % len(grids)
        hh, ww = grids[pi]
        cell = cells[pi]
        count = np.bincount(cell, weights=occ, minlength=hh * ww)
        wgt = occ / (count[cell] + 1e-6)
        pre = f"waffleiron.spatial_mix.{d}"
        r = norm(w, pre + ".norm", tokens, cfg.layer_norm) * wgt[None]
        grid = np.stack([np.bincount(cell, weights=r[c], minlength=hh * ww)
                         for c in range(r.shape[0])]).reshape(-1, hh, ww)
        grid = dwconv3x3(w, pre + ".ffn.2", relu(dwconv3x3(w, pre + ".ffn.0", grid)))
        grid = grid.reshape(grid.shape[0], -1) * w[pre + ".scale.weight"][:, 0, :]
        tokens = tokens + grid[:, cell]
        pre = f"waffleiron.channel_mix.{d}"
        y = norm(w, pre + ".norm", tokens, cfg.layer_norm)
        y = conv1x1(w, pre + ".mlp.2", relu(conv1x1(w, pre + ".mlp.0", y)))
        tokens = tokens + y * w[pre + ".scale.weight"][:, 0, :]
    if cfg.arch == "waffleandrange":
        tokens = tokens + local
    return conv1x1(w, "classif", tokens)


def check_case(io_path, fixdir):
    io, meta = st.read(io_path)
    wname = meta.get("weights", meta["case"])
    weights, wmeta = st.read(os.path.join(fixdir, f"{wname}.weights.safetensors"))
    with open(os.path.join(fixdir, f"{wname}.yaml")) as f:
        text = f.read()
    assert text == wmeta["config"], "yaml file and weights metadata disagree"
    cfg = parse_config(text)
    w = {k: v.astype(np.float64) for k, v in weights.items()}
    worst = worst_fold = 0.0
    for b in range(io["feats"].shape[0]):
        ref = forward_one(w, cfg, io["feats"][b].astype(np.float64),
                          io["cells"][b].astype(np.int64), io["occupied"][b].astype(np.float64),
                          io["neighbors"][b].astype(np.int64))
        scale = np.abs(ref).max()
        worst = max(worst, np.abs(io["logits"][b] - ref).max() / scale)
        worst_fold = max(worst_fold, np.abs(io["logits_folded"][b] - ref).max() / scale)
    return worst, worst_fold


def main(argv=None):
    argv = sys.argv[1:] if argv is None else argv
    fixdir = argv[0] if argv else os.path.join(os.path.dirname(os.path.dirname(HERE)),
                                               "tests", "fixtures", "model")
    bad = 0
    for p in sorted(glob.glob(os.path.join(fixdir, "*.io.safetensors"))):
        e, ef = check_case(p, fixdir)
        ok = e < 1e-5 and ef < 1e-5
        bad += not ok
        print(f"{'OK ' if ok else 'BAD'} {os.path.basename(p)}: max rel err vs float64 numpy "
              f"logits {e:.2e}, logits_folded {ef:.2e}")
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main())
