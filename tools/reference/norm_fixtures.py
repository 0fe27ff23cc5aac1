"""PyTorch reference values for batch_norm and layer_norm (tests/test_norm.cpp).

Run with the system interpreter that has torch (Debian's torch 1.13):
    /usr/bin/python3 tools/reference/norm_fixtures.py
Writes tests/fixtures/norm/batch_norm.txt and layer_norm.txt: inputs, the outputs, the
running statistics after the call, and the gradients of sum(y * u) for a random upstream u,
all computed in float64 by torch.nn.functional.batch_norm / layer_norm.
"""
import os

import torch
import torch.nn.functional as F

from fixture_text import write_case

ROOT = os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "..")
OUT = os.path.join(ROOT, "tests", "fixtures", "norm")


def batch_norm_case(f, name, shape, training, affine, momentum, eps, gen):
    C = shape[1]
    x = torch.randn(*shape, generator=gen, dtype=torch.float64) * 1.5 + 0.7
    rm = torch.randn(C, generator=gen, dtype=torch.float64)
    rv = torch.rand(C, generator=gen, dtype=torch.float64) * 1.5 + 0.5
    w = torch.randn(C, generator=gen, dtype=torch.float64) if affine else None
    b = torch.randn(C, generator=gen, dtype=torch.float64) if affine else None
    u = torch.randn(*shape, generator=gen, dtype=torch.float64)
    tensors = {"x": x.clone(), "running_mean": rm.clone(), "running_var": rv.clone()}
    if affine:
        tensors["weight"] = w.clone()
        tensors["bias"] = b.clone()
    tensors["u"] = u
    xg = x.clone().requires_grad_(True)
    wg = w.clone().requires_grad_(True) if affine else None
    bg = b.clone().requires_grad_(True) if affine else None
    y = F.batch_norm(xg, rm, rv, wg, bg, training=training, momentum=momentum, eps=eps)
    (y * u).sum().backward()
    tensors["y"] = y
    tensors["running_mean_after"] = rm  # updated in place by torch in training
    tensors["running_var_after"] = rv
    tensors["dx"] = xg.grad
    if affine:
        tensors["dweight"] = wg.grad
        tensors["dbias"] = bg.grad
    params = {"training": int(training), "affine": int(affine), "momentum": momentum, "eps": eps}
    write_case(f, name, params, tensors)


def layer_norm_case(f, name, shape, affine, eps, gen):
    C = shape[1]
    x = torch.randn(*shape, generator=gen, dtype=torch.float64) * 2.0 - 0.3
    w = torch.randn(C, generator=gen, dtype=torch.float64) if affine else None
    b = torch.randn(C, generator=gen, dtype=torch.float64) if affine else None
    u = torch.randn(*shape, generator=gen, dtype=torch.float64)
    tensors = {"x": x.clone()}
    if affine:
        tensors["weight"] = w.clone()
        tensors["bias"] = b.clone()
    tensors["u"] = u
    xg = x.clone().requires_grad_(True)
    wg = w.clone().requires_grad_(True) if affine else None
    bg = b.clone().requires_grad_(True) if affine else None
    # Over channels of [B, C, N]: move C last, normalize, move it back.
    y = F.layer_norm(xg.transpose(1, 2), (C,), wg, bg, eps).transpose(1, 2)
    (y * u).sum().backward()
    tensors["y"] = y
    tensors["dx"] = xg.grad
    if affine:
        tensors["dweight"] = wg.grad
        tensors["dbias"] = bg.grad
    write_case(f, name, {"affine": int(affine), "eps": eps}, tensors)


def main():
    os.makedirs(OUT, exist_ok=True)
    gen = torch.Generator().manual_seed(20240611)
    with open(os.path.join(OUT, "batch_norm.txt"), "w") as f:
        batch_norm_case(f, "bn1d_train_affine", (2, 3, 5), True, True, 0.1, 1e-5, gen)
        batch_norm_case(f, "bn1d_eval_affine", (2, 3, 5), False, True, 0.1, 1e-5, gen)
        batch_norm_case(f, "bn2d_train_affine", (2, 3, 4, 3), True, True, 0.1, 1e-5, gen)
        batch_norm_case(f, "bn2d_eval_affine", (3, 2, 2, 5), False, True, 0.1, 1e-5, gen)
        batch_norm_case(f, "bn1d_train_noaffine", (4, 2, 3), True, False, 0.3, 1e-3, gen)
        batch_norm_case(f, "bn2d_train_noaffine", (1, 4, 3, 5), True, False, 0.1, 1e-5, gen)
        batch_norm_case(f, "bn2d_eval_noaffine", (2, 3, 2, 2), False, False, 0.1, 1e-3, gen)
    with open(os.path.join(OUT, "layer_norm.txt"), "w") as f:
        layer_norm_case(f, "ln_affine", (2, 5, 7), True, 1e-5, gen)
        layer_norm_case(f, "ln_noaffine", (3, 4, 2), False, 1e-3, gen)
        layer_norm_case(f, "ln_affine_one_point", (1, 6, 1), True, 1e-5, gen)


if __name__ == "__main__":
    main()
