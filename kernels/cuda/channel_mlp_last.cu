// CUDA channels-last channel mix (see kernels/fused_last.h): two cuBLASLt products.
// Row-major x [M, F] (M = B * N) is column-major [F, M] with leading dimension F, so
//   hidden [H, M] = relu(w1 . x + b1)       A = w1 (row-major [H, F] = column-major [F, H], op T)
//   y      [F, M] = w2 . hidden + b2 + x    A = w2 (op T), C = x with beta = 1
// and both biases run along D's rows, which is where the BIAS epilogues add them. The hidden
// layer goes through memory once each way (2 x 30 MB in fp16 at the model's shape): cheaper than the
// fused tile kernel of kernels/cuda/channel_mlp.cu, which re-streams the weights per 64 points.
// A product's descriptor and its algorithm (in the fast modes the fastest of the heuristic's
// candidates, timed once) are made once per shape bucket, precision and operand alignment (per
// thread, like the cuBLAS handle) and reused: the query and the timing cost far more than a
// launch. (Session 6 first keyed them by the exact point count and 256-byte alignment: every
// scan then made and timed new products, and the model's channel mixes ran 4-7x slower than
// their benchmark.)
#include <cublasLt.h>

#include <utility>
#include <vector>

#include "kernels/cuda/check.cuh"
#include "kernels/cuda/cublas_check.cuh"
#include "kernels/cuda/scratch.cuh"
#include "kernels/device.h"
#include "kernels/fused_last.h"

namespace waffle::kernels::cuda {
namespace {

constexpr size_t kWorkspaceBytes = size_t(32) << 20;  // cuBLASLt's recommendation for Hopper
constexpr int kCandidates = 8;                        // heuristic results timed (see Product::fastest)

struct Operands {
  const void *A, *B, *C, *bias;  // C: null for beta = 0
  void *D, *workspace;
};

struct LtHandle {
  cublasLtHandle_t h = nullptr;
  LtHandle() { WAFFLE_CUBLAS_CHECK(cublasLtCreate(&h)); }
  ~LtHandle() { if (h) cublasLtDestroy(h); }
};

// What a product may assume of an operand's address: 16 bytes (what the tensor-core kernels
// need) or the largest smaller power of two dividing it. Capped at 16, not cuBLASLt's 256: the
// pool's buffers come at varying alignments above 16, and each would make another product.
uint32_t alignment(const void* p) {
  const auto a = reinterpret_cast<uintptr_t>(p);
  uint32_t al = 16;
  while (al > 2 && a % al != 0) al /= 2;
  return al;
}

// The long dimension's bucket: the power of two at or above n (at least 1,024). Every scan has
// its own point count, so products are made per bucket (for its upper end: the same algorithm
// whatever scan came first) and run at each call's own n.
int64_t bucket(int64_t n) {
  int64_t b = 1024;
  while (b < n) b *= 2;
  return b;
}

struct Layout {  // a column-major rows x cols matrix layout, destroyed with its scope
  cublasLtMatrixLayout_t l = nullptr;
  Layout(cudaDataType_t type, int64_t rows, int64_t cols) {
    WAFFLE_CUBLAS_CHECK(cublasLtMatrixLayoutCreate(&l, type, rows, cols, rows));
  }
  ~Layout() { if (l) cublasLtMatrixLayoutDestroy(l); }
  Layout(const Layout&) = delete;
  Layout& operator=(const Layout&) = delete;
};

// One product D [m, n] = op(A) . B (+ C) with a bias epilogue, column-major, every operand
// and the bias of one type (fp32, or fp16 with fp32 accumulation): A [k, m] (op T), B [k, n],
// C = D's layout. Made once per (m, k, bucket of n, precision, epilogue, alignments).
struct Product {
  int64_t m = 0, nb = 0, k = 0;
  bool tf32 = false;
  cudaDataType_t type = CUDA_R_32F;
  cublasLtEpilogue_t epilogue = CUBLASLT_EPILOGUE_DEFAULT;
  uint32_t align[4] = {};  // A, B, C, D
  cublasLtMatmulDesc_t desc = nullptr;
  cublasLtMatmulAlgo_t algo{};
  // The last few n that algo was checked for, and whether it supports each (scans of a few
  // sizes, taking turns, check each once).
  std::vector<std::pair<int64_t, bool>> checked;

  bool same(const Product& o) const {
    return m == o.m && nb == o.nb && k == o.k && tf32 == o.tf32 && type == o.type && epilogue == o.epilogue &&
           std::equal(align, align + 4, o.align);
  }
  bool fast_mode() const { return tf32 || type != CUDA_R_32F; }

  void create(cublasLtHandle_t lt, const Operands& o, int64_t n, cudaStream_t s) {
    WAFFLE_CUBLAS_CHECK(cublasLtMatmulDescCreate(
        &desc, tf32 && type == CUDA_R_32F ? CUBLAS_COMPUTE_32F_FAST_TF32 : CUBLAS_COMPUTE_32F, CUDA_R_32F));
    const cublasOperation_t opT = CUBLAS_OP_T, opN = CUBLAS_OP_N;
    WAFFLE_CUBLAS_CHECK(cublasLtMatmulDescSetAttribute(desc, CUBLASLT_MATMUL_DESC_TRANSA, &opT, sizeof(opT)));
    WAFFLE_CUBLAS_CHECK(cublasLtMatmulDescSetAttribute(desc, CUBLASLT_MATMUL_DESC_TRANSB, &opN, sizeof(opN)));
    WAFFLE_CUBLAS_CHECK(
        cublasLtMatmulDescSetAttribute(desc, CUBLASLT_MATMUL_DESC_EPILOGUE, &epilogue, sizeof(epilogue)));
    cublasLtMatmulHeuristicResult_t results[kCandidates] = {};
    const int found = heuristics(lt, nb, results, kCandidates);
    algo = results[0].algo;
    // In the fast modes (TF32, fp16) the candidates are timed once on this call's own operands
    // (each run writes the same D; C is only read) and the fastest is kept: the heuristic's first
    // choice need not be the fastest at these long, thin shapes. Strict fp32 keeps the first
    // choice for the bucket's upper end, so that its results are the same in every process.
    if (fast_mode() && found > 1) algo = fastest(lt, results, found, o, n, s);
  }
  // The heuristic's candidates for n columns (at least one, else an error naming the product).
  int heuristics(cublasLtHandle_t lt, int64_t n, cublasLtMatmulHeuristicResult_t* results, int want) const {
    Layout a(type, k, m), b(type, k, n), d(type, m, n);
    cublasLtMatmulPreference_t pref = nullptr;
    WAFFLE_CUBLAS_CHECK(cublasLtMatmulPreferenceCreate(&pref));
    const uint64_t ws = kWorkspaceBytes;
    WAFFLE_CUBLAS_CHECK(
        cublasLtMatmulPreferenceSetAttribute(pref, CUBLASLT_MATMUL_PREF_MAX_WORKSPACE_BYTES, &ws, sizeof(ws)));
    const cublasLtMatmulPreferenceAttributes_t which[4] = {
        CUBLASLT_MATMUL_PREF_MIN_ALIGNMENT_A_BYTES, CUBLASLT_MATMUL_PREF_MIN_ALIGNMENT_B_BYTES,
        CUBLASLT_MATMUL_PREF_MIN_ALIGNMENT_C_BYTES, CUBLASLT_MATMUL_PREF_MIN_ALIGNMENT_D_BYTES};
    for (int i = 0; i < 4; ++i)
      WAFFLE_CUBLAS_CHECK(cublasLtMatmulPreferenceSetAttribute(pref, which[i], &align[i], sizeof(align[i])));
    int found = 0;
    const cublasStatus_t st = cublasLtMatmulAlgoGetHeuristic(lt, desc, a.l, b.l, d.l, d.l, pref, want, results, &found);
    cublasLtMatmulPreferenceDestroy(pref);
    if (st != CUBLAS_STATUS_SUCCESS || found == 0)
      throw Error(str("channel_mlp (CUDA, channels-last): cuBLASLt has no algorithm for the ", m, " x ", n, " x ", k,
                      type == CUDA_R_16F ? " fp16" : tf32 ? " TF32" : " fp32", " product (",
                      cublasGetStatusString(st), ")"));
    return found;
  }
  void launch(cublasLtHandle_t lt, const cublasLtMatmulAlgo_t& al, const Operands& o, int64_t n,
              cudaStream_t s) const {
    Layout a(type, k, m), b(type, k, n), d(type, m, n);
    WAFFLE_CUBLAS_CHECK(cublasLtMatmulDescSetAttribute(desc, CUBLASLT_MATMUL_DESC_BIAS_POINTER, &o.bias,
                                                       sizeof(o.bias)));
    const float alpha = 1.f, beta = o.C ? 1.f : 0.f;
    WAFFLE_CUBLAS_CHECK(cublasLtMatmul(lt, desc, &alpha, o.A, a.l, o.B, b.l, &beta, o.C ? o.C : o.D, d.l, o.D, d.l,
                                       &al, o.workspace, kWorkspaceBytes, s));
  }
  // Runs at n columns: the bucket's algorithm where it supports n (checked once per new n),
  // else the heuristic's first choice for n itself.
  bool fits(cublasLtHandle_t lt, int64_t n) {
    for (const auto& [cn, ok] : checked)
      if (cn == n) return ok;
    Layout a(type, k, m), b(type, k, n), d(type, m, n);
    cublasLtMatmulHeuristicResult_t check{};
    const bool ok = cublasLtMatmulAlgoCheck(lt, desc, a.l, b.l, d.l, d.l, &algo, &check) == CUBLAS_STATUS_SUCCESS &&
                    check.workspaceSize <= kWorkspaceBytes;
    if (checked.size() == 4) checked.erase(checked.begin());
    checked.emplace_back(n, ok);
    return ok;
  }
  void run(cublasLtHandle_t lt, const Operands& o, int64_t n, cudaStream_t s) {
    if (fits(lt, n)) {
      launch(lt, algo, o, n, s);
    } else {
      cublasLtMatmulHeuristicResult_t own{};
      heuristics(lt, n, &own, 1);
      launch(lt, own.algo, o, n, s);
    }
  }
  cublasLtMatmulAlgo_t fastest(cublasLtHandle_t lt, const cublasLtMatmulHeuristicResult_t* r, int count,
                               const Operands& o, int64_t n, cudaStream_t s) const {
    cudaEvent_t start, stop;
    WAFFLE_CUDA_CHECK(cudaEventCreate(&start));
    WAFFLE_CUDA_CHECK(cudaEventCreate(&stop));
    int best = -1;
    float best_ms = 0;
    for (int i = 0; i < count; ++i) {
      Layout a(type, k, m), b(type, k, n), d(type, m, n);
      cublasLtMatmulHeuristicResult_t check{};
      if (cublasLtMatmulAlgoCheck(lt, desc, a.l, b.l, d.l, d.l, &r[i].algo, &check) != CUBLAS_STATUS_SUCCESS ||
          check.workspaceSize > kWorkspaceBytes)
        continue;  // chosen for the bucket's upper end, not usable at this n
      launch(lt, r[i].algo, o, n, s);  // warm-up (loads the kernel)
      WAFFLE_CUDA_CHECK(cudaEventRecord(start, s));
      for (int rep = 0; rep < 3; ++rep) launch(lt, r[i].algo, o, n, s);
      WAFFLE_CUDA_CHECK(cudaEventRecord(stop, s));
      WAFFLE_CUDA_CHECK(cudaEventSynchronize(stop));
      float ms = 0;
      WAFFLE_CUDA_CHECK(cudaEventElapsedTime(&ms, start, stop));
      if (best < 0 || ms < best_ms) best = i, best_ms = ms;
    }
    cudaEventDestroy(start);
    cudaEventDestroy(stop);
    return r[best < 0 ? 0 : best].algo;
  }
};

// The thread's products, made on first use and kept: one per shape bucket, precision and
// alignment, so a handful however many scans go through.
Product& product(cublasLtHandle_t lt, Product want, const Operands& o, int64_t n, cudaStream_t s) {
  thread_local std::vector<Product> made;
  for (Product& p : made)
    if (p.same(want)) return p;
  want.create(lt, o, n, s);
  made.push_back(want);
  return made.back();
}

void run(cublasLtHandle_t lt, Product want, const Operands& o, int64_t n, Stream st) {
  want.align[0] = alignment(o.A);
  want.align[1] = alignment(o.B);
  want.align[2] = alignment(o.C ? o.C : o.D);
  want.align[3] = alignment(o.D);
  want.nb = bucket(n);
  product(lt, want, o, n, as_cuda(st)).run(lt, o, n, as_cuda(st));
}

// Both products: hidden = relu(w1 x + b1), y = w2 hidden + b2 + x, in `type`, over all rows at
// once. (A chunk of rows at a time, its hidden rows kept in L2 for the second product, was
// slower: fp16 0.093 ms against 0.074, TF32 0.205 against 0.136; H100, session 11.)
void channel_mlp_last(const void* x, const void* w1, const void* b1, const void* w2, const void* b2, void* y,
                      void* hidden, const MlpShape& s, cudaDataType_t type, Stream st) {
  const int64_t M = s.B * s.N;
  if (M == 0) return;
  thread_local LtHandle lt;
  const Scratch own(hidden ? 0 : static_cast<size_t>(M * s.H) * (type == CUDA_R_16F ? 2 : 4), st);
  if (!hidden) hidden = own.p;
  const Scratch ws(kWorkspaceBytes, st);
  void* workspace = ws.p;
  Product p1;
  p1.m = s.H, p1.k = s.F, p1.tf32 = s.tf32, p1.type = type, p1.epilogue = CUBLASLT_EPILOGUE_RELU_BIAS;
  Product p2 = p1;
  p2.m = s.F, p2.k = s.H, p2.epilogue = CUBLASLT_EPILOGUE_BIAS;
  run(lt.h, p1, Operands{w1, x, nullptr, b1, hidden, workspace}, M, st);
  run(lt.h, p2, Operands{w2, hidden, x, b2, y, workspace}, M, st);
}

}  // namespace

void channel_mlp_last_fwd(const float* x, const float* w1, const float* b1, const float* w2, const float* b2,
                          float* y, float* hidden, const MlpShape& s, Stream st) {
  channel_mlp_last(x, w1, b1, w2, b2, y, hidden, s, CUDA_R_32F, st);
}

void channel_mlp_last_fwd_f16(const void* x, const void* w1, const void* b1, const void* w2, const void* b2,
                              void* y, void* hidden, const MlpShape& s, Stream st) {
  if (channel_mlp_last_f16_wgmma_fwd(x, w1, b1, w2, b2, y, s, st)) return;
  channel_mlp_last(x, w1, b1, w2, b2, y, hidden, s, CUDA_R_16F, st);
}

}  // namespace waffle::kernels::cuda
