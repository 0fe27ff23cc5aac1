#!/usr/bin/python3
"""Read / write waffle's weight and fixture files (safetensors layout) in pure python + numpy.

Layout: 8-byte little-endian unsigned header length H, then H bytes of JSON
  {"__metadata__": {str: str}, name: {"dtype": "F32"|"F16"|"BF16"|"F64"|"I64"|"I32"|"U8",
                                       "shape": [...], "data_offsets": [begin, end]}, ...}
padded with spaces to a multiple of 8, then the raw little-endian tensor bytes; offsets are
relative to the start of the data and tensors are stored back to back in header order.
Our weight files put the model's YAML config under __metadata__["config"] and
"format": "waffle-weights-1". Writing is deterministic: tensors keep the order given.
BF16 has no numpy dtype: read() returns it widened to float32 (exact); write() takes a
("BF16", uint16 array) tuple or rounds float32 to nearest-even.
"""
import json
import struct
import sys

import numpy as np

DTYPES = {"F32": "<f4", "F16": "<f2", "F64": "<f8", "I64": "<i8", "I32": "<i4", "U8": "u1"}
_NP_TO_ST = {("f", 4): "F32", ("f", 2): "F16", ("f", 8): "F64", ("i", 8): "I64", ("i", 4): "I32",
             ("u", 1): "U8"}
FORMAT_WEIGHTS = "waffle-weights-1"


def _bf16_from_f32(a):
    u = np.ascontiguousarray(a, dtype="<f4").view("<u4").astype(np.uint64)
    rounded = (u + 0x7FFF + ((u >> 16) & 1)) >> 16
    nan = np.isnan(np.asarray(a, dtype=np.float32))
    out = rounded.astype(np.uint16)
    out[nan] = 0x7FC0
    return out


def _f32_from_bf16(u):
    return (np.asarray(u, dtype="<u2").astype("<u4") << 16).view("<f4")


def _as_entry(value):
    """value -> (dtype string, little-endian bytes, shape)."""
    if isinstance(value, tuple) and len(value) == 2 and value[0] == "BF16":
        u = np.asarray(value[1], dtype="<u2")
        return "BF16", np.ascontiguousarray(u).tobytes(), list(u.shape)
    if hasattr(value, "detach"):  # torch tensor, without importing torch here
        value = value.detach().cpu().numpy()
    a = np.asarray(value)
    if a.dtype == np.bool_:
        a = a.astype(np.uint8)
    dt = _NP_TO_ST.get((a.dtype.kind, a.dtype.itemsize))
    if dt is None:
        raise TypeError(f"safetensors write: dtype {a.dtype} unsupported; convert to one of "
                        f"{sorted(_NP_TO_ST.values())} or pass ('BF16', uint16 array)")
    return dt, np.ascontiguousarray(a.astype(DTYPES[dt], copy=False)).tobytes(), list(a.shape)


def dumps(tensors, metadata=None):
    """tensors: ordered mapping name -> array. Returns the file bytes."""
    header = {}
    if metadata:
        for k, v in metadata.items():
            if not isinstance(k, str) or not isinstance(v, str):
                raise TypeError(f"safetensors write: metadata {k!r} must map str to str")
        header["__metadata__"] = dict(metadata)
    blobs, offset = [], 0
    for name, value in tensors.items():
        if name == "__metadata__":
            raise ValueError("safetensors write: '__metadata__' is reserved")
        dt, data, shape = _as_entry(value)
        header[name] = {"dtype": dt, "shape": shape, "data_offsets": [offset, offset + len(data)]}
        blobs.append(data)
        offset += len(data)
    h = json.dumps(header, separators=(",", ":"), ensure_ascii=True).encode("ascii")
    h += b" " * ((8 - len(h) % 8) % 8)
    return struct.pack("<Q", len(h)) + h + b"".join(blobs)


def write(path, tensors, metadata=None):
    data = dumps(tensors, metadata)
    with open(path, "wb") as f:
        f.write(data)
    return len(data)


def loads(buf, name="<bytes>"):
    """Returns (dict name -> numpy array, metadata dict). Validates the layout fully."""
    if len(buf) < 8:
        raise ValueError(f"safetensors read {name}: {len(buf)} bytes, too short for a header")
    (hlen,) = struct.unpack("<Q", buf[:8])
    if hlen > len(buf) - 8:
        raise ValueError(f"safetensors read {name}: header length {hlen} exceeds file size "
                         f"{len(buf)}")
    try:
        header = json.loads(buf[8:8 + hlen].decode("utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError) as e:
        raise ValueError(f"safetensors read {name}: header is not JSON ({e})")
    if not isinstance(header, dict):
        raise ValueError(f"safetensors read {name}: header is not a JSON object")
    meta = header.pop("__metadata__", {}) or {}
    if not isinstance(meta, dict) or not all(isinstance(k, str) and isinstance(v, str)
                                             for k, v in meta.items()):
        raise ValueError(f"safetensors read {name}: __metadata__ must map strings to strings")
    data = memoryview(buf)[8 + hlen:]
    out = {}
    spans = []
    for key, info in header.items():
        try:
            dt, shape, (b, e) = info["dtype"], [int(s) for s in info["shape"]], info["data_offsets"]
        except (KeyError, TypeError, ValueError):
            raise ValueError(f"safetensors read {name}: bad entry for {key!r}: {info}")
        if dt != "BF16" and dt not in DTYPES:
            raise ValueError(f"safetensors read {name}: {key!r} has unsupported dtype {dt}")
        itemsize = 2 if dt == "BF16" else np.dtype(DTYPES[dt]).itemsize
        count = int(np.prod(shape)) if shape else 1
        if not (0 <= b <= e <= len(data)) or e - b != count * itemsize:
            raise ValueError(f"safetensors read {name}: {key!r} offsets [{b}, {e}] do not hold "
                             f"{count} x {itemsize} bytes inside {len(data)} data bytes")
        spans.append((b, e, key))
        raw = bytes(data[b:e])
        if dt == "BF16":
            arr = _f32_from_bf16(np.frombuffer(raw, dtype="<u2"))
        else:
            arr = np.frombuffer(raw, dtype=DTYPES[dt]).copy()
        out[key] = arr.reshape(shape)
    # Like the reference implementation: tensors tile the data section, no holes or overlaps.
    end = 0
    for b, e, key in sorted(spans):
        if b != end:
            raise ValueError(f"safetensors read {name}: {key!r} starts at {b}, expected {end} "
                             f"(hole or overlap in the data section)")
        end = e
    if end != len(data):
        raise ValueError(f"safetensors read {name}: data section has {len(data)} bytes, "
                         f"tensors cover {end}")
    return out, meta


def read(path):
    with open(path, "rb") as f:
        return loads(f.read(), path)


def write_weights(path, state_dict, config_text):
    """A model state dict (torch tensors or arrays) + its YAML config text -> waffle weights."""
    return write(path, state_dict, {"format": FORMAT_WEIGHTS, "config": config_text})


def main(argv=None):
    argv = sys.argv[1:] if argv is None else argv
    if len(argv) != 1:
        print("usage: safetensors_io.py FILE   (lists tensors and metadata)")
        return 2
    tensors, meta = read(argv[0])
    for k, v in meta.items():
        print(f"__metadata__[{k}] = {v if len(v) < 60 else v[:57] + '...'}")
    for k, v in tensors.items():
        print(f"{k}\t{v.dtype}\t{list(v.shape)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
