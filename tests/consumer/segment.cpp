// A product's C++ use of waffle (installed headers only): segments the first points of a
// SemanticKITTI .bin scan and prints how many got a label and the label histogram, in the same
// format as segment.c, so the test can compare the two APIs.
// usage: segment_cpp WEIGHTS.safetensors SCAN.bin POINTS
#include <cstdio>
#include <cstdlib>
#include <fstream>
#include <vector>

#include "model/pipeline.h"

int main(int argc, char** argv) {
  if (argc != 4) {
    std::fprintf(stderr, "usage: %s WEIGHTS SCAN.bin POINTS\n", argv[0]);
    return 2;
  }
  std::vector<float> points(4 * std::strtoll(argv[3], nullptr, 10));
  std::ifstream in(argv[2], std::ios::binary);
  in.read(reinterpret_cast<char*>(points.data()), std::streamsize(points.size() * sizeof(float)));
  points.resize(size_t(in.gcount()) / sizeof(float) / 4 * 4);
  const int64_t n = int64_t(points.size() / 4);
  try {
    const waffle::Pipeline p = waffle::Pipeline::load(argv[1], "", waffle::Device::CPU);
    const waffle::SegmentResult r = p.segment(points.data(), n);
    const int64_t classes = p.config().classes;
    std::vector<int64_t> hist(classes, 0);
    int64_t labelled = 0;
    for (int32_t l : r.labels)
      if (l >= 0 && l < classes) ++hist[l], ++labelled;
    std::printf("points %lld classes %lld labelled %lld histogram", (long long)n, (long long)classes,
                (long long)labelled);
    for (int64_t c = 0; c < classes; ++c) std::printf(" %lld", (long long)hist[c]);
    std::printf("\n");
  } catch (const waffle::Error& e) {
    std::fprintf(stderr, "segment_cpp: %s\n", e.what());
    return 1;
  }
  return 0;
}
