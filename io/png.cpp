// PNG writing with libpng, to a temporary file renamed into place.
#include "io/png.h"

#include <png.h>

#include <cstdio>
#include <filesystem>

#include "engine/error.h"

namespace waffle::io {

void write_png(const std::string& path, const Image& img) {
  WAFFLE_CHECK(img.width > 0 && img.height > 0, "write_png: empty image for ", path);
  std::filesystem::path target(path);
  if (target.has_parent_path()) std::filesystem::create_directories(target.parent_path());
  const std::string tmp = path + ".tmp";
  FILE* f = std::fopen(tmp.c_str(), "wb");
  WAFFLE_CHECK(f, "cannot write '", path, "' (is the folder writable?)");
  png_structp png = png_create_write_struct(PNG_LIBPNG_VER_STRING, nullptr, nullptr, nullptr);
  png_infop info = png ? png_create_info_struct(png) : nullptr;
  if (!png || !info || setjmp(png_jmpbuf(png))) {
    png_destroy_write_struct(&png, &info);
    std::fclose(f);
    std::remove(tmp.c_str());
    throw Error(str("write_png: libpng failed writing '", path, "'"));
  }
  png_init_io(png, f);
  png_set_IHDR(png, info, img.width, img.height, 8, PNG_COLOR_TYPE_RGB, PNG_INTERLACE_NONE,
               PNG_COMPRESSION_TYPE_DEFAULT, PNG_FILTER_TYPE_DEFAULT);
  png_write_info(png, info);
  for (int y = 0; y < img.height; ++y)
    png_write_row(png, const_cast<png_bytep>(img.rgb.data() + size_t(y) * img.width * 3));
  png_write_end(png, nullptr);
  png_destroy_write_struct(&png, &info);
  const bool ok = std::fclose(f) == 0;
  if (!ok) {
    std::remove(tmp.c_str());
    throw Error(str("write_png: could not finish '", path, "' (disk full?)"));
  }
  std::filesystem::rename(tmp, path);
}

}  // namespace waffle::io
