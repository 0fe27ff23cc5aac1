// The one main() of waffle_bench: prints the device so every figure names where it ran.
#include <benchmark/benchmark.h>

#include "kernels/device.h"

int main(int argc, char** argv) {
  benchmark::AddCustomContext("cuda_device", waffle::kernels::cuda::device_description());
  benchmark::Initialize(&argc, argv);
  if (benchmark::ReportUnrecognizedArguments(argc, argv)) return 1;
  benchmark::RunSpecifiedBenchmarks();
  benchmark::Shutdown();
  return 0;
}
