#!/usr/bin/python3
"""Regenerates tests/fixtures/loss/*.txt: reference values from real PyTorch (float64) for the
softmax / cross-entropy, Lovasz-softmax and AdamW ops of kernels/softmax, kernels/lovasz and
kernels/adamw. Run with the system interpreter (Debian torch 1.13):

    /usr/bin/python3 tools/reference/make_loss_fixtures.py [out_dir]

The files use the shared text format of tools/reference/fixture_text.py (read by
tests/fixture_text.h): one `case` per test input, `param`s and float64 `tensor`s (labels are
stored as exact floats and converted back to int32 by the tests).

Lovasz-softmax is written from Berman et al.'s public lovasz_softmax_flat / lovasz_grad
(github.com/bermanmaxim/LovaszSoftmax, pytorch/lovasz_losses.py) with classes='present', the
batch flattened and the ignored points dropped, as WaffleIron calls it. One deliberate
difference: torch.sort(..., stable=True), so that tied errors keep point order; the loss value
does not depend on the order of ties, its gradient does, and the engine sorts stably.
Its gradient comes from torch.autograd, not from a formula.
"""
import os
import sys

import torch
import torch.nn.functional as F

from fixture_text import write_case

torch.set_default_dtype(torch.float64)
IGNORE = 255


def lovasz_grad(gt_sorted):
    """Gradient of the Lovasz extension of the Jaccard loss w.r.t. the sorted errors."""
    p = len(gt_sorted)
    gts = gt_sorted.sum()
    intersection = gts - gt_sorted.cumsum(0)
    union = gts + (1.0 - gt_sorted).cumsum(0)
    jaccard = 1.0 - intersection / union
    if p > 1:
        jaccard[1:p] = jaccard[1:p] - jaccard[0:-1]
    return jaccard


def lovasz_softmax_flat(probas, labels):
    """probas [P, C], labels [P]; classes='present'."""
    if probas.numel() == 0:
        return probas.sum() * 0.0
    losses = []
    for c in range(probas.size(1)):
        fg = (labels == c).to(probas.dtype)
        if fg.sum() == 0:
            continue
        errors = (fg - probas[:, c]).abs()
        errors_sorted, perm = torch.sort(errors, dim=0, descending=True, stable=True)
        losses.append(torch.dot(errors_sorted, lovasz_grad(fg[perm])))
    if not losses:
        return probas.sum() * 0.0
    return torch.stack(losses).mean()


def lovasz_softmax_bcn(probs, labels, ignore=IGNORE):
    """probs [B, C, N], labels [B, N]: flatten the batch, drop ignored points."""
    C = probs.shape[1]
    flat_p = probs.permute(0, 2, 1).reshape(-1, C)
    flat_l = labels.reshape(-1)
    keep = flat_l != ignore
    return lovasz_softmax_flat(flat_p[keep], flat_l[keep])


class Writer:
    def __init__(self, path):
        self.f = open(path, "w")

    def case(self, name, params, tensors):
        write_case(self.f, name, params, tensors)

    def close(self):
        self.f.close()


def labels_with(shape, classes, ignore_frac, gen, absent=(), ignore=IGNORE):
    lab = torch.randint(0, classes, shape, generator=gen)
    for a in absent:
        lab[lab == a] = (a + 1) % classes
    lab[torch.rand(shape, generator=gen) < ignore_frac] = ignore
    return lab.to(torch.int32)


def softmax_fixtures(out):
    g = torch.Generator().manual_seed(11)
    w = Writer(os.path.join(out, "softmax.txt"))
    # softmax and log_softmax, with the gradient of sum(y * up) for a random upstream up
    for tag, x in (("odd", torch.randn(2, 5, 7, generator=g) * 2.0),
                   ("big", torch.randn(1, 4, 6, generator=g) * 300.0 + 700.0)):  # exp() overflows naively
        up = torch.randn(x.shape, generator=g)
        t = {"x": x, "up": up}
        for name, fn in (("sm", F.softmax), ("lsm", F.log_softmax)):
            xr = x.clone().requires_grad_(True)
            y = fn(xr, dim=1)
            (y * up).sum().backward()
            t[name + "_y"] = y
            t[name + "_grad"] = xr.grad
        w.case("softmax_" + tag, {}, t)
    # cross-entropy: ignored points, an absent class (4), B = 2; then ignore_index inside [0, C)
    cases = (("odd", torch.randn(2, 5, 7, generator=g) * 2.0, labels_with((2, 7), 5, 0.25, g, absent=(4,)), IGNORE),
             ("ign3", torch.randn(1, 5, 9, generator=g), labels_with((1, 9), 5, 0.0, g), 3),
             ("big", torch.randn(2, 3, 4, generator=g) * 300.0 - 500.0, labels_with((2, 4), 3, 0.2, g), IGNORE))
    for tag, x, lab, ign in cases:
        xr = x.clone().requires_grad_(True)
        loss = F.cross_entropy(xr, lab.long(), ignore_index=ign, reduction="mean")
        loss.backward()
        w.case("ce_" + tag, {"ignore": ign}, {"logits": x, "labels": lab, "loss": loss, "grad": xr.grad})
    # What PyTorch does when every label is ignored (the engine returns 0 instead): recorded.
    allign = F.cross_entropy(torch.randn(1, 3, 4, generator=g), torch.full((1, 4), IGNORE), ignore_index=IGNORE)
    w.case("ce_all_ignored", {"torch_isnan": int(torch.isnan(allign))}, {})
    w.close()


def lovasz_fixtures(out):
    g = torch.Generator().manual_seed(22)
    w = Writer(os.path.join(out, "lovasz.txt"))

    def put_case(tag, probs, lab):
        pr = probs.clone().requires_grad_(True)
        loss = lovasz_softmax_bcn(pr, lab.long())
        loss.backward()
        w.case("lv_" + tag, {}, {"probs": probs, "labels": lab, "loss": loss, "grad": pr.grad})

    # softmax probabilities, ignored points, class 2 absent, B = 2
    put_case("odd", F.softmax(torch.randn(2, 5, 9, generator=g) * 1.5, dim=1),
             labels_with((2, 9), 5, 0.2, g, absent=(2,)))
    # every error tied with others: probabilities on a 1/8 grid (exact in binary)
    q = torch.randint(1, 8, (1, 3, 12), generator=g).to(torch.float64) / 8.0
    put_case("ties", q, labels_with((1, 12), 3, 0.0, g))
    # the second sample wholly ignored
    lab = labels_with((2, 6), 4, 0.1, g)
    lab[1] = IGNORE
    put_case("b2", F.softmax(torch.randn(2, 4, 6, generator=g), dim=1), lab)
    # one valid point
    lab = torch.full((1, 5), IGNORE, dtype=torch.int32)
    lab[0, 3] = 1
    put_case("single", F.softmax(torch.randn(1, 3, 5, generator=g), dim=1), lab)
    # a larger case, 19 classes
    put_case("c19", F.softmax(torch.randn(1, 19, 400, generator=g) * 2.0, dim=1), labels_with((1, 400), 19, 0.1, g))
    w.close()


def adamw_fixtures(out):
    g = torch.Generator().manual_seed(33)
    w = Writer(os.path.join(out, "adamw.txt"))
    configs = (("aw1", (3, 7), dict(lr=1e-2, betas=(0.9, 0.999), eps=1e-8, weight_decay=5e-2)),
               ("aw2", (11,), dict(lr=2e-3, betas=(0.8, 0.99), eps=1e-6, weight_decay=3e-3)))
    for tag, shape, hp in configs:
        p = torch.randn(shape, generator=g).requires_grad_(True)
        params = {"lr": hp["lr"], "beta1": hp["betas"][0], "beta2": hp["betas"][1], "eps": hp["eps"],
                  "weight_decay": hp["weight_decay"]}
        t = {"p0": p.detach().clone()}
        opt = torch.optim.AdamW([p], foreach=False, amsgrad=False, **hp)
        for step in range(1, 6):
            grad = torch.randn(shape, generator=g)
            p.grad = grad.clone()
            opt.step()
            st = opt.state[p]
            t["g%d" % step] = grad
            t["p%d" % step] = p.detach().clone()
            t["m%d" % step] = st["exp_avg"].clone()
            t["v%d" % step] = st["exp_avg_sq"].clone()
        w.case(tag, params, t)
    w.close()


def main():
    out = sys.argv[1] if len(sys.argv) > 1 else os.path.join(os.path.dirname(__file__), "..", "..", "tests",
                                                              "fixtures", "loss")
    os.makedirs(out, exist_ok=True)
    softmax_fixtures(out)
    lovasz_fixtures(out)
    adamw_fixtures(out)


if __name__ == "__main__":
    main()
