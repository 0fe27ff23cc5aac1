// Hopper's warpgroup products (wgmma, sm_90a) as the few inline-PTX pieces the kernels use:
// 64 x 128 x 16 fp16 products with fp32 accumulators (A from shared memory or from registers, B
// from shared memory), a 64 x 64 x 16 one, 64 x 128 x 8 TF32 ones (A from registers or shared memory), their
// fences and waits, and the shared-memory descriptors.
// Compiled only where __CUDA_ARCH_FEAT_SM90_ALL is defined (an sm_90a target); callers guard
// their use the same way.
#pragma once
#include <cstdint>

namespace waffle::kernels::cuda::wgmma {

// Where hidden channel k sits in a TF32 B operand's k columns when the A fragments are taken
// from fp32 accumulators (mma_tf32_rs below): its k step's 8 in the order the fragments read
// them, 0, 2, 4, 6, 1, 3, 5, 7.
__host__ __device__ constexpr int tf32_fragment_column(int k) { return 8 * (k / 8) + (k % 2) * 4 + (k % 8) / 2; }
static_assert(tf32_fragment_column(0) == 0 && tf32_fragment_column(2) == 1 && tf32_fragment_column(6) == 3 &&
                  tf32_fragment_column(1) == 4 && tf32_fragment_column(7) == 7 && tf32_fragment_column(9) == 12,
              "the A fragments' k order");

// The TF32 products read an fp32 word in shared memory as its top 19 bits: they truncate, and
// truncation's bias (every |v| shrinks) builds up through a residual stream (session 20: the
// trained L12's TF32 labels 99.83-99.92 % of strict's a KITTI scan with the channel mix's
// operands truncated, 99.99-99.997 % with cuBLASLt's rounded ones).
// A word stored as its bits + 2^12 truncates to v rounded to nearest (ties away: cvt.rna's
// TF32) and still gives v back exactly (tf32_unbiased): for an operand the kernel also needs
// exact (the channel mix's residual). (An infinite v reaches the products as a NaN: a row with
// an infinity comes out NaN, where fp32 products might give an infinity.)
constexpr uint32_t kTf32RoundingBias = 1u << 12;
__device__ __forceinline__ float tf32_biased(float v) { return __uint_as_float(__float_as_uint(v) + kTf32RoundingBias); }
__device__ __forceinline__ float tf32_unbiased(float v) {
  return __uint_as_float(__float_as_uint(v) - kTf32RoundingBias);
}
// v rounded to TF32 (10 explicit mantissa bits, to nearest, ties away), as the fp32 bits the
// TF32 products read; tf32_rounded as a float.
__device__ __forceinline__ uint32_t to_tf32(float v) {
  uint32_t r;
  asm("cvt.rna.tf32.f32 %0, %1;" : "=r"(r) : "f"(v));
  return r;
}
__device__ __forceinline__ float tf32_rounded(float v) { return __uint_as_float(to_tf32(v)); }

#if defined(__CUDA_ARCH_FEAT_SM90_ALL)

__device__ __forceinline__ uint32_t smem_address(const void* p) {
  return static_cast<uint32_t>(__cvta_generic_to_shared(p));
}

// A shared-memory operand in the no-swizzle K-major layout: "core matrices" of 8 rows x 16
// bytes, each 128 contiguous bytes; `lbo` bytes between core matrices adjacent along K, `sbo`
// between groups of 8 rows (PTX ISA, "Matrix Descriptor Format"; swizzle mode 0 in bits 62-63).
__device__ __forceinline__ uint64_t descriptor(uint32_t address, uint32_t lbo, uint32_t sbo) {
  auto encode = [](uint32_t v) { return static_cast<uint64_t>((v & 0x3FFFF) >> 4); };
  return encode(address) | encode(lbo) << 16 | encode(sbo) << 32;
}

// A K-major operand with 128-byte swizzling at `address` (PTX ISA, "Shared memory matrix
// layout", as TMA's CU_TENSOR_MAP_SWIZZLE_128B writes it): rows of 128 bytes (64 halves), row r's
// 16-byte chunk c at chunk c ^ (r % 8), 1,024 bytes between groups of 8 rows (so the groups start
// on 1,024-byte boundaries); a k step of 16 columns advances the address by 32 bytes.
__device__ __forceinline__ uint64_t swizzled_descriptor(uint32_t address) {
  return descriptor(address, 16, 1024) | uint64_t{1} << 62;  // layout 1: 128-byte swizzle
}

// The descriptor of the operand `bytes` (a multiple of 16) past `desc`'s: its address field is
// bits 0-13 of the address / 16, which a shared-memory address (below 256 KB) never carries out of.
// Added in the low word only (the same value): the high word, strides and layout, is then the
// same register for every operand, with no carry to make (a 64-bit add took 2 more instructions
// and a copy a product, in the TF32 kernel's SASS).
__device__ __forceinline__ uint64_t descriptor_plus(uint64_t desc, uint32_t bytes) {
  return (desc & ~uint64_t{0xffffffff}) | (static_cast<uint32_t>(desc) + (bytes >> 4));
}

// Orders this thread's register writes before the products that read them (and the next
// products after the accumulators' last reads).
__device__ __forceinline__ void fence() { asm volatile("wgmma.fence.sync.aligned;\n" ::: "memory"); }
__device__ __forceinline__ void commit() { asm volatile("wgmma.commit_group.sync.aligned;\n" ::: "memory"); }
// Until at most kPending committed groups of this warpgroup are still running.
template <int kPending>
__device__ __forceinline__ void wait() {
  asm volatile("wgmma.wait_group.sync.aligned %0;\n" ::"n"(kPending) : "memory");
}
// Shared-memory writes of the generic proxy (st.shared, cp.async) made visible to the
// products, which read through the async proxy.
__device__ __forceinline__ void fence_proxy_async() { asm volatile("fence.proxy.async.shared::cta;\n" ::: "memory"); }
// Keeps the compiler from moving accesses of accumulators across a wait (they are written
// asynchronously, behind its back).
template <int N>
__device__ __forceinline__ void fence_operands(float (&d)[N]) {
#pragma unroll
  for (int i = 0; i < N; ++i) asm volatile("" : "+f"(d[i])::"memory");
}

// d (64 x 128, fp32; thread t of the warpgroup holds rows 16 (t / 32) + (t % 32) / 4 (+ 8) and
// columns 8 j + 2 (t % 4) (+ 1) as d[4 j .. 4 j + 3]) += a (64 x 16) b (16 x 128); the _first
// forms set d = a b (d's old values are not inputs, so they need not stay alive before it).
// a and b K-major fp16 in shared memory (mma_ss), or a in registers as mma.sync m16n8k16's A
// fragment of the warp's 16 rows (mma_rs): (row, column) pairs (r, 2q), (r + 8, 2q),
// (r, 8 + 2q), (r + 8, 8 + 2q) with r = (t % 32) / 4, q = t % 4.
//
// The 64 accumulators of a 64 x 128 product: their place in the instruction, and as operands
// with constraint c ("+f": read and written; "=f": written only).
#define WAFFLE_WGMMA_D64 \
  "%0, %1, %2, %3, %4, %5, %6, %7, %8, %9, %10, %11, %12, %13, %14, %15, " \
  "%16, %17, %18, %19, %20, %21, %22, %23, %24, %25, %26, %27, %28, %29, %30, %31, " \
  "%32, %33, %34, %35, %36, %37, %38, %39, %40, %41, %42, %43, %44, %45, %46, %47, " \
  "%48, %49, %50, %51, %52, %53, %54, %55, %56, %57, %58, %59, %60, %61, %62, %63"
#define WAFFLE_WGMMA_D64_OPERANDS(c) \
  c(d[0]), c(d[1]), c(d[2]), c(d[3]), c(d[4]), c(d[5]), c(d[6]), c(d[7]), \
  c(d[8]), c(d[9]), c(d[10]), c(d[11]), c(d[12]), c(d[13]), c(d[14]), c(d[15]), \
  c(d[16]), c(d[17]), c(d[18]), c(d[19]), c(d[20]), c(d[21]), c(d[22]), c(d[23]), \
  c(d[24]), c(d[25]), c(d[26]), c(d[27]), c(d[28]), c(d[29]), c(d[30]), c(d[31]), \
  c(d[32]), c(d[33]), c(d[34]), c(d[35]), c(d[36]), c(d[37]), c(d[38]), c(d[39]), \
  c(d[40]), c(d[41]), c(d[42]), c(d[43]), c(d[44]), c(d[45]), c(d[46]), c(d[47]), \
  c(d[48]), c(d[49]), c(d[50]), c(d[51]), c(d[52]), c(d[53]), c(d[54]), c(d[55]), \
  c(d[56]), c(d[57]), c(d[58]), c(d[59]), c(d[60]), c(d[61]), c(d[62]), c(d[63])

__device__ __forceinline__ void mma_ss_n128_first(float (&d)[64], uint64_t a, uint64_t b) {
  asm volatile("{\n.reg .pred p;\nsetp.ne.b32 p, 0, 0;\n"
               "wgmma.mma_async.sync.aligned.m64n128k16.f32.f16.f16 {" WAFFLE_WGMMA_D64
               "}, %64, %65, p, 1, 1, 0, 0;\n}\n"
               : WAFFLE_WGMMA_D64_OPERANDS("=f")
               : "l"(a), "l"(b));
}

__device__ __forceinline__ void mma_ss_n128(float (&d)[64], uint64_t a, uint64_t b) {
  asm volatile("{\n.reg .pred p;\nsetp.ne.b32 p, 1, 0;\n"
               "wgmma.mma_async.sync.aligned.m64n128k16.f32.f16.f16 {" WAFFLE_WGMMA_D64
               "}, %64, %65, p, 1, 1, 0, 0;\n}\n"
               : WAFFLE_WGMMA_D64_OPERANDS("+f")
               : "l"(a), "l"(b));
}

__device__ __forceinline__ void mma_rs_n128_first(float (&d)[64], const uint32_t (&a)[4], uint64_t b) {
  asm volatile("{\n.reg .pred p;\nsetp.ne.b32 p, 0, 0;\n"
               "wgmma.mma_async.sync.aligned.m64n128k16.f32.f16.f16 {" WAFFLE_WGMMA_D64
               "}, {%64, %65, %66, %67}, %68, p, 1, 1, 0;\n}\n"
               : WAFFLE_WGMMA_D64_OPERANDS("=f")
               : "r"(a[0]), "r"(a[1]), "r"(a[2]), "r"(a[3]), "l"(b));
}

__device__ __forceinline__ void mma_rs_n128(float (&d)[64], const uint32_t (&a)[4], uint64_t b) {
  asm volatile("{\n.reg .pred p;\nsetp.ne.b32 p, 1, 0;\n"
               "wgmma.mma_async.sync.aligned.m64n128k16.f32.f16.f16 {" WAFFLE_WGMMA_D64
               "}, {%64, %65, %66, %67}, %68, p, 1, 1, 0;\n}\n"
               : WAFFLE_WGMMA_D64_OPERANDS("+f")
               : "r"(a[0]), "r"(a[1]), "r"(a[2]), "r"(a[3]), "l"(b));
}

// TF32: d (64 x 128) += a (64 x 8) b (8 x 128), a in registers as mma.sync m16n8k8's TF32 A
// fragment of the warp's 16 rows: (row, column) (r, q), (r + 8, q), (r, q + 4), (r + 8, q + 4),
// b K-major TF32 in shared memory (a k step: 32 bytes). Taking an fp32 accumulator fragment,
// columns (2q, 2q + 1) of each 8, as this A reads a k step's columns in the order 0, 2, 4, 6,
// 1, 3, 5, 7: the B operand is stored with its k columns in that order.
__device__ __forceinline__ void mma_tf32_rs_n128_first(float (&d)[64], const uint32_t (&a)[4], uint64_t b) {
  asm volatile("{\n.reg .pred p;\nsetp.ne.b32 p, 0, 0;\n"
               "wgmma.mma_async.sync.aligned.m64n128k8.f32.tf32.tf32 {" WAFFLE_WGMMA_D64
               "}, {%64, %65, %66, %67}, %68, p, 1, 1;\n}\n"
               : WAFFLE_WGMMA_D64_OPERANDS("=f")
               : "r"(a[0]), "r"(a[1]), "r"(a[2]), "r"(a[3]), "l"(b));
}

__device__ __forceinline__ void mma_tf32_rs_n128(float (&d)[64], const uint32_t (&a)[4], uint64_t b) {
  asm volatile("{\n.reg .pred p;\nsetp.ne.b32 p, 1, 0;\n"
               "wgmma.mma_async.sync.aligned.m64n128k8.f32.tf32.tf32 {" WAFFLE_WGMMA_D64
               "}, {%64, %65, %66, %67}, %68, p, 1, 1;\n}\n"
               : WAFFLE_WGMMA_D64_OPERANDS("+f")
               : "r"(a[0]), "r"(a[1]), "r"(a[2]), "r"(a[3]), "l"(b));
}

// TF32 with both operands K-major in shared memory (a k step of 8: 32 bytes; the products read
// fp32 words' top 19 bits).
__device__ __forceinline__ void mma_tf32_ss_n128_first(float (&d)[64], uint64_t a, uint64_t b) {
  asm volatile("{\n.reg .pred p;\nsetp.ne.b32 p, 0, 0;\n"
               "wgmma.mma_async.sync.aligned.m64n128k8.f32.tf32.tf32 {" WAFFLE_WGMMA_D64
               "}, %64, %65, p, 1, 1;\n}\n"
               : WAFFLE_WGMMA_D64_OPERANDS("=f")
               : "l"(a), "l"(b));
}

__device__ __forceinline__ void mma_tf32_ss_n128(float (&d)[64], uint64_t a, uint64_t b) {
  asm volatile("{\n.reg .pred p;\nsetp.ne.b32 p, 1, 0;\n"
               "wgmma.mma_async.sync.aligned.m64n128k8.f32.tf32.tf32 {" WAFFLE_WGMMA_D64
               "}, %64, %65, p, 1, 1;\n}\n"
               : WAFFLE_WGMMA_D64_OPERANDS("+f")
               : "l"(a), "l"(b));
}

#undef WAFFLE_WGMMA_D64_OPERANDS
#undef WAFFLE_WGMMA_D64

// d (64 x 64, fp32; 32 accumulators, the layout of the 64 x 128 form's first 32) (+)= a (64 x
// 16, fp16 registers) b (16 x 64, fp16 K-major in shared memory).
#define WAFFLE_WGMMA_D32 \
  "%0, %1, %2, %3, %4, %5, %6, %7, %8, %9, %10, %11, %12, %13, %14, %15, " \
  "%16, %17, %18, %19, %20, %21, %22, %23, %24, %25, %26, %27, %28, %29, %30, %31"
__device__ __forceinline__ void mma_rs_n64_first(float (&d)[32], const uint32_t (&a)[4], uint64_t b) {
  asm volatile("{\n.reg .pred p;\nsetp.ne.b32 p, 0, 0;\n"
               "wgmma.mma_async.sync.aligned.m64n64k16.f32.f16.f16 {" WAFFLE_WGMMA_D32
               "}, {%32, %33, %34, %35}, %36, p, 1, 1, 0;\n}\n"
               : "=f"(d[0]), "=f"(d[1]), "=f"(d[2]), "=f"(d[3]), "=f"(d[4]), "=f"(d[5]), "=f"(d[6]), "=f"(d[7]),
                 "=f"(d[8]), "=f"(d[9]), "=f"(d[10]), "=f"(d[11]), "=f"(d[12]), "=f"(d[13]), "=f"(d[14]), "=f"(d[15]),
                 "=f"(d[16]), "=f"(d[17]), "=f"(d[18]), "=f"(d[19]), "=f"(d[20]), "=f"(d[21]), "=f"(d[22]),
                 "=f"(d[23]), "=f"(d[24]), "=f"(d[25]), "=f"(d[26]), "=f"(d[27]), "=f"(d[28]), "=f"(d[29]),
                 "=f"(d[30]), "=f"(d[31])
               : "r"(a[0]), "r"(a[1]), "r"(a[2]), "r"(a[3]), "l"(b));
}
__device__ __forceinline__ void mma_rs_n64(float (&d)[32], const uint32_t (&a)[4], uint64_t b) {
  asm volatile("{\n.reg .pred p;\nsetp.ne.b32 p, 1, 0;\n"
               "wgmma.mma_async.sync.aligned.m64n64k16.f32.f16.f16 {" WAFFLE_WGMMA_D32
               "}, {%32, %33, %34, %35}, %36, p, 1, 1, 0;\n}\n"
               : "+f"(d[0]), "+f"(d[1]), "+f"(d[2]), "+f"(d[3]), "+f"(d[4]), "+f"(d[5]), "+f"(d[6]), "+f"(d[7]),
                 "+f"(d[8]), "+f"(d[9]), "+f"(d[10]), "+f"(d[11]), "+f"(d[12]), "+f"(d[13]), "+f"(d[14]), "+f"(d[15]),
                 "+f"(d[16]), "+f"(d[17]), "+f"(d[18]), "+f"(d[19]), "+f"(d[20]), "+f"(d[21]), "+f"(d[22]),
                 "+f"(d[23]), "+f"(d[24]), "+f"(d[25]), "+f"(d[26]), "+f"(d[27]), "+f"(d[28]), "+f"(d[29]),
                 "+f"(d[30]), "+f"(d[31])
               : "r"(a[0]), "r"(a[1]), "r"(a[2]), "r"(a[3]), "l"(b));
}
#undef WAFFLE_WGMMA_D32

#endif  // __CUDA_ARCH_FEAT_SM90_ALL

}  // namespace waffle::kernels::cuda::wgmma
