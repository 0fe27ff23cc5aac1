// The CUDA runtime behind kernels/device.h. Memory comes from the device's default
// stream-ordered pool with an unlimited release threshold, so freed blocks stay cached for the
// next step instead of going back to the driver (our "caching allocator").
#include <atomic>
#include <cstdio>

#include "kernels/cuda/check.cuh"
#include "kernels/cuda/pdl.cuh"
#include "kernels/device.h"
#include "kernels/env_switch.h"
#include "kernels/fused_last.h"

namespace waffle::kernels::cuda {
namespace {
thread_local cudaStream_t t_stream = nullptr;

void configure_pool_once() {
  static bool done = [] {
    int dev = 0;
    WAFFLE_CUDA_CHECK(cudaGetDevice(&dev));
    cudaMemPool_t pool;
    WAFFLE_CUDA_CHECK(cudaDeviceGetDefaultMemPool(&pool, dev));
    uint64_t threshold = UINT64_MAX;
    WAFFLE_CUDA_CHECK(cudaMemPoolSetAttribute(pool, cudaMemPoolAttrReleaseThreshold, &threshold));
    return true;
  }();
  (void)done;
}
}  // namespace

int device_count() {
  int n = 0;
  if (cudaGetDeviceCount(&n) != cudaSuccess) {
    cudaGetLastError();  // clear the sticky "no driver" error
    return 0;
  }
  return n;
}

std::string device_description() {
  if (device_count() == 0) return "none";
  cudaDeviceProp p;
  WAFFLE_CUDA_CHECK(cudaGetDeviceProperties(&p, 0));
  char buf[sizeof p.name + 64];  // the name (up to 256 bytes) and the numbers after it
  std::snprintf(buf, sizeof buf, "%s (sm_%d%d, %d SMs, %.1f GB)", p.name, p.major, p.minor,
                p.multiProcessorCount, p.totalGlobalMem / 1e9);
  return buf;
}

void* malloc_async(size_t bytes, Stream s) {
  configure_pool_once();
  void* p = nullptr;
  cudaError_t err = cudaMallocAsync(&p, bytes, as_cuda(s));
  if (err != cudaSuccess) {
    cudaGetLastError();
    throw Error(str("CUDA out of memory (or no device) allocating ", bytes, " bytes: ",
                    cudaGetErrorString(err), "; reduce the batch size or number of points"));
  }
  return p;
}
void free_async(void* p, Stream s) { WAFFLE_CUDA_CHECK(cudaFreeAsync(p, as_cuda(s))); }

// No wait: our host buffers are pageable, which the driver copies to its staging memory before
// the call returns (CUDA's API synchronization rules), so `src` may be reused at once, and the
// copy is ordered on the stream like a kernel. (A wait here drained the GPU's queue at each
// small upload: two a layer in a training step.)
void memcpy_h2d(void* dst, const void* src, size_t bytes, Stream s) {
  WAFFLE_CUDA_CHECK(cudaMemcpyAsync(dst, src, bytes, cudaMemcpyHostToDevice, as_cuda(s)));
}
std::atomic<int64_t> g_readbacks{0};
int64_t readbacks() { return g_readbacks.load(std::memory_order_relaxed); }
void memcpy_d2h(void* dst, const void* src, size_t bytes, Stream s) {
  g_readbacks.fetch_add(1, std::memory_order_relaxed);
  WAFFLE_CUDA_CHECK(cudaMemcpyAsync(dst, src, bytes, cudaMemcpyDeviceToHost, as_cuda(s)));
  WAFFLE_CUDA_CHECK(cudaStreamSynchronize(as_cuda(s)));
}
void memcpy_d2d(void* dst, const void* src, size_t bytes, Stream s) {
  WAFFLE_CUDA_CHECK(cudaMemcpyAsync(dst, src, bytes, cudaMemcpyDeviceToDevice, as_cuda(s)));
}
void memset_async(void* p, int value, size_t bytes, Stream s) {
  WAFFLE_CUDA_CHECK(cudaMemsetAsync(p, value, bytes, as_cuda(s)));
}
void synchronize(Stream s) { WAFFLE_CUDA_CHECK(cudaStreamSynchronize(as_cuda(s))); }
void check_last_launch(const char* kernel) { WAFFLE_CUDA_LAUNCH_CHECK(kernel); }

Stream current_stream() { return t_stream; }
void set_current_stream(Stream s) { t_stream = as_cuda(s); }
Stream create_stream() {
  cudaStream_t s;
  WAFFLE_CUDA_CHECK(cudaStreamCreateWithFlags(&s, cudaStreamNonBlocking));
  return s;
}
void destroy_stream(Stream s) { WAFFLE_CUDA_CHECK(cudaStreamDestroy(as_cuda(s))); }
void stream_wait(Stream waiter, Stream on) {
  cudaEvent_t e;
  WAFFLE_CUDA_CHECK(cudaEventCreateWithFlags(&e, cudaEventDisableTiming));
  const cudaError_t rec = cudaEventRecord(e, as_cuda(on));
  const cudaError_t wait = rec == cudaSuccess ? cudaStreamWaitEvent(as_cuda(waiter), e, 0) : rec;
  cudaEventDestroy(e);  // released once the wait is done
  WAFFLE_CUDA_CHECK(wait);
}

// Chained launches (kernels/cuda/pdl.cuh): on unless set off or WAFFLE_PDL=0 (H100, session 24:
// the L48 networks alone TF32 9.5-9.6 ms against 9.7-9.8, fp16 5.9 against 6.1-6.2, the same
// labels), and only on Hopper or later, where the attribute exists.
namespace {
std::atomic<bool>& chained_setting() {
  static std::atomic<bool> on{env_switch("WAFFLE_PDL", true)};
  return on;
}
}  // namespace
bool chained_launches() { return chained_setting().load(std::memory_order_relaxed) && device_major() >= 9; }
bool set_chained_launches(bool on) { return chained_setting().exchange(on); }
void chained_launch_refused(cudaError_t err) {
  cudaGetLastError();  // (clear it: the launch is made again unchained)
  if (chained_setting().exchange(false))
    std::fprintf(stderr, "waffle: a chained kernel launch was refused (%s); launching unchained from here on\n",
                 cudaGetErrorString(err));
}

void* event_create() {
  cudaEvent_t e;
  WAFFLE_CUDA_CHECK(cudaEventCreate(&e));
  return e;
}
void event_destroy(void* e) { cudaEventDestroy(static_cast<cudaEvent_t>(e)); }
void event_record(void* e, Stream s) {
  WAFFLE_CUDA_CHECK(cudaEventRecord(static_cast<cudaEvent_t>(e), as_cuda(s)));
}
namespace {
__global__ void spin_k(uint64_t ns) {
  uint64_t t0, t;
  asm volatile("mov.u64 %0, %%globaltimer;" : "=l"(t0));
  do {
    __nanosleep(1000);
    asm volatile("mov.u64 %0, %%globaltimer;" : "=l"(t));
  } while (t - t0 < ns);
}
}  // namespace

void spin(Stream s, int64_t nanoseconds) {
  spin_k<<<1, 1, 0, as_cuda(s)>>>(static_cast<uint64_t>(nanoseconds > 0 ? nanoseconds : 0));
  WAFFLE_CUDA_LAUNCH_CHECK("spin");
}

float event_elapsed_ms(void* start, void* stop) {
  WAFFLE_CUDA_CHECK(cudaEventSynchronize(static_cast<cudaEvent_t>(stop)));
  float ms = 0;
  WAFFLE_CUDA_CHECK(cudaEventElapsedTime(&ms, static_cast<cudaEvent_t>(start),
                                         static_cast<cudaEvent_t>(stop)));
  return ms;
}

}  // namespace waffle::kernels::cuda
