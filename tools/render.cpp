// Bird's-eye view + range image rendering (see tools/render.h).
#include "tools/render.h"

#include <algorithm>
#include <cmath>

#include "io/png.h"

namespace waffle {

void render_segmentation_png(const std::string& path, const float* pts, int64_t n,
                             const std::vector<int32_t>& labels, const ModelConfig& cfg,
                             const std::vector<std::array<uint8_t, 3>>& palette) {
  const double res = 0.1;
  const int bev_w = static_cast<int>(std::ceil((cfg.fov_hi[0] - cfg.fov_lo[0]) / res));
  const int bev_h = static_cast<int>(std::ceil((cfg.fov_hi[1] - cfg.fov_lo[1]) / res));
  const int rw = static_cast<int>(cfg.range_image.width), rh = static_cast<int>(cfg.range_image.height);
  const int row_px = 4, gap = 8;
  const int width = std::max(bev_w, rw), height = bev_h + gap + rh * row_px;
  io::Image img(width, height, 16);
  auto colour = [&](int64_t i) {
    const int c = labels[i];
    return c >= 0 && c < static_cast<int>(palette.size()) ? palette[c] : std::array<uint8_t, 3>{255, 255, 255};
  };
  // Bird's-eye view: lowest points first so the tallest structure is what one sees from above.
  std::vector<int64_t> order(n);
  for (int64_t i = 0; i < n; ++i) order[i] = i;
  std::sort(order.begin(), order.end(), [&](int64_t a, int64_t b) { return pts[a * 4 + 2] < pts[b * 4 + 2]; });
  for (int64_t i : order) {
    const int x = static_cast<int>((pts[i * 4] - cfg.fov_lo[0]) / res);
    const int y = bev_h - 1 - static_cast<int>((pts[i * 4 + 1] - cfg.fov_lo[1]) / res);
    if (x < 0 || x >= bev_w || y < 0 || y >= bev_h) continue;
    auto c = colour(i);
    std::copy(c.begin(), c.end(), img.at(x + (width - bev_w) / 2, y));
  }
  // Range image: the same projection as the model's range cells; nearest point wins.
  const double up = cfg.range_image.fov_up_deg * M_PI / 180, down = cfg.range_image.fov_down_deg * M_PI / 180;
  const double fov = std::abs(up) + std::abs(down);
  std::vector<float> depth(size_t(rw) * rh, INFINITY);
  for (int64_t i = 0; i < n; ++i) {
    const double x = pts[i * 4], y = pts[i * 4 + 1], z = pts[i * 4 + 2];
    const double d = std::sqrt(x * x + y * y + z * z);
    if (d <= 0) continue;
    const int u = std::clamp(static_cast<int>(std::floor(0.5 * (-std::atan2(y, x) / M_PI + 1) * rw)), 0, rw - 1);
    const int v = std::clamp(static_cast<int>(std::floor((1 - (std::asin(z / d) + std::abs(down)) / fov) * rh)), 0, rh - 1);
    if (d >= depth[size_t(v) * rw + u]) continue;
    depth[size_t(v) * rw + u] = static_cast<float>(d);
    auto c = colour(i);
    for (int r = 0; r < row_px; ++r) std::copy(c.begin(), c.end(), img.at(u + (width - rw) / 2, bev_h + gap + v * row_px + r));
  }
  io::write_png(path, img);
}

}  // namespace waffle
