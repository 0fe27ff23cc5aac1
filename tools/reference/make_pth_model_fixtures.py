#!/usr/bin/python3
"""torch.save checkpoints of the reference network, for the converter's end-to-end tests.

  /usr/bin/python3 tools/reference/make_pth_model_fixtures.py

Reads the model fixtures (tests/fixtures/model/<case>.weights.safetensors, made by
make_fixtures.py) and saves them the ways users' checkpoints arrive, in the authors' dict
{"epoch", "net", "optim", "scheduler", "scaler", "best_miou"} with a real AdamW/LambdaLR state:
  tests/fixtures/model/pth/war_l8_f64.pth              WaffleAndRange L8, saved the default way
  tests/fixtures/model/pth/war_l8_f64_module_cuda.pth  "module." keys, storages tagged cuda:0
                                                      (as a GPU-resident, DataParallel model)
  tests/fixtures/model/pth/war_l8_f64_fp16.pth         every float tensor in float16
  tests/fixtures/model/pth/war_l8_f64_fp16.logits.safetensors  the reference's logits with the
                                                      fp16-rounded weights (fp32 compute)
  tests/fixtures/model/pth/wi_l8_f64.pth               WaffleIron L8
  tests/fixtures/model/pth/wi_l4_f32_ln.pth            WaffleIron L4 with LayerNorm (a 2nd depth)
The logits to compare against are the model fixtures' own (<case>.io.safetensors), except fp16.
"""
import collections
import copy
import math
import os
import sys

import numpy as np
import torch

HERE = os.path.dirname(os.path.abspath(__file__))
REPO = os.path.dirname(os.path.dirname(HERE))
sys.path.insert(0, HERE)
import safetensors_io as st  # noqa: E402
import waffle_ref as wr  # noqa: E402

MODEL = os.path.join(REPO, "tests", "fixtures", "model")
OUT = os.path.join(MODEL, "pth")


def load_case(case):
    cfg = wr.load_config(os.path.join(MODEL, case + ".yaml"))
    tensors, _ = st.read(os.path.join(MODEL, case + ".weights.safetensors"))
    sd = collections.OrderedDict((k, torch.from_numpy(np.array(v))) for k, v in tensors.items())
    net = wr.build_model(cfg)
    wr.load_state(net, sd)
    return cfg, net


def training_state(net):
    """A real AdamW + LambdaLR state after two steps on a copy (the saved weights stay as loaded)."""
    twin = copy.deepcopy(net)
    opt = torch.optim.AdamW(twin.parameters(), lr=2e-3, weight_decay=3e-3)
    sched = torch.optim.lr_scheduler.LambdaLR(
        opt, lambda it: (it + 1) / 4 if it < 4 else 0.5 * (1 + math.cos(math.pi * (it - 4) / 41)))
    for _ in range(2):
        opt.zero_grad()
        sum((p ** 2).sum() for p in twin.parameters()).backward()
        opt.step()
        sched.step()
    return opt.state_dict(), sched.state_dict()


def checkpoint(net, state):
    optim, sched = training_state(net)
    return {"epoch": 17, "net": state, "optim": optim, "scheduler": sched, "scaler": None,
            "best_miou": 0.4321}


def save_tagged_cuda(obj, path):
    """torch.save as from a GPU: storages tagged 'cuda:0' (there is no GPU here)."""
    tag = {"on": True}
    torch.serialization.register_package(1, lambda s: "cuda:0" if tag["on"] else None,
                                         lambda s, loc: s if loc == "cuda:0" else None)
    try:
        torch.save(obj, path)
    finally:
        tag["on"] = False


def main():
    torch.manual_seed(0)
    torch.set_num_threads(1)
    os.makedirs(OUT, exist_ok=True)
    for case in ("war_l8_f64", "wi_l8_f64", "wi_l4_f32_ln"):
        cfg, net = load_case(case)
        torch.save(checkpoint(net, net.state_dict()), os.path.join(OUT, case + ".pth"))
        if case != "war_l8_f64":
            continue
        prefixed = collections.OrderedDict(("module." + k, v) for k, v in net.state_dict().items())
        save_tagged_cuda(checkpoint(net, prefixed), os.path.join(OUT, case + "_module_cuda.pth"))
        half = collections.OrderedDict((k, v.half() if v.is_floating_point() else v)
                                       for k, v in net.state_dict().items())
        torch.save(checkpoint(net, half), os.path.join(OUT, case + "_fp16.pth"))
        rounded = wr.build_model(cfg)
        wr.load_state(rounded, collections.OrderedDict((k, v.float() if v.is_floating_point() else v)
                                                       for k, v in half.items()))
        io, _ = st.read(os.path.join(MODEL, case + ".io.safetensors"))
        inputs = [torch.from_numpy(np.array(io[k])) for k in ("feats", "cells", "occupied", "neighbors")]
        inputs[1] = inputs[1].long()
        inputs[3] = inputs[3].long()
        with torch.no_grad():
            logits = rounded.eval()(*inputs)
        st.write(os.path.join(OUT, case + "_fp16.logits.safetensors"), {"logits": logits.numpy()},
                 {"format": "waffle-io-1", "case": case + "_fp16", "torch": torch.__version__})
    print("wrote", sorted(os.listdir(OUT)))


if __name__ == "__main__":
    main()
