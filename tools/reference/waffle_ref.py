#!/usr/bin/python3
"""Independent PyTorch reference of the WaffleAndRange / WaffleIron network (SPEC section 3).

Module names match the PyTorch state dict of SPEC section 4 exactly, so a checkpoint's "net"
loads with load_state_dict (strip a leading "module.").
Shapes: points [B, C, N]; grids [B, C, H, W]; cells [B, P, N] int64 (one row per projection,
config order); occupied [B, N] float (0 for padding); neighbors [B, K+1, N] int64 (row 0 = self).
forward(feats [B, 5, N], cells, occupied, neighbors) -> logits [B, classes, N].
ReLUs are in place, as in the authors' code (memory; numerics unchanged).
fold_model(model) returns the inference-time folded copy ("compress"): each BatchNorm feeding a
linear layer folded into it, each LayerScale into the conv before it; computed in float64.
"""
import copy
import os
import sys

import torch
import torch.nn as nn

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from waffle_config import ModelConfig, load_config, parse_config  # noqa: E402,F401

BN_EPS = 1e-5


class ChannelLayerNorm(nn.LayerNorm):
    """LayerNorm over the channel axis of [B, C, N] (the authors' myLayerNorm)."""

    def forward(self, x):
        return super().forward(x.transpose(1, -1)).transpose(1, -1)


def make_norm(channels, layer_norm):
    return ChannelLayerNorm(channels) if layer_norm else nn.BatchNorm1d(channels)


class DropPath(nn.Module):
    """Stochastic depth: per sample, drop the branch with prob p, scale kept ones by 1/(1-p)."""

    def __init__(self, p=0.0):
        super().__init__()
        self.p = float(p)

    def forward(self, x):
        if not self.training or self.p == 0.0:
            return x
        keep = 1.0 - self.p
        mask = torch.floor(keep + torch.rand((x.shape[0],) + (1,) * (x.ndim - 1),
                                             dtype=x.dtype, device=x.device))
        return x / keep * mask


def gather_neighbors(x, neighbors):
    """x [B, C, N], neighbors [B, K+1, N] -> x at neighbours 1..K minus x: [B, C, N, K]."""
    b, c, n = x.shape
    k = neighbors.shape[1] - 1
    idx = neighbors[:, 1:, :].reshape(b, 1, k * n).expand(b, c, k * n)
    g = torch.gather(x, 2, idx).reshape(b, c, k, n).permute(0, 1, 3, 2)
    return g - x.unsqueeze(-1)


class Embedding(nn.Module):
    def __init__(self, channels_in, channels_out):
        super().__init__()
        self.folded = False
        self.norm = nn.BatchNorm1d(channels_in)
        self.conv1 = nn.Conv1d(channels_in, channels_out, 1)
        self.conv2 = nn.Sequential(
            nn.BatchNorm2d(channels_in),
            nn.Conv2d(channels_in, channels_out, 1, bias=False),
            nn.BatchNorm2d(channels_out),
            nn.ReLU(inplace=True),
            nn.Conv2d(channels_out, channels_out, 1, bias=False),
        )
        self.final = nn.Conv1d(2 * channels_out, channels_out, 1)

    def forward(self, x, neighbors):
        """Returns (tokens, local), both [B, F, N]."""
        xn = self.norm(x)
        point = self.conv1(xn)
        local = self.conv2(gather_neighbors(xn, neighbors)).max(dim=-1)[0]
        return self.final(torch.cat((point, local), dim=1)), local


class ChannelMix(nn.Module):
    def __init__(self, channels, drop_path, layer_norm=False):
        super().__init__()
        self.folded = False
        self.norm = make_norm(channels, layer_norm)
        self.mlp = nn.Sequential(nn.Conv1d(channels, channels, 1), nn.ReLU(inplace=True),
                                 nn.Conv1d(channels, channels, 1))
        self.scale = nn.Conv1d(channels, channels, 1, bias=False, groups=channels)
        self.drop_path = DropPath(drop_path)

    def forward(self, tokens):
        if self.folded:  # norm is Identity (BatchNorm folded) or LayerNorm; scale in mlp.2
            return tokens + self.drop_path(self.mlp(self.norm(tokens)))
        return tokens + self.drop_path(self.scale(self.mlp(self.norm(tokens))))


class SpatialMix(nn.Module):
    def __init__(self, channels, grid_shape, drop_path, layer_norm=False):
        super().__init__()
        self.folded = False
        self.grid_shape = tuple(int(g) for g in grid_shape)
        self.norm = make_norm(channels, layer_norm)
        self.ffn = nn.Sequential(
            nn.Conv2d(channels, channels, 3, padding=1, groups=channels), nn.ReLU(inplace=True),
            nn.Conv2d(channels, channels, 3, padding=1, groups=channels))
        self.scale = nn.Conv1d(channels, channels, 1, bias=False, groups=channels)
        self.drop_path = DropPath(drop_path)

    def forward(self, tokens, cell, weight):
        """tokens [B, F, N]; cell [B, N] int64 in [0, H*W); weight [B, N] = occupied/(count+1e-6)."""
        b, c, n = tokens.shape
        h, w = self.grid_shape
        r = self.norm(tokens) * weight.unsqueeze(1)
        idx = cell.unsqueeze(1).expand(b, c, n)
        grid = torch.zeros((b, c, h * w), dtype=r.dtype, device=r.device).scatter_add_(2, idx, r)
        grid = self.ffn(grid.reshape(b, c, h, w)).reshape(b, c, h * w)
        if not self.folded:
            grid = self.scale(grid)
        return tokens + self.drop_path(torch.gather(grid, 2, idx))


def cell_weights(cell, occupied, num_cells):
    """Per point occupied / (number of occupied points in its cell + 1e-6); [B, N] float."""
    count = torch.zeros((cell.shape[0], num_cells), dtype=occupied.dtype, device=occupied.device)
    count.scatter_add_(1, cell, occupied)
    return occupied / (torch.gather(count, 1, cell) + 1e-6)


class WaffleIronBackbone(nn.Module):
    def __init__(self, channels, depth, grids_shape, drop_path, layer_norm=False):
        super().__init__()
        self.check_inputs = True  # bench_ref turns this off: the checks sync the GPU
        self.grids_shape = [tuple(g) for g in grids_shape]
        self.channel_mix = nn.ModuleList(
            [ChannelMix(channels, drop_path, layer_norm) for _ in range(depth)])
        self.spatial_mix = nn.ModuleList(
            [SpatialMix(channels, self.grids_shape[d % len(self.grids_shape)], drop_path,
                        layer_norm) for d in range(depth)])

    def forward(self, tokens, cells, occupied):
        p = len(self.grids_shape)
        if cells.shape[1] != p:
            raise ValueError(f"backbone: cells has {cells.shape[1]} projections, config has {p}")
        for i, (h, w) in enumerate(self.grids_shape if self.check_inputs else []):
            lo, hi = int(cells[:, i].min()), int(cells[:, i].max())
            if lo < 0 or hi >= h * w:
                raise ValueError(f"backbone: projection {i} cell indices [{lo}, {hi}] outside "
                                 f"grid {h}x{w}")
        weights = [cell_weights(cells[:, i], occupied, h * w)
                   for i, (h, w) in enumerate(self.grids_shape)]
        for d, (smix, cmix) in enumerate(zip(self.spatial_mix, self.channel_mix)):
            tokens = smix(tokens, cells[:, d % p], weights[d % p])
            tokens = cmix(tokens)
        return tokens


class Segmenter(nn.Module):
    """WaffleAndRange (classif(tokens + local)) or WaffleIron (classif(tokens))."""

    def __init__(self, cfg: ModelConfig):
        super().__init__()
        self.arch = cfg.arch
        self.embed = Embedding(cfg.size_input, cfg.channels)
        self.waffleiron = WaffleIronBackbone(cfg.channels, cfg.depth,
                                             [g for _, g in cfg.projections], cfg.drop,
                                             cfg.layer_norm)
        self.classif = nn.Conv1d(cfg.channels, cfg.nb_class, 1)

    def forward(self, feats, cells, occupied, neighbors):
        tokens, local = self.embed(feats, neighbors)
        tokens = self.waffleiron(tokens, cells, occupied)
        if self.arch == "waffleandrange":
            tokens = tokens + local
        return self.classif(tokens)


def build_model(cfg):
    return Segmenter(cfg)


def load_state(model, state):
    """Load a state dict, dropping a leading "module." (data-parallel checkpoints)."""
    state = {(k[len("module."):] if k.startswith("module.") else k): v for k, v in state.items()}
    model.load_state_dict(state, strict=True)
    return model


# ----------------------------------------------------------------------------------------------
# Inference folding ("compress"), in float64, rounded once to the model's dtype at the end.
# ----------------------------------------------------------------------------------------------
def _bn_affine(bn):
    """BatchNorm in eval mode as y = s * x + t (float64)."""
    s = bn.weight.double() / torch.sqrt(bn.running_var.double() + bn.eps)
    return s, bn.bias.double() - s * bn.running_mean.double()


def _set(param, value):
    param.data = value.to(param.dtype)


@torch.no_grad()
def fold_model(model):
    m = copy.deepcopy(model).eval()
    e = m.embed
    # Point branch: norm folded into conv1.
    s1, t1 = _bn_affine(e.norm)
    w1 = e.conv1.weight.double()
    _set(e.conv1.bias, w1[:, :, 0] @ t1 + e.conv1.bias.double())
    _set(e.conv1.weight, w1 * s1[None, :, None])
    # Local branch: rel of normalized features = s1 * rel of raw features (t1 cancels), then
    # BN2d(5) -> conv (no bias) -> BN2d(F) become one conv with bias.
    s2, t2 = _bn_affine(e.conv2[0])
    s3, t3 = _bn_affine(e.conv2[2])
    wa = e.conv2[1].weight.double()[:, :, 0, 0]
    conv = nn.Conv2d(wa.shape[1], wa.shape[0], 1, bias=True).to(e.conv2[1].weight.dtype)
    _set(conv.weight, (s3[:, None] * wa * (s1 * s2)[None, :])[:, :, None, None])
    _set(conv.bias, s3 * (wa @ t2) + t3)
    e.conv2 = nn.Sequential(conv, nn.ReLU(inplace=True), e.conv2[4])
    e.norm = nn.Identity()
    e.folded = True
    for cm in m.waffleiron.channel_mix:
        if isinstance(cm.norm, nn.BatchNorm1d):
            s, t = _bn_affine(cm.norm)
            w = cm.mlp[0].weight.double()
            _set(cm.mlp[0].bias, w[:, :, 0] @ t + cm.mlp[0].bias.double())
            _set(cm.mlp[0].weight, w * s[None, :, None])
            cm.norm = nn.Identity()
        g = cm.scale.weight.double()[:, 0, 0]
        _set(cm.mlp[2].weight, cm.mlp[2].weight.double() * g[:, None, None])
        _set(cm.mlp[2].bias, cm.mlp[2].bias.double() * g)
        cm.folded = True
    for sm in m.waffleiron.spatial_mix:
        # Its norm feeds the scatter-mean (not a linear layer: empty cells stay 0), so it stays.
        g = sm.scale.weight.double()[:, 0, 0]
        _set(sm.ffn[2].weight, sm.ffn[2].weight.double() * g[:, None, None, None])
        _set(sm.ffn[2].bias, sm.ffn[2].bias.double() * g)
        sm.folded = True
    return m


def check_folding(model, inputs, rtol=1e-4):
    """Max |folded - unfolded| / max |unfolded| on inputs; raises if above rtol."""
    with torch.no_grad():
        ref = model.eval()(*inputs)
        fol = fold_model(model)(*inputs)
    err = float((fol - ref).abs().max() / ref.abs().max().clamp_min(1e-30))
    if err > rtol:
        raise AssertionError(f"fold_model: folded logits differ by {err:.3g} relative (> {rtol})")
    return fol, err


def count_parameters(model):
    return sum(p.numel() for p in model.parameters() if p.requires_grad)


def main(argv=None):
    import argparse
    ap = argparse.ArgumentParser(description="Build the reference model from a config.")
    ap.add_argument("config")
    ap.add_argument("--arch", choices=["waffleandrange", "waffleiron"])
    a = ap.parse_args(argv)
    cfg = load_config(a.config, arch=a.arch)
    m = build_model(cfg)
    print(f"{a.config}: {cfg.arch} F={cfg.channels} L={cfg.depth} C={cfg.nb_class} "
          f"projections={cfg.projections} range_image={cfg.range_image} "
          f"layer_norm={cfg.layer_norm}: {count_parameters(m) / 1e6:.3f} M parameters")
    return 0


if __name__ == "__main__":
    sys.exit(main())
