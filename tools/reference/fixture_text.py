"""Writes the plain-text fixture format read by tests/fixture_text.h.

    case <name>
    param <key> <value>
    tensor <name> <ndim> <d0> ... <dn-1>
    <values, space separated, full float64 precision>
    end
"""


def write_case(f, name, params, tensors):
    f.write(f"case {name}\n")
    for k, v in params.items():
        f.write(f"param {k} {float(v)!r}\n")
    for k, t in tensors.items():
        t = t.detach().double().contiguous()
        dims = " ".join(str(d) for d in t.shape)
        f.write(f"tensor {k} {t.dim()} {dims}\n")
        f.write(" ".join(repr(float(v)) for v in t.reshape(-1).tolist()) + "\n")
    f.write("end\n")
