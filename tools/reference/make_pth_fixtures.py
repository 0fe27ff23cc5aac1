#!/usr/bin/python3
"""Writes the checkpoint-reader fixtures into tests/fixtures/pth/ (run with Debian's
/usr/bin/python3, which has torch 1.13 and numpy).

Valid checkpoints are written by real torch.save, the default way, with the SPEC section 4 key
names and shapes at tiny width (F=8, depth 2 and 3, 5 classes). Each valid NAME.pth comes with
NAME.expected.safetensors: the tensors the reader must produce (contiguous, 'module.' stripped),
written here with numpy bytes and a hand-made header, independently of torch's serializer.
Its __metadata__ records epoch, best_miou, the state dict key and the other top-level entries.
Variants: both depths; authors' dict (real AdamW + LambdaLR state) and bare state dict; a
'module.' prefix; fp16; bf16; location 'cuda:0'; strided views with storage offsets; shared
storages; int/bool dtypes; an nn.Parameter (_rebuild_parameter); a 0-dim tensor metric and a None
entry; ZIP64 (two ways); an 'archive/' prefix. Refusals: legacy format,
os.system, builtins.eval, truncated, storage shorter than its tensor, short storage entry,
deflate-compressed entries, big-endian byteorder, no state dict, a non-tensor state dict entry.
Also writes dtypes.safetensors (every dtype, values from a formula the C++ test recomputes),
scalars.pkl (torch.device and numpy scalars as CPython pickles them) and fuzz seeds (raw
data.pkl pickles) into tests/fuzz/seeds/. legacy.pth differs between runs (torch names legacy
storages by object id); everything else is byte-for-byte reproducible.
"""
import collections
import io
import json
import math
import os
import pickle
import struct
import sys
import zipfile
import zlib

import numpy as np
import torch
import torch.nn as nn

ROOT = os.path.abspath(os.path.join(os.path.dirname(__file__), "..", ".."))
OUT = os.path.join(ROOT, "tests", "fixtures", "pth")
SEEDS = os.path.join(ROOT, "tests", "fuzz", "seeds")


# ---------------------------------------------------------------- the network's state dict
class Embed(nn.Module):
    def __init__(self, F):
        super().__init__()
        self.norm = nn.BatchNorm1d(5)
        self.conv1 = nn.Conv1d(5, F, 1)
        self.conv2 = nn.Sequential(nn.BatchNorm2d(5), nn.Conv2d(5, F, 1, bias=False),
                                   nn.BatchNorm2d(F), nn.ReLU(), nn.Conv2d(F, F, 1, bias=False))
        self.final = nn.Conv1d(2 * F, F, 1)


class ChannelMix(nn.Module):
    def __init__(self, F):
        super().__init__()
        self.norm = nn.BatchNorm1d(F)
        self.mlp = nn.Sequential(nn.Conv1d(F, F, 1), nn.ReLU(), nn.Conv1d(F, F, 1))
        self.scale = nn.Conv1d(F, F, 1, bias=False, groups=F)


class SpatialMix(nn.Module):
    def __init__(self, F):
        super().__init__()
        self.norm = nn.BatchNorm1d(F)
        self.ffn = nn.Sequential(nn.Conv2d(F, F, 3, padding=1, groups=F), nn.ReLU(),
                                 nn.Conv2d(F, F, 3, padding=1, groups=F))
        self.scale = nn.Conv1d(F, F, 1, bias=False, groups=F)


class Backbone(nn.Module):
    def __init__(self, F, L):
        super().__init__()
        self.channel_mix = nn.ModuleList([ChannelMix(F) for _ in range(L)])
        self.spatial_mix = nn.ModuleList([SpatialMix(F) for _ in range(L)])


class Net(nn.Module):
    def __init__(self, F, L, C):
        super().__init__()
        self.embed = Embed(F)
        self.waffleiron = Backbone(F, L)
        self.classif = nn.Conv1d(F, C, 1)


def make_net(F, L, C, seed):
    torch.manual_seed(seed)
    net = Net(F, L, C)
    with torch.no_grad():
        for m in net.modules():
            if isinstance(m, (nn.BatchNorm1d, nn.BatchNorm2d)):
                m.weight.normal_()
                m.bias.normal_()
                m.running_mean.normal_()
                m.running_var.uniform_(0.5, 2.0)
                m.num_batches_tracked.fill_(1000 + seed)
    return net


def train_state(net, epochs_done):
    """A real AdamW + LambdaLR state after a few steps (SPEC section 5 recipe)."""
    opt = torch.optim.AdamW(net.parameters(), lr=2e-3, weight_decay=3e-3)
    warm, total = 4, 45

    def lr_lambda(it):
        if it < warm:
            return (it + 1) / warm
        return 5e-3 + 0.5 * (1 - 5e-3) * (1 + math.cos(math.pi * (it - warm) / (total - warm)))

    sched = torch.optim.lr_scheduler.LambdaLR(opt, lr_lambda)
    for _ in range(epochs_done):
        opt.zero_grad()
        loss = sum((p.float() ** 2).sum() for p in net.parameters())
        loss.backward()
        opt.step()
        sched.step()
    opt.zero_grad(set_to_none=True)
    # What a CUDA GradScaler's state_dict() holds (there is no GPU here to make a real one).
    scaler = {"scale": 65536.0, "growth_factor": 2.0, "backoff_factor": 0.5,
              "growth_interval": 2000, "_growth_tracker": 0}
    return opt.state_dict(), sched.state_dict(), scaler


def authors_checkpoint(net, epoch, best_miou, state=None):
    optim, sched, scaler = train_state(net, 2)
    return {"epoch": epoch, "net": net.state_dict() if state is None else state, "optim": optim,
            "scheduler": sched, "scaler": scaler, "best_miou": best_miou}


# ---------------------------------------------------------------- expected tensors
def write_safetensors(path, tensors, metadata):
    """Our format, written by hand: numpy bytes + JSON header padded to a multiple of 8."""
    header, blobs, at = {}, [], 0
    if metadata:
        header["__metadata__"] = {k: str(v) for k, v in metadata.items()}
    for name, (dtype, shape, raw) in tensors.items():
        header[name] = {"dtype": dtype, "shape": list(shape), "data_offsets": [at, at + len(raw)]}
        blobs.append(raw)
        at += len(raw)
    h = json.dumps(header, separators=(",", ":")).encode()
    h += b" " * ((8 - len(h) % 8) % 8)
    with open(path, "wb") as f:
        f.write(struct.pack("<Q", len(h)) + h + b"".join(blobs))


def tensor_record(t):
    t = t.detach().contiguous()
    if t.dtype == torch.bfloat16:
        return "BF16", tuple(t.shape), t.view(torch.int16).numpy().tobytes()
    a = t.numpy()
    kinds = {np.float32: "F32", np.float16: "F16", np.float64: "F64", np.int64: "I64",
             np.int32: "I32", np.uint8: "U8", np.bool_: "U8"}
    return kinds[a.dtype.type], a.shape, np.ascontiguousarray(a).astype(
        np.uint8 if a.dtype == np.bool_ else a.dtype).tobytes()


def save_valid(name, obj, state, state_key, save=torch.save, strip=True):
    """Writes NAME.pth with `save` and NAME.expected.safetensors from `state`."""
    path = os.path.join(OUT, name + ".pth")
    save(obj, path)
    expected = collections.OrderedDict()
    for k, v in state.items():
        expected[k[7:] if strip and k.startswith("module.") else k] = tensor_record(v)
    meta = {"state_dict_key": state_key}
    if state_key:
        meta["entries"] = ",".join(k for k in obj if k != state_key)
        if "epoch" in obj:
            meta["epoch"] = obj["epoch"]
        if "best_miou" in obj:
            meta["best_miou"] = repr(float(obj["best_miou"]))
    write_safetensors(os.path.join(OUT, name + ".expected.safetensors"), expected, meta)
    # Self-check: torch reads back exactly what we expect.
    back = torch.load(path, map_location="cpu")
    sd = back[state_key] if state_key else back
    assert list(sd.keys()) == list(state.keys()), name
    for k in state:
        assert torch.equal(sd[k], state[k]), (name, k)
    return path


# ---------------------------------------------------------------- zip repacking
def read_entries(path):
    with zipfile.ZipFile(path) as z:
        return [(i.filename, z.read(i.filename)) for i in z.infolist()]


def rename_prefix(entries, new_prefix):
    return [(new_prefix + "/" + n.split("/", 1)[1], d) for n, d in entries]


def write_pyzip(path, entries, compression=zipfile.ZIP_STORED, force_zip64=False):
    with zipfile.ZipFile(path, "w", compression=compression) as z:
        for n, d in entries:
            info = zipfile.ZipInfo(n, (1980, 1, 1, 0, 0, 0))
            info.compress_type = compression
            with z.open(info, "w", force_zip64=force_zip64) as f:
                f.write(d)


def write_zip64(path, entries):
    """Every record in its ZIP64 form: saturated 32-bit fields, 0x0001 extra fields in local and
    central headers, the ZIP64 end record and its locator."""
    out, central = bytearray(), bytearray()
    for n, d in entries:
        name, crc, off = n.encode(), zlib.crc32(d), len(out)
        out += struct.pack("<IHHHHHIIIHH", 0x04034b50, 45, 0, 0, 0, 0x21, crc,
                           0xFFFFFFFF, 0xFFFFFFFF, len(name), 20)
        out += name + struct.pack("<HHQQ", 1, 16, len(d), len(d)) + d
        central += struct.pack("<IHHHHHHIIIHHHHHII", 0x02014b50, 45, 45, 0, 0, 0, 0x21, crc,
                               0xFFFFFFFF, 0xFFFFFFFF, len(name), 28, 0, 0, 0, 0, 0xFFFFFFFF)
        central += name + struct.pack("<HHQQQ", 1, 24, len(d), len(d), off)
    cd_off = len(out)
    out += central
    rec = len(out)
    out += struct.pack("<IQHHIIQQQQ", 0x06064b50, 44, 45, 45, 0, 0, len(entries), len(entries),
                       len(central), cd_off)
    out += struct.pack("<IIQI", 0x07064b50, 0, rec, 1)
    out += struct.pack("<IHHHHIIH", 0x06054b50, 0, 0, 0xFFFF, 0xFFFF, 0xFFFFFFFF, 0xFFFFFFFF, 0)
    with open(path, "wb") as f:
        f.write(out)


# ---------------------------------------------------------------- hand-made pickles
class FakeStorage:
    def __init__(self, cls, key, numel, location="cpu"):
        self.cls, self.key, self.numel, self.location = cls, key, numel, location


class FakeTensor:
    """Pickles exactly like a torch tensor, with whatever size/stride we ask for."""
    def __init__(self, storage, offset, size, stride):
        self.args = (storage, offset, tuple(size), tuple(stride), False, collections.OrderedDict())

    def __reduce_ex__(self, proto):
        return (torch._utils._rebuild_tensor_v2, self.args)


class TorchLikePickler(pickle.Pickler):
    def persistent_id(self, obj):
        if isinstance(obj, FakeStorage):
            return ("storage", obj.cls, obj.key, obj.location, obj.numel)
        return None


def craft_pth(path, pkl, storages, prefix="crafted"):
    entries = [(prefix + "/data.pkl", pkl)]
    entries += [(prefix + "/data/" + k, v) for k, v in storages.items()]
    entries.append((prefix + "/version", b"3\n"))
    write_pyzip(path, entries)


def torch_like_pickle(obj):
    buf = io.BytesIO()
    TorchLikePickler(buf, protocol=2).dump(obj)
    return buf.getvalue()


class Evil:
    def __init__(self, fn, arg):
        self.fn, self.arg = fn, arg

    def __reduce__(self):
        return (self.fn, (self.arg,))


# ---------------------------------------------------------------- main
def main():
    os.makedirs(OUT, exist_ok=True)
    os.makedirs(SEEDS, exist_ok=True)
    for f in os.listdir(OUT):
        os.remove(os.path.join(OUT, f))
    F, C = 8, 5

    # Authors' checkpoints, WaffleAndRange at depth 2 and WaffleIron at depth 3 (the state dict
    # layout is the same for both heads; the skip connection has no parameters).
    net2 = make_net(F, 2, C, seed=1)
    ck = authors_checkpoint(net2, 12, np.float64(0.5173))  # numpy scalar, as a metric often is
    war = save_valid("war_f8_l2", ck, ck["net"], "net")
    net3 = make_net(F, 3, C, seed=2)
    ck3 = authors_checkpoint(net3, 44, 0.6125)
    save_valid("wi_f8_l3", ck3, ck3["net"], "net")

    sd = make_net(F, 2, C, seed=3).state_dict()
    save_valid("bare_state_dict", sd, sd, "")

    net = make_net(F, 2, C, seed=4)
    mod = collections.OrderedDict(("module." + k, v) for k, v in net.state_dict().items())
    ck = authors_checkpoint(net, 3, 0.25, state=mod)
    save_valid("module_prefix", ck, mod, "net")

    net = make_net(F, 2, C, seed=5).half()
    ck = authors_checkpoint(make_net(F, 2, C, seed=5), 5, 0.125, state=net.state_dict())
    save_valid("fp16", ck, ck["net"], "net")

    sd = make_net(F, 2, C, seed=6).to(torch.bfloat16).state_dict()
    save_valid("bf16", sd, sd, "")

    # Location 'cuda:0' without a GPU: a tagger that runs before torch's own.
    tag = {"on": False}
    torch.serialization.register_package(1, lambda s: "cuda:0" if tag["on"] else None,
                                         lambda s, loc: s if loc == "cuda:0" else None)
    net = make_net(F, 2, C, seed=7)
    ck = authors_checkpoint(net, 9, 0.375)

    def save_cuda(obj, path):
        tag["on"] = True
        try:
            torch.save(obj, path)
        finally:
            tag["on"] = False

    save_valid("cuda_location", ck, ck["net"], "net", save=save_cuda)
    with zipfile.ZipFile(os.path.join(OUT, "cuda_location.pth")) as z:
        assert b"cuda:0" in z.read("cuda_location/data.pkl")

    base = torch.arange(60, dtype=torch.float32).reshape(6, 10) * 0.5 - 7
    views = collections.OrderedDict([
        ("view", base[1:5, 2:9:2]),          # storage offset 12, strides (10, 2)
        ("transposed", base.t()),            # strides (1, 10)
        ("column", base[:, 3:4]),            # offset 3
        ("scalar", base[2, 7]),              # 0-dim, offset 27
        ("empty", base[3:3]),                # zero elements
        ("permuted", torch.arange(24, dtype=torch.float64).reshape(2, 3, 4).permute(2, 0, 1)),
    ])
    save_valid("strided_view", views, views, "")

    shared = torch.arange(12, dtype=torch.int64).reshape(3, 4) * 1000003
    sh = collections.OrderedDict([("a", shared[0]), ("b", shared[1:3]), ("all", shared),
                                  ("a_again", shared[0])])
    save_valid("shared_storage", sh, sh, "")
    with zipfile.ZipFile(os.path.join(OUT, "shared_storage.pth")) as z:
        assert sum(n.startswith("shared_storage/data/") for n in z.namelist()) == 1

    ints = collections.OrderedDict([
        ("i32", torch.arange(-6, 6, dtype=torch.int32).reshape(3, 4) * 99991),
        ("u8", (torch.arange(10) * 37 % 256).to(torch.uint8)),
        ("flags", torch.tensor([True, False, True, True])),
        ("f64", torch.linspace(-1, 1, 7, dtype=torch.float64)),
        ("i64", torch.tensor([-(2 ** 62), 2 ** 40 + 3, -1])),
    ])
    save_valid("int_dtypes", ints, ints, "")

    params = collections.OrderedDict([("p", nn.Parameter(torch.arange(3.0) - 1)),
                                      ("q", torch.ones(2, dtype=torch.float64))])
    save_valid("parameter", params, params, "")

    # A metric stored as a 0-dim tensor, an entry that is None.
    small = collections.OrderedDict(w=torch.arange(6.0).reshape(2, 3), b=torch.zeros(3))
    ck = {"epoch": 3, "net": small, "best_miou": torch.tensor(0.625), "optim": None}
    save_valid("tensor_metric", ck, small, "net")

    # The other allow-listed globals, as Python pickles them: torch.device and numpy scalars.
    scalars = [torch.device("cuda", 0), torch.device("cpu"), np.float32(0.5), np.int64(-7),
               np.float16(1.5), np.bool_(True), np.int32(-2), np.float64(0.1), np.uint8(200)]
    with open(os.path.join(OUT, "scalars.pkl"), "wb") as f:
        pickle.dump(scalars, f, protocol=2)

    # Container variants of war_f8_l2.pth; they expect war_f8_l2.expected.safetensors.
    entries = read_entries(war)
    write_zip64(os.path.join(OUT, "zip64.pth"), entries)
    write_pyzip(os.path.join(OUT, "zip64_pyzip.pth"), entries, force_zip64=True)
    newer = rename_prefix(entries, "archive")
    newer.insert(1, ("archive/byteorder", b"little"))
    newer.append(("archive/.data/version", b"3\n"))
    write_pyzip(os.path.join(OUT, "archive_prefix.pth"), newer)
    for name in ("zip64", "zip64_pyzip", "archive_prefix"):
        p = os.path.join(OUT, name + ".pth")
        back = torch.load(p, map_location="cpu")
        for k, v in ck_equal_source(war).items():
            assert torch.equal(back["net"][k], v), (name, k)

    # Refusals.
    sd = make_net(F, 2, C, seed=8).state_dict()
    torch.save(sd, os.path.join(OUT, "legacy.pth"), _use_new_zipfile_serialization=False)

    with open(os.path.join(OUT, "bare_state_dict.pth"), "rb") as f:
        data = f.read()
    with open(os.path.join(OUT, "truncated.pth"), "wb") as f:
        f.write(data[: int(len(data) * 0.6)])

    os_system = (b"\x80\x02" b"cos\nsystem\n" b"q\x00" b"X\x0a\x00\x00\x00echo pwned" b"\x85" b"R"
                 b"q\x01" b".")
    craft_pth(os.path.join(OUT, "os_system.pth"), os_system, {})
    evil = pickle.dumps(Evil(eval, "__import__('os').system('echo pwned')"), protocol=4)
    assert b"builtins" in evil and b"\x93" in evil  # STACK_GLOBAL builtins.eval
    craft_pth(os.path.join(OUT, "builtins_eval.pth"), evil, {})

    st = FakeStorage(torch.FloatStorage, "0", 4)
    raw = np.arange(4, dtype=np.float32).tobytes()
    craft_pth(os.path.join(OUT, "short_storage.pth"),
              torch_like_pickle(collections.OrderedDict(w=FakeTensor(st, 0, (6,), (1,)))), {"0": raw})
    craft_pth(os.path.join(OUT, "short_entry.pth"),
              torch_like_pickle(collections.OrderedDict(w=FakeTensor(st, 0, (4,), (1,)))), {"0": raw[:8]})

    small = read_entries(os.path.join(OUT, "strided_view.pth"))
    write_pyzip(os.path.join(OUT, "deflate.pth"), small, compression=zipfile.ZIP_DEFLATED)
    big = list(small)
    big.insert(1, ("strided_view/byteorder", b"big"))
    write_pyzip(os.path.join(OUT, "big_endian.pth"), big)

    small_sd = collections.OrderedDict(w=torch.ones(2, 3), b=torch.zeros(3))
    torch.save({"epoch": 1, "weights": small_sd}, os.path.join(OUT, "no_state_dict.pth"))
    torch.save({"epoch": 1, "net": collections.OrderedDict(w=torch.ones(2), b=3)},
               os.path.join(OUT, "non_tensor_entry.pth"))

    # Every dtype of our format, values from formulas the C++ test recomputes.
    def vals(n):
        return np.arange(n, dtype=np.float64)
    i = vals(6)
    fl = (i - 2.5) * 0.25
    bf = torch.tensor(fl, dtype=torch.float32).to(torch.bfloat16).view(torch.int16).numpy().tobytes()
    dt = collections.OrderedDict([
        ("f32", ("F32", (2, 3), fl.astype(np.float32).tobytes())),
        ("f64", ("F64", (3, 2), fl.tobytes())),
        ("f16", ("F16", (6,), fl.astype(np.float16).tobytes())),
        ("bf16", ("BF16", (1, 6), bf)),
        ("i64", ("I64", (6,), (i.astype(np.int64) * 1000000007 - 3).tobytes())),
        ("i32", ("I32", (2, 3), (i.astype(np.int32) * -7 + 1).tobytes())),
        ("u8", ("U8", (6,), ((i.astype(np.int64) * 37) % 256).astype(np.uint8).tobytes())),
        ("empty", ("F32", (0, 4), b"")),
    ])
    write_safetensors(os.path.join(OUT, "dtypes.safetensors"), dt, {"format": "waffle", "note": "dtypes"})

    # Fuzz seeds: the pickles alone, so the fuzzer also starts inside the pickle parser.
    for name in ("war_f8_l2", "strided_view", "shared_storage", "int_dtypes", "bf16"):
        with zipfile.ZipFile(os.path.join(OUT, name + ".pth")) as z:
            with open(os.path.join(SEEDS, name + ".pkl"), "wb") as f:
                f.write(z.read(name + "/data.pkl"))
    with open(os.path.join(SEEDS, "os_system.pkl"), "wb") as f:
        f.write(os_system)

    total = sum(os.path.getsize(os.path.join(OUT, f)) for f in os.listdir(OUT))
    print(f"wrote {len(os.listdir(OUT))} files, {total} bytes, into {OUT}")
    assert total < 1 << 20


def ck_equal_source(path):
    return torch.load(path, map_location="cpu")["net"]


if __name__ == "__main__":
    sys.exit(main())
