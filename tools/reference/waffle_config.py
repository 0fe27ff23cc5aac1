#!/usr/bin/python3
"""Loader for the authors' YAML model configs (SPEC section 4), used by the waffle reference.

Keys read: waffleiron.{nb_channels, depth, fov_xyz, dim_proj, grids_size, drop},
classif.nb_class, embedding.{input_feat, size_input, neighbors, voxel_size}; everything else is kept
verbatim in ModelConfig.raw (dataloader, augmentations, loss, optim, scheduler).
- fov_xyz: two rows [min], [max]; a row may hold a 4th value (WaffleAndRange files): ignored.
- dim_proj (SPEC convention): 3 / 2 / 1 = project along z / y / x, 0 = the range image.
  The valeoai WaffleIron files write 2 / 1 / 0 for along z / y / x (0-based axis); pass
  dim_proj_convention="waffleiron" to read those. SPEC wins by default.
- Optional extensions (ours, never in the authors' files):
    waffleiron.range_image: {height, width, fov_up, fov_down}   (degrees; defaults 32, 1024,
        +10, -30: the released WaffleAndRange code's hard-coded values, whatever the dataset)
    waffleiron.layer_norm: true    (LayerNorm over channels in the backbone instead of BatchNorm;
        the name of the authors' Segmenter/WaffleIron constructor argument)
- Architecture: "waffleandrange" (head classif(tokens + local)) when a range projection is present,
  else "waffleiron" (head classif(tokens)); override with arch=.
"""
from dataclasses import dataclass, field

import yaml

RANGE_DEFAULT = {"height": 32, "width": 1024, "fov_up": 10.0, "fov_down": -30.0}
_SPEC_PROJ = {3: "z", 2: "y", 1: "x", 0: "range"}
_WI_PROJ = {2: "z", 1: "y", 0: "x"}


@dataclass
class ModelConfig:
    arch: str
    channels: int
    depth: int
    nb_class: int
    size_input: int
    neighbors: int
    voxel_size: float
    fov_lo: tuple
    fov_hi: tuple
    projections: list            # [(kind, (G0, G1))], kind in z | y | x | range, config order
    drop: float
    layer_norm: bool
    range_image: dict
    input_feat: list
    raw: dict = field(default_factory=dict)
    text: str = ""

    @property
    def num_proj(self):
        return len(self.projections)


def _need(d, key, where):
    if not isinstance(d, dict) or key not in d:
        raise ValueError(f"config: missing key {where}.{key}")
    return d[key]


def parse_config(text, arch=None, dim_proj_convention="spec"):
    raw = yaml.safe_load(text)
    if not isinstance(raw, dict):
        raise ValueError("config: top level must be a mapping")
    wi = _need(raw, "waffleiron", "")
    emb = _need(raw, "embedding", "")
    cls = _need(raw, "classif", "")
    fov = _need(wi, "fov_xyz", "waffleiron")
    if len(fov) != 2 or any(len(r) < 3 for r in fov):
        raise ValueError(f"config: waffleiron.fov_xyz must be two rows of >= 3 values, got {fov}")
    lo = tuple(float(v) for v in fov[0][:3])
    hi = tuple(float(v) for v in fov[1][:3])
    for a in range(3):
        if not lo[a] < hi[a]:
            raise ValueError(f"config: fov_xyz min {lo[a]} must be < max {hi[a]} on axis {a}")
    dims = list(_need(wi, "dim_proj", "waffleiron"))
    grids = [tuple(int(g) for g in gs) for gs in _need(wi, "grids_size", "waffleiron")]
    if len(dims) != len(grids):
        raise ValueError(f"config: {len(dims)} dim_proj entries but {len(grids)} grids_size")
    table = {"spec": _SPEC_PROJ, "waffleiron": _WI_PROJ}[dim_proj_convention]
    projections = []
    for d, g in zip(dims, grids):
        if int(d) not in table:
            raise ValueError(f"config: dim_proj value {d} unknown ({dim_proj_convention} "
                             f"convention accepts {sorted(table)})")
        if len(g) != 2 or min(g) <= 0:
            raise ValueError(f"config: grid {g} must be two positive sizes")
        projections.append((table[int(d)], g))
    rng = dict(RANGE_DEFAULT)
    rng.update(wi.get("range_image") or {})
    rng = {"height": int(rng["height"]), "width": int(rng["width"]),
           "fov_up": float(rng["fov_up"]), "fov_down": float(rng["fov_down"])}
    for kind, g in projections:
        if kind == "range" and rng["height"] * rng["width"] > g[0] * g[1]:
            hint = ("; dim_proj has no 3: if this is a valeoai WaffleIron file (2/1/0 = along "
                    "z/y/x), read it with dim_proj_convention='waffleiron'"
                    if 3 not in [int(d) for d in dims] else "")
            raise ValueError(f"config: range image {rng['height']}x{rng['width']} does not fit "
                             f"the range grid {g[0]}x{g[1]}{hint}")
    has_range = any(k == "range" for k, _ in projections)
    if arch is None:
        arch = "waffleandrange" if has_range else "waffleiron"
    if arch not in ("waffleandrange", "waffleiron"):
        raise ValueError(f"config: unknown architecture {arch}")
    return ModelConfig(
        arch=arch,
        channels=int(_need(wi, "nb_channels", "waffleiron")),
        depth=int(_need(wi, "depth", "waffleiron")),
        nb_class=int(_need(cls, "nb_class", "classif")),
        size_input=int(_need(emb, "size_input", "embedding")),
        neighbors=int(_need(emb, "neighbors", "embedding")),
        voxel_size=float(_need(emb, "voxel_size", "embedding")),
        fov_lo=lo, fov_hi=hi, projections=projections,
        drop=float(wi.get("drop", 0.0) or 0.0),
        layer_norm=bool(wi.get("layer_norm", False)),
        range_image=rng,
        input_feat=list(emb.get("input_feat", ["intensity", "xyz", "radius"])),
        raw=raw, text=text)


def load_config(path, arch=None, dim_proj_convention="spec"):
    with open(path) as f:
        return parse_config(f.read(), arch=arch, dim_proj_convention=dim_proj_convention)
