# Times cuBLAS (through PyTorch) at the channel mix's shapes with K = 256 against K + 1 / K + 4 (a
# ones row appended for the bias): is the bias-in-product trick free? TF32 and strict.
import time, torch
B, F, N = 4, 256, 20000
def t(f, runs=40):
    for _ in range(3): f()
    torch.cuda.synchronize(); s = time.time()
    for _ in range(runs): f()
    torch.cuda.synchronize(); return (time.time() - s) / runs * 1e3
for tf32 in (True, False):
    torch.backends.cuda.matmul.allow_tf32 = tf32
    for K in (256, 257, 260):
        W = torch.randn(F, K, device="cuda"); X = torch.randn(B, K, N, device="cuda"); Y = torch.empty(B, F, N, device="cuda")
        DY = torch.randn(B, F, N, device="cuda"); DW = torch.empty(F, K, device="cuda")
        fwd = t(lambda: torch.matmul(W, X, out=Y))
        def wg():
            for b in range(B): torch.addmm(DW, DY[b], X[b].t(), beta=0 if b == 0 else 1, out=DW)
        print(f"tf32={tf32} K={K}: W X {fwd:.3f} ms, sum_b DY X^T {t(wg):.3f} ms")
