// `waffle plot RUN_DIR/metrics.csv [-o curves.png]`: the training loss (raw and smoothed, with
// its cross-entropy and Lovasz parts) and the validation mIoU against the step, drawn to a PNG
// with labeled axes. Text uses a built-in 5x7 bitmap font (digits, capitals, a few signs).
#include <algorithm>
#include <array>
#include <cmath>
#include <cstdio>
#include <filesystem>
#include <fstream>
#include <sstream>

#include "io/png.h"
#include "tools/cli_util.h"
#include "tools/commands.h"

namespace waffle {
namespace {

using Rgb = std::array<uint8_t, 3>;
constexpr Rgb kBlack{0, 0, 0}, kGrid{225, 225, 225}, kRaw{170, 200, 240}, kLoss{20, 70, 170},
    kCe{230, 120, 20}, kLovasz{40, 150, 60}, kMiou{200, 30, 40}, kText{40, 40, 40};

struct Glyph {
  char c;
  uint8_t rows[7];  // bit 4 = leftmost column
};
constexpr Glyph kFont[] = {
    {'0', {0x0E, 0x11, 0x13, 0x15, 0x19, 0x11, 0x0E}}, {'1', {0x04, 0x0C, 0x04, 0x04, 0x04, 0x04, 0x0E}},
    {'2', {0x0E, 0x11, 0x01, 0x02, 0x04, 0x08, 0x1F}}, {'3', {0x1F, 0x02, 0x04, 0x02, 0x01, 0x11, 0x0E}},
    {'4', {0x02, 0x06, 0x0A, 0x12, 0x1F, 0x02, 0x02}}, {'5', {0x1F, 0x10, 0x1E, 0x01, 0x01, 0x11, 0x0E}},
    {'6', {0x06, 0x08, 0x10, 0x1E, 0x11, 0x11, 0x0E}}, {'7', {0x1F, 0x01, 0x02, 0x04, 0x08, 0x08, 0x08}},
    {'8', {0x0E, 0x11, 0x11, 0x0E, 0x11, 0x11, 0x0E}}, {'9', {0x0E, 0x11, 0x11, 0x0F, 0x01, 0x02, 0x0C}},
    {'A', {0x0E, 0x11, 0x11, 0x11, 0x1F, 0x11, 0x11}}, {'B', {0x1E, 0x11, 0x11, 0x1E, 0x11, 0x11, 0x1E}},
    {'C', {0x0E, 0x11, 0x10, 0x10, 0x10, 0x11, 0x0E}}, {'D', {0x1C, 0x12, 0x11, 0x11, 0x11, 0x12, 0x1C}},
    {'E', {0x1F, 0x10, 0x10, 0x1E, 0x10, 0x10, 0x1F}}, {'F', {0x1F, 0x10, 0x10, 0x1E, 0x10, 0x10, 0x10}},
    {'G', {0x0E, 0x11, 0x10, 0x17, 0x11, 0x11, 0x0F}}, {'H', {0x11, 0x11, 0x11, 0x1F, 0x11, 0x11, 0x11}},
    {'I', {0x0E, 0x04, 0x04, 0x04, 0x04, 0x04, 0x0E}}, {'J', {0x07, 0x02, 0x02, 0x02, 0x02, 0x12, 0x0C}},
    {'K', {0x11, 0x12, 0x14, 0x18, 0x14, 0x12, 0x11}}, {'L', {0x10, 0x10, 0x10, 0x10, 0x10, 0x10, 0x1F}},
    {'M', {0x11, 0x1B, 0x15, 0x15, 0x11, 0x11, 0x11}}, {'N', {0x11, 0x11, 0x19, 0x15, 0x13, 0x11, 0x11}},
    {'O', {0x0E, 0x11, 0x11, 0x11, 0x11, 0x11, 0x0E}}, {'P', {0x1E, 0x11, 0x11, 0x1E, 0x10, 0x10, 0x10}},
    {'Q', {0x0E, 0x11, 0x11, 0x11, 0x15, 0x12, 0x0D}}, {'R', {0x1E, 0x11, 0x11, 0x1E, 0x14, 0x12, 0x11}},
    {'S', {0x0F, 0x10, 0x10, 0x0E, 0x01, 0x01, 0x1E}}, {'T', {0x1F, 0x04, 0x04, 0x04, 0x04, 0x04, 0x04}},
    {'U', {0x11, 0x11, 0x11, 0x11, 0x11, 0x11, 0x0E}}, {'V', {0x11, 0x11, 0x11, 0x11, 0x11, 0x0A, 0x04}},
    {'W', {0x11, 0x11, 0x11, 0x15, 0x15, 0x15, 0x0A}}, {'X', {0x11, 0x11, 0x0A, 0x04, 0x0A, 0x11, 0x11}},
    {'Y', {0x11, 0x11, 0x11, 0x0A, 0x04, 0x04, 0x04}}, {'Z', {0x1F, 0x01, 0x02, 0x04, 0x08, 0x10, 0x1F}},
    {'e', {0x00, 0x00, 0x0E, 0x11, 0x1F, 0x10, 0x0E}}, {'.', {0x00, 0x00, 0x00, 0x00, 0x00, 0x0C, 0x0C}},
    {'-', {0x00, 0x00, 0x00, 0x1F, 0x00, 0x00, 0x00}}, {'+', {0x00, 0x04, 0x04, 0x1F, 0x04, 0x04, 0x00}},
    {'%', {0x18, 0x19, 0x02, 0x04, 0x08, 0x13, 0x03}}, {'(', {0x02, 0x04, 0x08, 0x08, 0x08, 0x04, 0x02}},
    {')', {0x08, 0x04, 0x02, 0x02, 0x02, 0x04, 0x08}}, {':', {0x00, 0x0C, 0x0C, 0x00, 0x0C, 0x0C, 0x00}},
    {'/', {0x00, 0x01, 0x02, 0x04, 0x08, 0x10, 0x00}}, {',', {0x00, 0x00, 0x00, 0x00, 0x0C, 0x04, 0x08}},
    {'=', {0x00, 0x00, 0x1F, 0x00, 0x1F, 0x00, 0x00}}, {'_', {0x00, 0x00, 0x00, 0x00, 0x00, 0x00, 0x1F}},
};

class Canvas {
 public:
  Canvas(int w, int h) : img_(w, h, 255) {}
  void dot(int x, int y, Rgb c) {
    if (x < 0 || y < 0 || x >= img_.width || y >= img_.height) return;
    std::copy(c.begin(), c.end(), img_.at(x, y));
  }
  void rect(int x0, int y0, int x1, int y1, Rgb c) {
    for (int y = y0; y <= y1; ++y)
      for (int x = x0; x <= x1; ++x) dot(x, y, c);
  }
  void line(double x0, double y0, double x1, double y1, Rgb c, int thick = 1) {
    const int n = int(std::max(std::abs(x1 - x0), std::abs(y1 - y0))) + 1;
    for (int i = 0; i <= n; ++i) {
      const double t = double(i) / n;
      const int x = int(std::lround(x0 + t * (x1 - x0))), y = int(std::lround(y0 + t * (y1 - y0)));
      rect(x, y, x + thick - 1, y + thick - 1, c);
    }
  }
  // Text with its top-left at (x, y), `scale` pixels per font pixel; returns the width.
  int text(int x, int y, const std::string& s, Rgb c, int scale = 2) {
    int cx = x;
    for (char ch : s) {
      const char key = (ch >= 'a' && ch <= 'z' && ch != 'e') ? char(ch - 'a' + 'A') : ch;
      for (const Glyph& g : kFont)
        if (g.c == key)
          for (int r = 0; r < 7; ++r)
            for (int col = 0; col < 5; ++col)
              if (g.rows[r] & (0x10 >> col)) rect(cx + col * scale, y + r * scale, cx + col * scale + scale - 1,
                                                  y + r * scale + scale - 1, c);
      cx += 6 * scale;
    }
    return cx - x;
  }
  static int text_width(const std::string& s, int scale = 2) { return int(s.size()) * 6 * scale; }
  const io::Image& image() const { return img_; }

 private:
  io::Image img_;
};

std::string num(double v) {
  char b[32];
  std::snprintf(b, sizeof b, "%g", std::abs(v) < 1e-12 ? 0.0 : v);
  return b;
}

// About `want` round tick values covering [lo, hi].
std::vector<double> ticks(double lo, double hi, int want = 6) {
  const double raw = (hi - lo) / want, mag = std::pow(10.0, std::floor(std::log10(raw)));
  double step = mag;
  for (double m : {1.0, 2.0, 5.0, 10.0})
    if (m * mag >= raw) {
      step = m * mag;
      break;
    }
  std::vector<double> t;
  for (double v = std::ceil(lo / step) * step; v <= hi + 1e-9 * step; v += step) t.push_back(v);
  return t;
}

struct Series {
  std::vector<double> x, y;
  Rgb color;
  std::string name;
  int thick = 2;
  bool markers = false;
};

void panel(Canvas& cv, int x0, int y0, int w, int h, const std::string& title, const std::string& ylabel,
           const std::vector<Series>& series, double xmax, double ylo, double yhi) {
  const int L = 80, R = 20, T = 34, B = 44;
  const int px0 = x0 + L, px1 = x0 + w - R, py0 = y0 + T, py1 = y0 + h - B;
  if (!(yhi > ylo)) yhi = ylo + 1;
  if (!(xmax > 0)) xmax = 1;
  auto X = [&](double v) { return px0 + (px1 - px0) * v / xmax; };
  auto Y = [&](double v) { return py1 - (py1 - py0) * (v - ylo) / (yhi - ylo); };
  for (double t : ticks(ylo, yhi)) {
    cv.line(px0, Y(t), px1, Y(t), kGrid);
    const std::string s = num(t);
    cv.text(px0 - 8 - Canvas::text_width(s), int(Y(t)) - 7, s, kText);
  }
  for (double t : ticks(0, xmax)) {
    cv.line(X(t), py0, X(t), py1, kGrid);
    const std::string s = num(t);
    cv.text(int(X(t)) - Canvas::text_width(s) / 2, py1 + 8, s, kText);
  }
  cv.line(px0, py0, px0, py1, kBlack, 2);
  cv.line(px0, py1, px1, py1, kBlack, 2);
  cv.text(x0 + L, y0 + 8, title, kBlack);
  cv.text(px1 - Canvas::text_width("STEP"), py1 + 26, "STEP", kText);
  cv.text(x0 + 4, y0 + 8, ylabel, kText);
  int lx = px1;  // legend, right-aligned on the title line
  for (auto it = series.rbegin(); it != series.rend(); ++it) {
    if (it->name.empty()) continue;
    lx -= Canvas::text_width(it->name) + 30;
    cv.rect(lx, y0 + 13, lx + 16, y0 + 16, it->color);
    cv.text(lx + 22, y0 + 8, it->name, kText);
  }
  for (const Series& s : series) {
    for (size_t i = 0; i < s.x.size(); ++i) {
      const double yc = std::clamp(s.y[i], ylo, yhi);
      if (i > 0) cv.line(X(s.x[i - 1]), Y(std::clamp(s.y[i - 1], ylo, yhi)), X(s.x[i]), Y(yc), s.color, s.thick);
      if (s.markers) cv.rect(int(X(s.x[i])) - 3, int(Y(yc)) - 3, int(X(s.x[i])) + 3, int(Y(yc)) + 3, s.color);
    }
  }
  if (series.empty() || series[0].x.empty())
    cv.text((px0 + px1) / 2 - Canvas::text_width("NO DATA YET") / 2, (py0 + py1) / 2, "NO DATA YET", kText);
}

std::vector<double> smooth(const std::vector<double>& y, size_t window) {
  std::vector<double> out(y.size());
  double acc = 0;
  for (size_t i = 0; i < y.size(); ++i) {
    acc += y[i];
    if (i >= window) acc -= y[i - window];
    out[i] = acc / double(std::min(i + 1, window));
  }
  return out;
}

}  // namespace

int cmd_plot(const Args& args) {
  const char* usage = "usage: waffle plot RUN_DIR/metrics.csv [-o curves.png]   (default: curves.png next to it)\n";
  auto a = parse_args(args, {{"o", true}, {"out", true}, {"help", false}}, "plot");
  if (a.has("help")) {
    std::fputs(usage, stdout);
    return 0;
  }
  if (a.positional.size() != 1) {
    std::fputs(usage, stderr);
    return 2;
  }
  namespace fs = std::filesystem;
  std::string path = a.positional[0];
  if (fs::is_directory(path)) path = (fs::path(path) / "metrics.csv").string();
  std::ifstream in(path);
  WAFFLE_CHECK(in.good(), "plot: cannot open '", path, "' (the metrics.csv of a `waffle train` run)");
  std::string line;
  std::getline(in, line);
  std::vector<std::string> cols;
  {
    std::stringstream ss(line);
    std::string c;
    while (std::getline(ss, c, ',')) cols.push_back(c);
  }
  auto col = [&](const char* name) {
    auto it = std::find(cols.begin(), cols.end(), name);
    WAFFLE_CHECK(it != cols.end(), "plot: '", path, "' has no column '", name, "' (header: ", line, ")");
    return size_t(it - cols.begin());
  };
  const size_t c_step = col("step"), c_loss = col("loss"), c_ce = col("ce"), c_lov = col("lovasz"),
               c_miou = col("val_miou");
  std::vector<double> st, loss, ce, lov, vst, miou;
  int lineno = 1;
  while (std::getline(in, line)) {
    ++lineno;
    if (line.empty()) continue;
    std::vector<std::string> f;
    std::stringstream ss(line);
    std::string c;
    while (std::getline(ss, c, ',')) f.push_back(c);
    f.resize(cols.size());
    auto val = [&](size_t i) {
      try {
        return f[i].empty() ? std::nan("") : std::stod(f[i]);
      } catch (const std::exception&) {
        throw Error(str("plot: '", path, "' line ", lineno, ": '", f[i], "' is not a number"));
      }
    };
    const double s = val(c_step);
    if (!std::isnan(val(c_miou))) {
      vst.push_back(s);
      miou.push_back(val(c_miou));
    } else if (!std::isnan(val(c_loss))) {
      st.push_back(s);
      loss.push_back(val(c_loss));
      ce.push_back(val(c_ce));
      lov.push_back(val(c_lov));
    }
  }
  const double xmax = std::max(st.empty() ? 1.0 : st.back(), vst.empty() ? 1.0 : vst.back());
  const size_t win = std::max<size_t>(1, loss.size() / 50);
  double lmax = 0;
  for (double v : loss)
    if (std::isfinite(v)) lmax = std::max(lmax, v);
  Canvas cv(1000, 760);
  panel(cv, 0, 0, 1000, 400, str("TRAINING LOSS (MEAN OF ", win, " STEPS)"), "LOSS",
        {{st, loss, kRaw, "", 1}, {st, smooth(ce, win), kCe, "CE", 2}, {st, smooth(lov, win), kLovasz, "LOVASZ", 2},
         {st, smooth(loss, win), kLoss, "TOTAL", 2}},
        xmax, 0, lmax > 0 ? lmax * 1.05 : 1);
  double mhi = 0;
  for (double v : miou) mhi = std::max(mhi, v);
  panel(cv, 0, 400, 1000, 360, "VALIDATION MIOU (%)", "%", {{vst, miou, kMiou, "MIOU", 2, true}}, xmax, 0,
        mhi > 0 ? std::min(100.0, std::ceil(mhi * 1.15 / 5) * 5) : 10);
  const std::string out = a.get("o", a.get("out", (fs::path(path).parent_path() / "curves.png").string()));
  io::write_png(out, cv.image());
  std::printf("%s: %zu steps, %zu validations%s\n", out.c_str(), st.size(), vst.size(),
              miou.empty() ? "" : str(", last mIoU ", miou.back(), "%").c_str());
  return 0;
}

}  // namespace waffle
