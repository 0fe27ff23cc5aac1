// CPU grid filter on the touched cells (see kernels/grid_filter.h): the reference, OpenMP over
// channels. Each call tabulates every list entry's 9 neighbours' positions in the other list
// once (shared by the channels); the taps are summed by rows as kernels/cpu/conv_dw.cpp's
// correlate_plane sums them, an absent neighbour adding an exact 0, so the forward has the
// dense ops' values; weight sums are in double, over the lists.
#include "kernels/grid_filter.h"
#include "kernels/elementwise.h"

#include <cstddef>

namespace waffle::kernels::cpu {
using std::size_t;
namespace {

// For each key of `keys`, the positions in the other list (at_other) of its 9 neighbours, taps
// in row-major order, `zero` where the neighbour is off the list or off the plane: [n][9].
std::vector<int32_t> neighbour_table(const int32_t* keys, int64_t n, const int32_t* at_other, int32_t zero, int64_t H,
                                     int64_t W) {
  const int64_t hw = H * W;
  std::vector<int32_t> t(size_t(n * 9));
  for (int64_t p = 0; p < n; ++p) {
    const int64_t key = keys[p], base = key / hw * hw, h = key % hw / W, v = key % W;
    for (int i = 0; i < 3; ++i)
      for (int j = 0; j < 3; ++j) {
        const int64_t r = h + i - 1, q = v + j - 1;
        const int32_t at = r >= 0 && r < H && q >= 0 && q < W ? at_other[base + r * W + q] : -1;
        t[size_t(p * 9 + 3 * i + j)] = at >= 0 ? at : zero;
      }
  }
  return t;
}

// bias + the row-major 3x3 kernel k over the 9 values row[nb[t]] (row[zero] = 0), by rows as
// kernels/cpu/conv_dw.cpp sums them (an absent neighbour adds an exact 0).
template <class T> inline T taps(const T* k, T bias, const int32_t* nb, const T* row) {
  T acc = bias;
  for (int i = 0; i < 3; ++i) acc += k[3 * i] * row[nb[3 * i]] + k[3 * i + 1] * row[nb[3 * i + 1]] + k[3 * i + 2] * row[nb[3 * i + 2]];
  return acc;
}

// The kernel rotated by 180 degrees (the input gradient's correlation).
template <class T> void flipped(const T* w, T (&f)[9]) {
  for (int t = 0; t < 9; ++t) f[t] = w[8 - t];
}

// A channel's row of a list with a 0 after it (the tables' `zero` slot).
template <class T> std::vector<T> padded(const T* row, int64_t n) {
  std::vector<T> v(row, row + n);
  v.push_back(T(0));
  return v;
}

// dw2's output at the occupied cells: its taps over a channel's padded hidden row hp.
template <class T>
std::vector<T> filtered_cells(const T* k, T bias, const std::vector<int32_t>& occ_nb, const std::vector<T>& hp,
                              int64_t n_occ) {
  std::vector<T> out(static_cast<size_t>(n_occ));
  for (int64_t o = 0; o < n_occ; ++o) out[size_t(o)] = taps(k, bias, occ_nb.data() + o * 9, hp.data());
  return out;
}

// dw1's output through the ReLU at the needed cells of one channel, from its padded grid row gp.
template <class T>
void hidden_row(const T* k, T bias, const std::vector<int32_t>& need_nb, const std::vector<T>& gp, int64_t n_need,
                T* hr) {
  for (int64_t j = 0; j < n_need; ++j) {
    const T v = taps(k, bias, need_nb.data() + j * 9, gp.data());
    hr[j] = v > T(0) ? v : T(0);
  }
}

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
                     T* grid, T* hidden, T* y, const GridFilterResidual<T>& res) {
  const int64_t C = s.C, N = s.N, hw = s.H * s.W;
  const std::vector<int32_t> need_nb = neighbour_table(gc.need, gc.n_need, gc.at_occ, int32_t(gc.n_occ), s.H, s.W);
  const std::vector<int32_t> occ_nb = neighbour_table(gc.occ, gc.n_occ, gc.at_need, int32_t(gc.n_need), s.H, s.W);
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
    hidden_row(w1 + c * 9, b1[c], need_nb, padded(gr, gc.n_occ), gc.n_need, hr);
    const std::vector<T> out = filtered_cells(w2 + c * 9, b2[c], occ_nb, padded(hr, gc.n_need), gc.n_occ);
    for (int64_t b = 0; b < s.B; ++b) {
      const int64_t row = (b * C + c) * N;
      if (!res.on()) {
        for (int64_t n = 0; n < N; ++n) y[row + n] = out[size_t(gc.at_occ[b * hw + idx[b * N + n]])];
        continue;
      }
      const T f = res.keep ? res.keep[b] : T(1), sc = res.scale[c];  // scaled_residual's roundings
      for (int64_t n = 0; n < N; ++n) {
        const T v = f * (sc * out[size_t(gc.at_occ[b * hw + idx[b * N + n]])]);
        y[row + n] = res.res ? res.res[row + n] + v : v;
      }
    }
  }
}

template <class T>
void grid_filter_bwd(const T* g, const int32_t* idx, const ScatterPlanView& plan, const T* weight, const T* w1,
                     const T* w2, const GridCells& gc, const GridFilterShape& s, const T* grid, const T* hidden,
                     T* gx, T* gw1, T* gb1, T* gw2, T* gb2, const GridFilterResidual<T>& res, const T* b1) {
  const int64_t C = s.C, N = s.N, hw = s.H * s.W;
  const bool below = gx || gw1 || gb1;  // anything under dw2 wanted
  const std::vector<int32_t> need_nb = neighbour_table(gc.need, gc.n_need, gc.at_occ, int32_t(gc.n_occ), s.H, s.W);
  const std::vector<int32_t> occ_nb = neighbour_table(gc.occ, gc.n_occ, gc.at_need, int32_t(gc.n_need), s.H, s.W);
  // A convolution's weight sums over its output list: dout its gradient, in its padded input
  // row, nb the outputs' neighbour table (taps read input (h + i - 1, v + j - 1)).
  auto weight_sums = [](const T* dout, int64_t n, const T* in, const std::vector<int32_t>& nb, int64_t c, T* dw,
                        T* db) {
    double acc[9] = {}, accb = 0;
    for (int64_t p = 0; p < n; ++p) {
      const double d = double(dout[p]);
      accb += d;
      for (int t = 0; t < 9; ++t) acc[t] += d * double(in[nb[size_t(p * 9 + t)]]);
    }
    if (dw)
      for (int t = 0; t < 9; ++t) dw[c * 9 + t] = static_cast<T>(acc[t]);
    if (db) db[c] = static_cast<T>(accb);
  };
  // With the residual folded in: the gathered branch again, for scale's gradient.
  std::vector<T> branch(res.on() && res.dscale ? size_t(s.B * C * N) : 0);
#pragma omp parallel for if (C * (gc.n_occ + gc.n_need) > 4096)
  for (int64_t c = 0; c < C; ++c) {
    std::vector<T> gout(size_t(gc.n_occ + 1));  // padded: the tables' zero slot
    for (int64_t o = 0; o < gc.n_occ; ++o) {    // the gather's backward: each cell's points, in plan order
      const int64_t key = gc.occ[o], b = key / hw;
      const T* gr = g + (b * C + c) * N;
      double acc = 0;
      if (res.on()) {  // the gradient scaled_residual hands the branch, rounded as it rounds it
        const T f = res.keep ? res.keep[b] : T(1), sc = res.scale[c];
        for (int32_t j = plan.offsets[key]; j < plan.offsets[key + 1]; ++j) acc += double(T(f * (sc * gr[plan.order[j]])));
      } else {
        for (int32_t j = plan.offsets[key]; j < plan.offsets[key + 1]; ++j) acc += double(gr[plan.order[j]]);
      }
      gout[size_t(o)] = static_cast<T>(acc);
    }
    std::vector<T> made;  // the hidden row made again (hidden null), bit for bit the forward's
    if (!hidden) {
      made.resize(size_t(gc.n_need));
      hidden_row(w1 + c * 9, b1[c], need_nb, padded(grid + c * gc.n_occ, gc.n_occ), gc.n_need, made.data());
    }
    const T* hr = hidden ? hidden + c * gc.n_need : made.data();
    const std::vector<T> hp = padded(hr, gc.n_need);
    if (!branch.empty()) {
      const std::vector<T> out = filtered_cells(w2 + c * 9, res.b2[c], occ_nb, hp, gc.n_occ);
      for (int64_t b = 0; b < s.B; ++b)
        for (int64_t n = 0; n < N; ++n) branch[size_t((b * C + c) * N + n)] = out[size_t(gc.at_occ[b * hw + idx[b * N + n]])];
    }
    if (gw2 || gb2) weight_sums(gout.data(), gc.n_occ, hp.data(), occ_nb, c, gw2, gb2);
    if (!below) continue;
    T f2[9];
    flipped(w2 + c * 9, f2);
    std::vector<T> ghid(size_t(gc.n_need + 1));
    for (int64_t j = 0; j < gc.n_need; ++j) {  // dw2's input gradient, through the ReLU
      const T d = taps(f2, T(0), need_nb.data() + j * 9, gout.data());
      ghid[size_t(j)] = hr[j] > T(0) ? d : T(0);
    }
    if (gw1 || gb1) weight_sums(ghid.data(), gc.n_need, padded(grid + c * gc.n_occ, gc.n_occ).data(), need_nb, c, gw1, gb1);
    if (!gx) continue;
    T f1[9];
    flipped(w1 + c * 9, f1);
    std::vector<T> ggrid(size_t(gc.n_occ));
    for (int64_t o = 0; o < gc.n_occ; ++o) ggrid[size_t(o)] = taps(f1, T(0), occ_nb.data() + o * 9, ghid.data());
    for (int64_t b = 0; b < s.B; ++b)  // the scatter's backward: weight times the cell's gradient
      for (int64_t n = 0; n < N; ++n)
        gx[(b * C + c) * N + n] = weight[b * N + n] * ggrid[size_t(gc.at_occ[b * hw + idx[b * N + n]])];
  }
  if (!branch.empty()) channel_scale_bwd_weight<T>(branch.data(), g, res.dscale, ChannelShape{s.B, C, N}, res.keep);
}

#define WAFFLE_INSTANTIATE(T)                                                                                    \
  template void grid_filter_fwd<T>(const T*, const int32_t*, const ScatterPlanView&, const T*, const T*,         \
                                   const T*, const T*, const T*, const GridCells&, const GridFilterShape&, T*,   \
                                   T*, T*, const GridFilterResidual<T>&);                                        \
  template void grid_filter_bwd<T>(const T*, const int32_t*, const ScatterPlanView&, const T*, const T*,         \
                                   const T*, const GridCells&, const GridFilterShape&, const T*, const T*, T*,   \
                                   T*, T*, T*, T*, const GridFilterResidual<T>&, const T*);
WAFFLE_INSTANTIATE(float)
WAFFLE_INSTANTIATE(double)

}  // namespace waffle::kernels::cpu
