// CPU grid filter on the touched cells (see kernels/grid_filter.h): the reference, OpenMP over
// channels. The taps are summed as kernels/cpu/conv_dw.cpp's correlate_plane sums them (bias,
// then each in-plane row's terms, the plane's edge columns left out), with 0 for cells off the
// lists, so the forward is the dense ops' values; weight sums are in double, over the lists.
#include "kernels/grid_filter.h"

#include <cstddef>

namespace waffle::kernels::cpu {
using std::size_t;
namespace {

// bias + the row-major 3x3 kernel k correlated at (h, v), value(r, q) the input at an in-plane
// cell (r, q): conv_dw.cpp's order, term for term.
template <class T, class Value>
T taps(const T* k, T bias, int64_t h, int64_t v, int64_t H, int64_t W, Value value) {
  T acc = bias;
  for (int i = 0; i < 3; ++i) {
    const int64_t r = h + i - 1;
    if (r < 0 || r >= H) continue;
    const T k0 = k[3 * i], k1 = k[3 * i + 1], k2 = k[3 * i + 2];
    if (W == 1)
      acc += k1 * value(r, v);
    else if (v == 0)
      acc += k1 * value(r, 0) + k2 * value(r, 1);
    else if (v == W - 1)
      acc += k0 * value(r, W - 2) + k1 * value(r, W - 1);
    else
      acc += k0 * value(r, v - 1) + k1 * value(r, v) + k2 * value(r, v + 1);
  }
  return acc;
}

// The kernel rotated by 180 degrees (the input gradient's correlation).
template <class T> void flipped(const T* w, T (&f)[9]) {
  for (int t = 0; t < 9; ++t) f[t] = w[8 - t];
}

// A list's values of one channel at key's in-plane neighbour (r, q), 0 off the list.
template <class T> struct ListValue {
  const T* row;         // the list's values of the channel
  const int32_t* at;    // key -> position, or -1
  int64_t base, W;      // the key of the plane's cell (0, 0)
  T operator()(int64_t r, int64_t q) const {
    const int32_t p = at[base + r * W + q];
    return p >= 0 ? row[p] : T(0);
  }
};

}  // namespace

void grid_cells(const int32_t* offsets, int64_t B, int64_t H, int64_t W, std::vector<int32_t>& occ,
                std::vector<int32_t>& need, std::vector<int32_t>& at_occ, std::vector<int32_t>& at_need) {
  const int64_t hw = H * W;
  occ.clear();
  need.clear();
  at_occ.assign(size_t(B * hw), -1);
  at_need.assign(size_t(B * hw), -1);
  auto occupied = [&](int64_t key) { return offsets[key + 1] > offsets[key]; };
  for (int64_t key = 0; key < B * hw; ++key)
    if (occupied(key)) {
      at_occ[size_t(key)] = int32_t(occ.size());
      occ.push_back(int32_t(key));
    }
  for (int64_t key = 0; key < B * hw; ++key) {
    const int64_t base = key / hw * hw, h = key % hw / W, v = key % W;
    bool near = false;
    for (int64_t r = h - 1; r <= h + 1 && !near; ++r)
      for (int64_t q = v - 1; q <= v + 1 && !near; ++q)
        near = r >= 0 && r < H && q >= 0 && q < W && occupied(base + r * W + q);
    if (near) {
      at_need[size_t(key)] = int32_t(need.size());
      need.push_back(int32_t(key));
    }
  }
}

template <class T>
void grid_filter_fwd(const T* x, const int32_t* idx, const ScatterPlanView& plan, const T* weight, const T* w1,
                     const T* b1, const T* w2, const T* b2, const GridCells& gc, const GridFilterShape& s,
                     T* grid, T* hidden, T* y) {
  const int64_t C = s.C, N = s.N, H = s.H, W = s.W, hw = H * W;
  std::vector<T> out(size_t(C * gc.n_occ));
#pragma omp parallel for if (C * (gc.n_occ + gc.n_need) > 4096)
  for (int64_t c = 0; c < C; ++c) {
    T* gr = grid + c * gc.n_occ;
    for (int64_t o = 0; o < gc.n_occ; ++o) {  // the scatter, in plan order (index.cpp's)
      const int64_t key = gc.occ[o], b = key / hw;
      const T* xr = x + (b * C + c) * N;
      const T* wb = weight + b * N;
      double acc = 0;
      for (int32_t j = plan.offsets[key]; j < plan.offsets[key + 1]; ++j) {
        const int32_t n = plan.order[j];
        acc += double(wb[n]) * double(xr[n]);
      }
      gr[o] = static_cast<T>(acc);
    }
    T* hr = hidden + c * gc.n_need;
    for (int64_t j = 0; j < gc.n_need; ++j) {
      const int64_t key = gc.need[j], base = key / hw * hw;
      const T v = taps(w1 + c * 9, b1[c], key % hw / W, key % W, H, W, ListValue<T>{gr, gc.at_occ, base, W});
      hr[j] = v > T(0) ? v : T(0);
    }
    T* orow = out.data() + c * gc.n_occ;
    for (int64_t o = 0; o < gc.n_occ; ++o) {
      const int64_t key = gc.occ[o], base = key / hw * hw;
      orow[o] = taps(w2 + c * 9, b2[c], key % hw / W, key % W, H, W, ListValue<T>{hr, gc.at_need, base, W});
    }
    for (int64_t b = 0; b < s.B; ++b)
      for (int64_t n = 0; n < N; ++n) y[(b * C + c) * N + n] = orow[gc.at_occ[b * hw + idx[b * N + n]]];
  }
}

template <class T>
void grid_filter_bwd(const T* g, const int32_t* idx, const ScatterPlanView& plan, const T* weight, const T* w1,
                     const T* w2, const GridCells& gc, const GridFilterShape& s, const T* grid, const T* hidden,
                     T* gx, T* gw1, T* gb1, T* gw2, T* gb2) {
  const int64_t C = s.C, N = s.N, H = s.H, W = s.W, hw = H * W;
  const bool below = gx || gw1 || gb1;  // anything under dw2 wanted
#pragma omp parallel for if (C * (gc.n_occ + gc.n_need) > 4096)
  for (int64_t c = 0; c < C; ++c) {
    std::vector<T> gout(size_t(gc.n_occ)), ghid(size_t(below ? gc.n_need : 0));
    for (int64_t o = 0; o < gc.n_occ; ++o) {  // the gather's backward: each cell's points, in plan order
      const int64_t key = gc.occ[o], b = key / hw;
      const T* gr = g + (b * C + c) * N;
      double acc = 0;
      for (int32_t j = plan.offsets[key]; j < plan.offsets[key + 1]; ++j) acc += double(gr[plan.order[j]]);
      gout[size_t(o)] = static_cast<T>(acc);
    }
    const T* hr = hidden + c * gc.n_need;
    const T* gridr = grid + c * gc.n_occ;
    // The weight sums of a convolution over its output list: out[] the output gradient, in(r, q)
    // its input; taps (i, j) read input (h + i - 1, v + j - 1).
    auto weight_sums = [&](const T* dout, const int32_t* keys, int64_t n, auto in, T* dw, T* db) {
      double acc[9] = {}, accb = 0;
      for (int64_t p = 0; p < n; ++p) {
        const int64_t key = keys[p], h = key % hw / W, v = key % W;
        const double d = double(dout[p]);
        accb += d;
        for (int i = 0; i < 3; ++i)
          for (int j = 0; j < 3; ++j) {
            const int64_t r = h + i - 1, q = v + j - 1;
            if (r >= 0 && r < H && q >= 0 && q < W) acc[3 * i + j] += d * double(in(key / hw * hw, r, q));
          }
      }
      if (dw)
        for (int t = 0; t < 9; ++t) dw[c * 9 + t] = static_cast<T>(acc[t]);
      if (db) db[c] = static_cast<T>(accb);
    };
    if (gw2 || gb2)
      weight_sums(gout.data(), gc.occ, gc.n_occ,
                  [&](int64_t base, int64_t r, int64_t q) { return ListValue<T>{hr, gc.at_need, base, W}(r, q); },
                  gw2, gb2);
    if (!below) continue;
    T f2[9];
    flipped(w2 + c * 9, f2);
    for (int64_t j = 0; j < gc.n_need; ++j) {  // dw2's input gradient, through the ReLU
      const int64_t key = gc.need[j], base = key / hw * hw;
      const T d = taps(f2, T(0), key % hw / W, key % W, H, W, ListValue<T>{gout.data(), gc.at_occ, base, W});
      ghid[size_t(j)] = hr[j] > T(0) ? d : T(0);
    }
    if (gw1 || gb1)
      weight_sums(ghid.data(), gc.need, gc.n_need,
                  [&](int64_t base, int64_t r, int64_t q) { return ListValue<T>{gridr, gc.at_occ, base, W}(r, q); },
                  gw1, gb1);
    if (!gx) continue;
    T f1[9];
    flipped(w1 + c * 9, f1);
    std::vector<T> ggrid(size_t(gc.n_occ));
    for (int64_t o = 0; o < gc.n_occ; ++o) {  // dw1's input gradient at the occupied cells
      const int64_t key = gc.occ[o], base = key / hw * hw;
      ggrid[size_t(o)] = taps(f1, T(0), key % hw / W, key % W, H, W, ListValue<T>{ghid.data(), gc.at_need, base, W});
    }
    for (int64_t b = 0; b < s.B; ++b)  // the scatter's backward: weight times the cell's gradient
      for (int64_t n = 0; n < N; ++n)
        gx[(b * C + c) * N + n] = weight[b * N + n] * ggrid[size_t(gc.at_occ[b * hw + idx[b * N + n]])];
  }
}

#define WAFFLE_INSTANTIATE(T)                                                                                    \
  template void grid_filter_fwd<T>(const T*, const int32_t*, const ScatterPlanView&, const T*, const T*,         \
                                   const T*, const T*, const T*, const GridCells&, const GridFilterShape&, T*,   \
                                   T*, T*);                                                                      \
  template void grid_filter_bwd<T>(const T*, const int32_t*, const ScatterPlanView&, const T*, const T*,         \
                                   const T*, const GridCells&, const GridFilterShape&, const T*, const T*, T*,   \
                                   T*, T*, T*, T*);
WAFFLE_INSTANTIATE(float)
WAFFLE_INSTANTIATE(double)

}  // namespace waffle::kernels::cpu
