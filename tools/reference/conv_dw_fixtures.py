"""PyTorch reference values for conv_dw3x3 (tests/test_conv_dw.cpp).

Run with the system interpreter that has torch (Debian's torch 1.13):
    /usr/bin/python3 tools/reference/conv_dw_fixtures.py
Writes tests/fixtures/conv_dw/conv_dw3x3.txt: inputs, the output of
torch.nn.functional.conv2d(x, w, bias, padding=1, groups=C) and the gradients of sum(y * u)
for a random upstream u, in float64.
"""
import os

import torch
import torch.nn.functional as F

from fixture_text import write_case

ROOT = os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "..")
OUT = os.path.join(ROOT, "tests", "fixtures", "conv_dw")


def conv_case(f, name, shape, bias, gen):
    C = shape[1]
    x = torch.randn(*shape, generator=gen, dtype=torch.float64)
    w = torch.randn(C, 1, 3, 3, generator=gen, dtype=torch.float64)
    b = torch.randn(C, generator=gen, dtype=torch.float64) if bias else None
    u = torch.randn(*shape, generator=gen, dtype=torch.float64)
    tensors = {"x": x.clone(), "weight": w.clone()}
    if bias:
        tensors["bias"] = b.clone()
    tensors["u"] = u
    xg, wg = x.clone().requires_grad_(True), w.clone().requires_grad_(True)
    bg = b.clone().requires_grad_(True) if bias else None
    y = F.conv2d(xg, wg, bg, stride=1, padding=1, groups=C)
    (y * u).sum().backward()
    tensors["y"] = y
    tensors["dx"] = xg.grad
    tensors["dweight"] = wg.grad
    if bias:
        tensors["dbias"] = bg.grad
    write_case(f, name, {"bias": int(bias)}, tensors)


def main():
    os.makedirs(OUT, exist_ok=True)
    gen = torch.Generator().manual_seed(20240612)
    with open(os.path.join(OUT, "conv_dw3x3.txt"), "w") as f:
        conv_case(f, "dw_bias", (2, 3, 6, 5), True, gen)
        conv_case(f, "dw_nobias", (1, 2, 4, 7), False, gen)
        conv_case(f, "dw_row", (1, 2, 1, 4), True, gen)
        conv_case(f, "dw_col", (2, 1, 5, 1), True, gen)
        conv_case(f, "dw_1x1", (1, 2, 1, 1), True, gen)


if __name__ == "__main__":
    main()
