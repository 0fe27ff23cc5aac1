#!/usr/bin/env python3
"""Emulates the index math of the wgmma kernels on the CPU (no GPU needed; numpy).

kernels/cuda/channel_mlp_last_wgmma.cu, channel_mlp_last_tf32_wgmma.cu and edge_conv_wgmma.cu place their operands
in shared memory, build wgmma descriptors and read accumulator fragments by the layouts that the
PTX ISA documents (kernels/cuda/wgmma.cuh). This script mirrors each kernel's formulas for
one tile -- the loaders (the edge conv's swizzling w2 loader and its w1 slots in core matrices;
the channel mix's TMA boxes, 128-byte swizzled), the K-major descriptors (no-swizzle: LBO = 128
bytes between K-adjacent core matrices, SBO = 8 rows; swizzled: 1,024 bytes between 8-row
groups, a k step 32 bytes into the box), the accumulator and
register-A fragment layouts, the epilogues -- and checks the result against numpy's. It
checks that the kernels agree with those documented layouts, not the hardware: that is the
GPU tests' job (Fp16Trunk.*). Run: python3 tools/gpu/wgmma_emulate.py (Debian: python3-numpy).
"""
import numpy as np

GB = lambda cols: 8 * cols * 2  # bytes between groups of 8 rows


def chunk_at(q, cols):
    return (q // cols) * 8 + (q & 7), ((q % cols) >> 3) * 8


def put_tile(smem, base, mat, rows, cols):  # the cp.async loaders: chunk q -> byte 16 q
    for q in range(rows * cols // 8):
        r, k = chunk_at(q, cols)
        for e in range(8):
            smem[base + 16 * q + 2 * e] = mat[r, k + e]


def operand(smem, start, lbo, sbo, rows, kdim):  # how wgmma reads a K-major no-swizzle operand
    out = np.zeros((rows, kdim), np.float32)
    for m in range(rows):
        for k in range(kdim):
            out[m, k] = smem[start + (m // 8) * sbo + (k // 8) * lbo + (m % 8) * 16 + (k % 8) * 2]
    return out


def acc_pos(t, i):  # thread t of a warpgroup, accumulator i of a 64 x N product: (row, column)
    warp, lane = t // 32, t % 32
    j, e = i // 4, i % 4
    return 16 * warp + lane // 4 + 8 * (e >= 2), 8 * j + 2 * (lane % 4) + (e & 1)


def a_from_registers(frag, step):  # a warpgroup's 64 x 16 A operand from its threads' fragments
    A = np.zeros((64, 16), np.float32)
    for t in range(128):
        warp, lane = t // 32, t % 32
        r, q = lane // 4, lane % 4
        for reg, (dr, dc) in enumerate([(0, 0), (8, 0), (0, 8), (8, 8)]):
            A[16 * warp + r + dr, dc + 2 * q: dc + 2 * q + 2] = frag[(t, step)][reg]
    return A


def swizzle128(a):  # a byte address as the 128-byte swizzle places it: chunk bits 4-6 ^= row bits 7-9
    return a ^ (((a >> 7) & 7) << 4)


def tma_box(smem, base, mat, r0, c0, rows):  # a TMA box of 64 columns x rows, CU_TENSOR_MAP_SWIZZLE_128B
    for r in range(rows):
        for c in range(64):
            smem[swizzle128(base + r * 128 + 2 * c)] = mat[r0 + r, c0 + c] if r0 + r < mat.shape[0] else 0.0


def swizzled_operand(smem, start, rows):  # how wgmma reads a 128-byte-swizzled K-major operand, 16 columns
    out = np.zeros((rows, 16), np.float32)
    for m in range(rows):
        for k in range(16):
            out[m, k] = smem[swizzle128(start + (m // 8) * 1024 + (m % 8) * 128 + 2 * k)]
    return out


def channel_mix(rng, cluster=1, stagger=False):
    """channel_mlp_wgmma_k<cluster, stagger> on one tile: the TMA boxes (x, the weight slices in
    cluster parts), four phases a warpgroup by the swizzled descriptors, y through the x tile
    (staggered: each warpgroup stores its 64 rows, boxes of 64 rows)."""
    W, HALF, ROWS, BOX = 256, 128, 128, 16384
    x = rng.standard_normal((ROWS - 5, W)).astype(np.float32)  # the tile's last rows past M
    w1, w2 = [(rng.standard_normal((W, W)) / 16).astype(np.float32) for _ in range(2)]
    b1, b2 = [rng.standard_normal(W).astype(np.float32) for _ in range(2)]
    smem, XT, RING = {}, 0, 1 << 20  # both 1,024-byte aligned, as the kernel aligns them
    for b in range(4):
        tma_box(smem, XT + b * BOX, x, 0, 64 * b, ROWS)
    tile_offset = lambda r, k: (k // 64) * BOX + r * 128 + ((((k % 64) >> 3) ^ (r & 7)) << 4) + (k & 7) * 2
    relu = lambda v: max(v, 0.0)
    part = HALF // cluster
    for wg in range(2):
        hid = {}
        for phase in range(4):
            D = np.zeros((64, HALF), np.float32)
            for j in range(4):
                for rank in range(cluster):  # each block's rows of the slice (multicast to all)
                    tma_box(smem, RING + rank * part * 128, w1 if phase < 2 else w2, (phase % 2) * HALF + rank * part,
                            64 * j, part)
                for kk in range(4):
                    step = j * 4 + kk
                    B = swizzled_operand(smem, RING + kk * 32, HALF)
                    A = (swizzled_operand(smem, XT + (step // 4) * BOX + wg * 8 * 1024 + (step % 4) * 32, 64)
                         if phase < 2 else a_from_registers(hid, step))
                    D += A @ B.T
            for t in range(128):  # the thread code after the phase's wait
                warp, lane = t // 32, t % 32
                r0, c0 = wg * 64 + warp * 16 + (lane >> 2), 2 * (lane & 3)
                acc = [D[acc_pos(t, i)] for i in range(64)]
                if phase < 2:
                    for c in range(8):
                        col = phase * HALF + 16 * c + c0
                        lo, hi = b1[col:col + 2], b1[col + 8:col + 10]
                        hid[(t, phase * 8 + c)] = [(relu(acc[8 * c] + lo[0]), relu(acc[8 * c + 1] + lo[1])),
                                                   (relu(acc[8 * c + 2] + lo[0]), relu(acc[8 * c + 3] + lo[1])),
                                                   (relu(acc[8 * c + 4] + hi[0]), relu(acc[8 * c + 5] + hi[1])),
                                                   (relu(acc[8 * c + 6] + hi[0]), relu(acc[8 * c + 7] + hi[1]))]
                else:
                    h = phase - 2
                    for j in range(16):
                        c = h * HALF + 8 * j + c0
                        for e in range(2):
                            p = XT + tile_offset(r0 + 8 * e, c)
                            assert p == swizzle128(XT + (c // 64) * BOX + (r0 + 8 * e) * 128 + 2 * (c % 64))
                            smem[p] += acc[4 * j + 2 * e] + b2[c]
                            smem[p + 2] += acc[4 * j + 2 * e + 1] + b2[c + 1]
    y = np.zeros_like(x)  # the TMA stores: rows past M are not written
    for b in range(4):
        for wg in range(2) if stagger else [None]:
            src, row0, rows = (XT + b * BOX, 0, ROWS) if wg is None else (XT + b * BOX + wg * 64 * 128, 64 * wg, 64)
            for r in range(rows):
                if row0 + r < x.shape[0]:
                    for c in range(64):
                        y[row0 + r, 64 * b + c] = smem[swizzle128(src + r * 128 + 2 * c)]
    ref = x + np.maximum(x @ w1.T + b1, 0) @ w2.T + b2
    return np.abs(y - ref).max() / np.abs(ref).max()


def split16(v):  # the kernel's split of a normalized value: hi, lo both fp16
    hi = np.float16(v)
    return float(hi), float(np.float16(np.float32(v) - np.float32(hi)))


def normalizer(row):  # the kernel's: powers of two that bring max |row| into [0.5, 1) and back
    m = max(abs(float(v)) for v in row)
    e = int(np.frexp(np.float32(m))[1]) if m > 0 and np.isfinite(m) else 0
    return 2.0 ** -e, 2.0 ** e


def slot_value(v, s, b_side):  # k slot s of a row of differences (A) or of w1 (B): the kernel's slot()
    C = 5
    if s < C:
        return split16(v[s])[0]
    if s < 2 * C:
        return split16(v[s - C])[0 if b_side else 1]
    if s < 3 * C:
        return split16(v[s - 2 * C])[1 if b_side else 0]
    return 0.0


def difference_operand(x, nbr, column, tile):
    """Both embedding kernels' hidden-product A operand of a tile (difference_fragment): the
    neighbours' differences times the channels' factors, a row's normalizer, the split slots;
    and each thread's row factors back."""
    C, N = x.shape
    fa, up = {}, {}
    for t in range(128):
        warp, lane = t // 32, t % 32
        n, q = tile * 4 + warp, lane & 3
        rel = [[x[c, nbr[n, (lane >> 2) + 8 * e]] - x[c, n] if n < N else 0.0 for c in range(C)] for e in range(2)]
        rel = [[v * column[c][1] for c, v in enumerate(rel[e])] for e in range(2)]
        scales = [normalizer(rel[e]) for e in range(2)]
        up[t] = [u for _, u in scales]
        rel = [[v * scales[e][0] for v in rel[e]] for e in range(2)]
        sv = lambda e, s: slot_value(rel[e], s, False)
        fa[(t, 0)] = [(sv(0, 2 * q), sv(0, 2 * q + 1)), (sv(1, 2 * q), sv(1, 2 * q + 1)),
                      (sv(0, 2 * q + 8), sv(0, 2 * q + 9)), (sv(1, 2 * q + 8), sv(1, 2 * q + 9))]
    return a_from_registers(fa, 0), up


def edge_conv(rng, quarters=False):
    """edge_conv_wgmma_k<quarters> on a 37-point cloud (ten tiles, the last part empty): w2 placed by the
    kernel's swizzling loader, w1's split pairs in no-swizzle core matrices, the hidden products
    from the differences' A fragments, relu(. + b1) into A fragments, y's halves by the swizzled
    descriptors, the max over a point's rows."""
    K, G, F, C, N = 16, 256, 256, 5, 37
    x = (rng.standard_normal((C, N)) * [[1e4], [1], [1e-3], [1], [1]]).astype(np.float32)  # features' scales differ
    nbr = rng.integers(0, N, size=(N, K))
    w1, b1 = rng.standard_normal((F, C)).astype(np.float32), rng.standard_normal(F).astype(np.float32)
    w1[:, 0] *= 1e-4
    w1[:8] *= 1e-6  # small weights keep their bits (each row is normalized before its split)
    w2 = (rng.standard_normal((G, F)) / 16).astype(np.float32)
    smem, BOX, W1S = {}, 32768, 4 * 32768
    for i in range(G * F // 8):  # the kernel's w2 loader: chunk (g, c) to its swizzled place
        g, c = i // (F // 8), i % (F // 8)
        dst = (c // 8) * BOX + g * 128 + (((c % 8) ^ (g % 8)) << 4)
        assert dst == swizzle128((c // 8) * BOX + g * 128 + 16 * (c % 8))  # as TMA would place it
        for e in range(8):
            smem[dst + 2 * e] = w2[g, 8 * c + e]
    column = [normalizer(w1[:, c]) for c in range(C)]  # channel c: differences times up, w1 times down
    w1_up = np.zeros(F)
    for f in range(F):  # row f of the hidden products' B: w1[f]'s slots, normalized
        wf = [w1[f, c] * column[c][0] for c in range(C)]
        down, w1_up[f] = normalizer(wf)
        wf = [v * down for v in wf]
        for k in range(16):
            smem[W1S + (f // 8) * 256 + (k // 8) * 128 + (f % 8) * 16 + (k % 8) * 2] = slot_value(wf, k, True)
    y = np.full((G, N), np.nan, np.float32)
    relu = lambda v: max(v, 0.0)
    for tile in range((N + 3) // 4):
        A1, up = difference_operand(x, nbr, column, tile)
        hid = {}
        for h in range(2):
            D = A1 @ operand(smem, W1S + h * 16 * 256, 128, 256, 128, 16).T
            for t in range(128):
                lane = t % 32
                acc = [D[acc_pos(t, i)] * up[t][(i % 4) // 2] * w1_up[acc_pos(t, i)[1] + h * 128] for i in range(64)]
                for c in range(8):
                    f = h * 128 + 16 * c + 2 * (lane & 3)
                    lo, hi = b1[f:f + 2], b1[f + 8:f + 10]
                    hid[(t, h * 8 + c)] = [(relu(acc[8 * c] + lo[0]), relu(acc[8 * c + 1] + lo[1])),
                                           (relu(acc[8 * c + 2] + lo[0]), relu(acc[8 * c + 3] + lo[1])),
                                           (relu(acc[8 * c + 4] + hi[0]), relu(acc[8 * c + 5] + hi[1])),
                                           (relu(acc[8 * c + 6] + hi[0]), relu(acc[8 * c + 7] + hi[1]))]
        out_s = np.zeros((4, G), np.float32)
        width = 64 if quarters else 128  # quarters: the overlapped form's 64 x 64 products
        for o in range(G // width):
            D = np.zeros((64, width), np.float32)
            for k in range(16):
                D += a_from_registers(hid, k) @ swizzled_operand(smem, (k // 4) * BOX + o * width * 128 + (k % 4) * 32,
                                                                 width).T
            for t in range(128):  # the two rows, then the 8 lanes of a column (lane < 4 writes)
                warp, lane = t // 32, t % 32
                if lane >= 4:
                    continue
                for j in range(width // 8):
                    for e in range(2):
                        v = max(max(D[acc_pos(l, 4 * j + e)], D[acc_pos(l, 4 * j + 2 + e)])
                                for l in range(warp * 32 + lane, warp * 32 + 32, 4))
                        out_s[warp, width * o + 8 * j + 2 * (lane & 3) + e] = v
        for p in range(min(4, N - tile * 4)):
            y[:, tile * 4 + p] = out_s[p]
    h = np.maximum(np.einsum('fc,cnk->fnk', w1, x[:, nbr] - x[:, :, None]) + b1[:, None, None], 0)
    ref = np.einsum('gf,fnk->gnk', w2, h).max(axis=2)
    return np.abs(y - ref).max() / np.abs(ref).max()


def to_tf32(v):  # cvt.rna.tf32.f32: 10 explicit mantissa bits, to nearest, ties away
    b = np.array([v], np.float32).view(np.uint32)
    return float(((b + np.uint32(0x1000)) & np.uint32(0xFFFFE000)).view(np.float32)[0])


def tf32_operand(smem, start, rows):  # a 128-byte-swizzled K-major TF32 operand, one k step (8 columns)
    out = np.zeros((rows, 8), np.float64)
    for m in range(rows):
        for k in range(8):
            out[m, k] = smem[swizzle128(start + (m // 8) * 1024 + (m % 8) * 128 + 4 * k)]
    return out


def a_tf32_from_registers(frag, step):  # a warpgroup's 64 x 8 TF32 A operand: (r, q), (r + 8, q), (r, q + 4), (r + 8, q + 4)
    A = np.zeros((64, 8), np.float64)
    for t in range(128):
        warp, lane = t // 32, t % 32
        r, q = lane // 4, lane % 4
        for reg, (dr, dc) in enumerate([(0, 0), (8, 0), (0, 4), (8, 4)]):
            A[16 * warp + r + dr, q + dc] = frag[(t, step)][reg]
    return A


def edge_conv_tf32(rng):
    """edge_conv_tf32_wgmma_k on a 21-point cloud, output half 1 (rows 128 ..): w2's half placed by
    the kernel's loader (columns in the A fragments' k order, 128-byte swizzled fp32 words), the
    hidden layer a quarter (64 channels, a 64 x 64 product) at a time into TF32 A fragments taken
    straight from the accumulators, 8 TF32 k steps a quarter, the max over a point's rows."""
    K, G, F, C, N, HALF = 16, 256, 256, 5, 21, 1
    x = rng.standard_normal((C, N)).astype(np.float32)
    nbr = rng.integers(0, N, size=(N, K))
    w1, b1 = rng.standard_normal((F, C)).astype(np.float32), rng.standard_normal(F).astype(np.float32)
    w2 = (rng.standard_normal((G, F)) / 16).astype(np.float32)
    w2_column = lambda k: 8 * (k // 8) + (k % 2) * 4 + (k % 8) // 2
    assert sorted(w2_column(k) for k in range(F)) == list(range(F))
    smem, BOX, W1S = {}, 16384, 8 * 16384
    for g in range(128):  # the kernel's loader
        for k in range(F):
            col = w2_column(k)
            cc = col % 32
            dst = (col // 32) * BOX + g * 128 + (((cc // 4) ^ (g % 8)) << 4) + (cc % 4) * 4
            assert dst == swizzle128((col // 32) * BOX + g * 128 + 4 * cc)
            smem[dst] = to_tf32(w2[HALF * 128 + g, k])
    column = [normalizer(w1[:, c]) for c in range(C)]
    w1_up = np.zeros(F)
    for f in range(F):
        wf = [w1[f, c] * column[c][0] for c in range(C)]
        down, w1_up[f] = normalizer(wf)
        for k in range(16):
            smem[W1S + (f // 8) * 256 + (k // 8) * 128 + (f % 8) * 16 + (k % 8) * 2] = slot_value([v * down for v in wf], k, True)
    y = np.full((128, N), np.nan)
    for tile in range((N + 3) // 4):
        A1, up = difference_operand(x, nbr, column, tile)
        D = np.zeros((64, 128))
        for u in range(4):
            H = A1 @ operand(smem, W1S + u * 8 * 256, 128, 256, 64, 16).T  # 64 x 64
            frag = {}
            for t in range(128):
                lane = t % 32
                q = lane & 3
                hacc = [H[acc_pos(t, i)] for i in range(32)]
                for j in range(8):
                    f = u * 64 + 8 * j + 2 * q
                    h = lambda i, e, ff: to_tf32(max(hacc[4 * j + i] * up[t][e] * w1_up[ff] + b1[ff], 0.0))
                    frag[(t, j)] = [h(0, 0, f), h(2, 1, f), h(1, 0, f + 1), h(3, 1, f + 1)]
            for j in range(8):
                step = u * 8 + j
                D += a_tf32_from_registers(frag, j) @ tf32_operand(smem, (step // 4) * BOX + (step % 4) * 32, 128).T
        for t in range(128):
            warp, lane = t // 32, t % 32
            if lane >= 4 or tile * 4 + warp >= N:
                continue
            for j in range(16):
                for e in range(2):
                    y[8 * j + 2 * lane + e, tile * 4 + warp] = max(
                        max(D[acc_pos(l, 4 * j + e)], D[acc_pos(l, 4 * j + 2 + e)]) for l in range(warp * 32 + lane, warp * 32 + 32, 4))
    h = np.maximum(np.einsum('fc,cnk->fnk', w1, x[:, nbr] - x[:, :, None]) + b1[:, None, None], 0)
    ref = np.einsum('gf,fnk->gnk', w2[HALF * 128:], h).max(axis=2)
    return np.abs(y - ref).max() / np.abs(ref).max()


def truncate_tf32(v):  # what the TF32 products read of an fp32 word in shared memory: its top 19 bits
    b = np.array([v], np.float32).view(np.uint32)
    return float((b & np.uint32(0xFFFFE000)).view(np.float32)[0])


def tf32_biased(v, sign=1):  # wgmma::tf32_biased (sign -1: tf32_unbiased): the fp32 bits +- 2^12
    b = np.array([v], np.float32).view(np.uint32)
    return float((b + np.uint32(4096) if sign > 0 else b - np.uint32(4096)).view(np.float32)[0])


def channel_mix_tf32(rng, gather=False):
    """channel_mlp_tf32_wgmma_k<gather> on one tile: each warpgroup's 64 rows of the x tile in 8
    TMA boxes of 32 fp32 columns (swizzled), each box then stored biased by prepare_box's
    addresses (gather: with its grid rows added), the weight slices (32 columns x 128 rows; w1
    and w2 rounded to TF32, w2's columns permuted, by prepare_weights_k), four phases of 32 TF32
    k steps, the hidden layer into TF32 A fragments straight from the accumulators, y (the
    residual unbiased) through the x tile and out by each warpgroup's 64-row boxes. Returns the
    max error and the relative L2 error against float64 (TF32's rounding to nearest: ~2.4e-4)."""
    W, HALF, ROWS, BOX = 256, 128, 128, 16384
    M = ROWS - 5  # the tile's last rows past M
    x = rng.standard_normal((M, W)).astype(np.float32)
    cells = 7
    grid = rng.standard_normal((cells, W)).astype(np.float32)
    idx = rng.integers(0, cells, size=M)
    w1, w2 = [(rng.standard_normal((W, W)) / 16).astype(np.float32) for _ in range(2)]
    b1, b2 = [rng.standard_normal(W).astype(np.float32) for _ in range(2)]
    perm = lambda l: 2 * l if l < 4 else 2 * (l - 4) + 1
    w1r = np.vectorize(to_tf32)(w1).astype(np.float32)
    w2p = np.array([[to_tf32(w2[n, i - i % 8 + perm(i % 8)]) for i in range(W)] for n in range(W)], np.float32)
    smem, XT, RING = {}, 0, 1 << 20

    def box32(base, mat, r0, c0, rows):  # a TMA box of 32 fp32 columns x rows, 128-byte swizzled
        for r in range(rows):
            for c in range(32):
                smem[swizzle128(base + r * 128 + 4 * c)] = mat[r0 + r, c0 + c] if r0 + r < mat.shape[0] else 0.0

    def operand32(start, rows):  # one TF32 k step (8 columns) of a swizzled K-major operand, as read
        return np.array([[truncate_tf32(smem[swizzle128(start + (m // 8) * 1024 + (m % 8) * 128 + 4 * k)])
                          for k in range(8)] for m in range(rows)], np.float64)

    tile_offset = lambda r, k: (k // 32) * BOX + r * 128 + ((((k % 32) >> 2) ^ (r & 7)) << 4) + (k & 3) * 4
    for wg in range(2):
        for b in range(8):
            box32(XT + b * BOX + wg * 8192, x, 64 * wg, 32 * b, 64)
    for _ in [0]:  # prepare_box: thread (warp, lane) of warpgroup wg, chunk i of box b
        for wg in range(2):
            for b in range(8):
                for t in range(128):
                    warp, lane = t // 32, t % 32
                    for i in range(4):
                        row = wg * 64 + warp + 4 * (4 * i + (lane >> 3))
                        for e in range(4):
                            col = b * 32 + 4 * (lane & 7) + e
                            p = XT + tile_offset(row, col)
                            assert p == swizzle128(XT + b * BOX + row * 128 + 4 * (col % 32))
                            v = np.float32(smem[p]) + (grid[idx[row], col] if gather and row < M else 0)
                            smem[p] = tf32_biased(v)
    for wg in range(2):
        hid = {}
        for phase in range(4):
            D = np.zeros((64, HALF))
            for j in range(8):
                box32(RING, w1r if phase < 2 else w2p, (phase % 2) * HALF, 32 * j, HALF)
                for kk in range(4):
                    step = j * 4 + kk
                    B = operand32(RING + kk * 32, HALF)
                    A = (operand32(XT + j * BOX + wg * 8 * 1024 + kk * 32, 64) if phase < 2
                         else a_tf32_from_registers(hid, step))
                    D += A @ B.T
            for t in range(128):
                warp, lane = t // 32, t % 32
                r0, q = wg * 64 + warp * 16 + (lane >> 2), lane & 3
                acc = [D[acc_pos(t, i)] for i in range(64)]
                if phase < 2:
                    for c in range(16):
                        col = phase * HALF + 8 * c + 2 * q
                        h = lambda i, bb: to_tf32(max(np.float32(acc[4 * c + i]) + b1[bb], 0.0))
                        hid[(t, phase * 16 + c)] = [h(0, col), h(2, col), h(1, col + 1), h(3, col + 1)]
                else:
                    for j in range(16):
                        c = (phase - 2) * HALF + 8 * j + 2 * q
                        for e in range(2):
                            for d in range(2):
                                p = XT + tile_offset(r0 + 8 * e, c + d)
                                smem[p] = np.float32(acc[4 * j + 2 * e + d] + b2[c + d]) + np.float32(tf32_biased(smem[p], -1))
    y = np.zeros_like(x)
    for wg in range(2):
        for b in range(8):
            for r in range(64):
                if 64 * wg + r < M:
                    for c in range(32):
                        y[64 * wg + r, 32 * b + c] = smem[swizzle128(XT + b * BOX + wg * 8192 + r * 128 + 4 * c)]
    s = (x + grid[idx] if gather else x).astype(np.float64)
    ref = s + np.maximum(s @ w1.T.astype(np.float64) + b1, 0) @ w2.T.astype(np.float64) + b2
    print(f"  relative L2 {np.linalg.norm(y - ref) / np.linalg.norm(ref):.2e}")
    return np.abs(y - ref).max() / np.abs(ref).max()


if __name__ == "__main__":
    rng = np.random.default_rng(0)
    ok = True
    for name, check in (("channel mix", channel_mix), ("channel mix, clusters of 2", lambda r: channel_mix(r, 2)),
                        ("channel mix, staggered", lambda r: channel_mix(r, 1, True)),
                        ("edge conv", edge_conv), ("edge conv, quarters", lambda r: edge_conv(r, True)),
                        ("edge conv, TF32", edge_conv_tf32), ("channel mix, TF32", channel_mix_tf32),
                        ("channel mix, TF32, gathered", lambda r: channel_mix_tf32(r, True))):
        err = check(rng)
        print(f"{name}: max |emulated - numpy| / max |numpy| = {err:.2e}")
        ok = ok and err < (2e-3 if "TF32" in name else 1e-5)  # TF32 roundings (2^-11 each), or fp32 sums in another order
    raise SystemExit(0 if ok else 1)
