// RGB images written as PNG (libpng), atomically (temporary file + rename).
#pragma once
#include <cstdint>
#include <string>
#include <vector>

namespace waffle::io {

struct Image {
  int width = 0, height = 0;
  std::vector<uint8_t> rgb;  // [height, width, 3]
  Image(int w, int h, uint8_t grey = 0) : width(w), height(h), rgb(size_t(w) * h * 3, grey) {}
  uint8_t* at(int x, int y) { return rgb.data() + (size_t(y) * width + x) * 3; }
};

void write_png(const std::string& path, const Image& img);

}  // namespace waffle::io
