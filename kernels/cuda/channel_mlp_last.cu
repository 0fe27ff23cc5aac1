// CUDA channels-last channel mix (see kernels/fused_last.h): two cuBLASLt products.
// Row-major x [M, F] (M = B * N) is column-major [F, M] with leading dimension F, so
//   hidden [H, M] = relu(w1 . x + b1)       A = w1 (row-major [H, F] = column-major [F, H], op T)
//   y      [F, M] = w2 . hidden + b2 + x    A = w2 (op T), C = x with beta = 1
// and both biases run along D's rows, which is where the BIAS epilogues add them. The hidden
// layer goes through memory once each way (2 x 60 MB at the model's shape): cheaper than the
// fused tile kernel of kernels/cuda/channel_mlp.cu, which re-streams the weights per 64 points.
// A product's descriptors and its algorithm (the fastest of the heuristic's candidates, timed
// once) are made once per shape, precision and operand alignment (per thread, like the cuBLAS
// handle) and reused: the query and the timing cost far more than a launch.
#include <cublasLt.h>

#include <vector>

#include "kernels/cuda/check.cuh"
#include "kernels/cuda/cublas_check.cuh"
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
// pool's buffers come at varying alignments above 16, and each new value would make (and time)
// another product mid-run (seen in session 6: the model's channel mixes 4x slower than alone).
uint32_t alignment(const void* p) {
  const auto a = reinterpret_cast<uintptr_t>(p);
  uint32_t al = 16;
  while (al > 2 && a % al != 0) al /= 2;
  return al;
}

// One product D [m, n] = op(A) . B (+ C) with a bias epilogue, column-major, every operand
// and the bias of one type (fp32, or fp16 with fp32 accumulation): A [k, m] (op T), B [k, n],
// C = D's layout.
struct Product {
  int64_t m = 0, n = 0, k = 0;
  bool tf32 = false;
  cudaDataType_t type = CUDA_R_32F;
  cublasLtEpilogue_t epilogue = CUBLASLT_EPILOGUE_DEFAULT;
  uint32_t align[4] = {};  // A, B, C, D
  cublasLtMatmulDesc_t desc = nullptr;
  cublasLtMatrixLayout_t a = nullptr, b = nullptr, d = nullptr;
  cublasLtMatmulAlgo_t algo{};

  bool same(const Product& o) const {
    return m == o.m && n == o.n && k == o.k && tf32 == o.tf32 && type == o.type && epilogue == o.epilogue &&
           std::equal(align, align + 4, o.align);
  }
  void create(cublasLtHandle_t lt, const Operands& o, cudaStream_t s) {
    WAFFLE_CUBLAS_CHECK(cublasLtMatmulDescCreate(
        &desc, tf32 && type == CUDA_R_32F ? CUBLAS_COMPUTE_32F_FAST_TF32 : CUBLAS_COMPUTE_32F, CUDA_R_32F));
    const cublasOperation_t opT = CUBLAS_OP_T, opN = CUBLAS_OP_N;
    WAFFLE_CUBLAS_CHECK(cublasLtMatmulDescSetAttribute(desc, CUBLASLT_MATMUL_DESC_TRANSA, &opT, sizeof(opT)));
    WAFFLE_CUBLAS_CHECK(cublasLtMatmulDescSetAttribute(desc, CUBLASLT_MATMUL_DESC_TRANSB, &opN, sizeof(opN)));
    WAFFLE_CUBLAS_CHECK(
        cublasLtMatmulDescSetAttribute(desc, CUBLASLT_MATMUL_DESC_EPILOGUE, &epilogue, sizeof(epilogue)));
    WAFFLE_CUBLAS_CHECK(cublasLtMatrixLayoutCreate(&a, type, k, m, k));
    WAFFLE_CUBLAS_CHECK(cublasLtMatrixLayoutCreate(&b, type, k, n, k));
    WAFFLE_CUBLAS_CHECK(cublasLtMatrixLayoutCreate(&d, type, m, n, m));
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
    cublasLtMatmulHeuristicResult_t results[kCandidates] = {};
    int found = 0;
    const cublasStatus_t st = cublasLtMatmulAlgoGetHeuristic(lt, desc, a, b, d, d, pref, kCandidates, results, &found);
    cublasLtMatmulPreferenceDestroy(pref);
    if (st != CUBLAS_STATUS_SUCCESS || found == 0)
      throw Error(str("channel_mlp (CUDA, channels-last): cuBLASLt has no algorithm for the ", m, " x ", n, " x ", k,
                      type == CUDA_R_16F ? " fp16" : tf32 ? " TF32" : " fp32", " product (",
                      cublasGetStatusString(st), ")"));
    algo = results[0].algo;
    const bool fast_mode = tf32 || type != CUDA_R_32F;
    if (fast_mode && found > 1) algo = fastest(lt, results, found, o, s);
  }
  void launch(cublasLtHandle_t lt, const cublasLtMatmulAlgo_t& al, const Operands& o, cudaStream_t s) const {
    WAFFLE_CUBLAS_CHECK(cublasLtMatmulDescSetAttribute(desc, CUBLASLT_MATMUL_DESC_BIAS_POINTER, &o.bias,
                                                         sizeof(o.bias)));
    const float alpha = 1.f, beta = o.C ? 1.f : 0.f;
    WAFFLE_CUBLAS_CHECK(cublasLtMatmul(lt, desc, &alpha, o.A, a, o.B, b, &beta, o.C ? o.C : o.D, d, o.D, d, &al,
                                         o.workspace, kWorkspaceBytes, s));
  }
  // In the fast modes (TF32, fp16) the heuristic's candidates are timed once on the call's own
  // operands (each run writes the same D; C is only read) and the fastest is kept: its first
  // choice need not be the fastest at these long, thin shapes. Strict fp32 keeps the first
  // choice, so that its results are the same in every process (timing noise could pick another
  // algorithm, another summation order).
  cublasLtMatmulAlgo_t fastest(cublasLtHandle_t lt, const cublasLtMatmulHeuristicResult_t* r, int n,
                               const Operands& o, cudaStream_t s) const {
    cudaEvent_t start, stop;
    WAFFLE_CUDA_CHECK(cudaEventCreate(&start));
    WAFFLE_CUDA_CHECK(cudaEventCreate(&stop));
    int best = 0;
    float best_ms = 0;
    for (int i = 0; i < n; ++i) {
      launch(lt, r[i].algo, o, s);  // warm-up (loads the kernel)
      WAFFLE_CUDA_CHECK(cudaEventRecord(start, s));
      for (int rep = 0; rep < 3; ++rep) launch(lt, r[i].algo, o, s);
      WAFFLE_CUDA_CHECK(cudaEventRecord(stop, s));
      WAFFLE_CUDA_CHECK(cudaEventSynchronize(stop));
      float ms = 0;
      WAFFLE_CUDA_CHECK(cudaEventElapsedTime(&ms, start, stop));
      if (i == 0 || ms < best_ms) best = i, best_ms = ms;
    }
    cudaEventDestroy(start);
    cudaEventDestroy(stop);
    return r[best].algo;
  }
};

// The thread's products, made on first use and kept (a handful: one per shape and precision).
Product& product(cublasLtHandle_t lt, Product want, const Operands& o, cudaStream_t s) {
  thread_local std::vector<Product> made;
  for (Product& p : made)
    if (p.same(want)) return p;
  want.create(lt, o, s);
  made.push_back(want);
  return made.back();
}

void run(cublasLtHandle_t lt, Product want, const Operands& o, Stream st) {
  want.align[0] = alignment(o.A);
  want.align[1] = alignment(o.B);
  want.align[2] = alignment(o.C ? o.C : o.D);
  want.align[3] = alignment(o.D);
  const Product& p = product(lt, want, o, as_cuda(st));
  p.launch(lt, p.algo, o, as_cuda(st));
}

// Both products: hidden = relu(w1 x + b1), y = w2 hidden + b2 + x, in `type`.
void channel_mlp_last(const void* x, const void* w1, const void* b1, const void* w2, const void* b2, void* y,
                      void* hidden, const MlpShape& s, cudaDataType_t type, Stream st) {
  const int64_t M = s.B * s.N;
  if (M == 0) return;
  if (!hidden) throw Error("channel_mlp (CUDA, channels-last): needs the hidden scratch of B * N * H elements");
  thread_local LtHandle lt;
  void* workspace = malloc_async(kWorkspaceBytes, st);
  Product p1;
  p1.m = s.H, p1.n = M, p1.k = s.F, p1.tf32 = s.tf32, p1.type = type, p1.epilogue = CUBLASLT_EPILOGUE_RELU_BIAS;
  Product p2 = p1;
  p2.m = s.F, p2.k = s.H, p2.epilogue = CUBLASLT_EPILOGUE_BIAS;
  try {
    run(lt.h, p1, Operands{w1, x, nullptr, b1, hidden, workspace}, st);
    run(lt.h, p2, Operands{w2, hidden, x, b2, y, workspace}, st);
  } catch (...) {
    free_async(workspace, st);
    throw;
  }
  free_async(workspace, st);
}

}  // namespace

void channel_mlp_last_fwd(const float* x, const float* w1, const float* b1, const float* w2, const float* b2,
                          float* y, float* hidden, const MlpShape& s, Stream st) {
  channel_mlp_last(x, w1, b1, w2, b2, y, hidden, s, CUDA_R_32F, st);
}

void channel_mlp_last_fwd_f16(const void* x, const void* w1, const void* b1, const void* w2, const void* b2,
                              void* y, void* hidden, const MlpShape& s, Stream st) {
  channel_mlp_last(x, w1, b1, w2, b2, y, hidden, s, CUDA_R_16F, st);
}

}  // namespace waffle::kernels::cuda
