// Tile binning of projected Gaussians on the CPU as an XLA FFI custom call: the work
// units of jaxrig.tiles.bin_gaussians (its pure-JAX version is the reference; the unit
// arrays are equal) by one pass over the Gaussians in depth order and a counting sort
// by tile, instead of an expansion over the pair capacity and a sort of it.
//
// Rules, as in tiles.py:
//   order: visible entries of positive finite depth by depth (ties by index), then all
//     the others by index;
//   every visible Gaussian's tile rectangle of mean +- radius, expanded in rank order,
//     row-major within the rectangle; only the first `max_intersections` expansion
//     slots are kept (the rest are the overflow; the tiles of every Gaussian whose
//     range crosses the capacity are reported as truncated);
//   with conics, a (tile, Gaussian) pair is dropped when the Gaussian cannot reach
//     alpha >= 1/255 over the tile's pixel centres (a conservative bound);
//   each tile's front-to-back list is cut into units of `chunk` slots, tile by tile.
//
// Inputs (one view): means2d f32 [N, 2], radii s32 [N, 2], depths f32 [N],
//   visible pred [N], conics f32 [N, 3], opacities f32 [N].
// Outputs: unit_tile s32 [U] (num_tiles when unused), unit_first s32 [U],
//   unit_last s32 [U], unit_count s32 [U], unit_gid s32 [U, C] (N when empty),
//   stats s32 [4] = num_units, num_intersections, overflow, truncated_pixels.

#include <algorithm>
#include <cmath>
#include <cstdint>
#include <numeric>
#include <vector>

#include "xla/ffi/api/ffi.h"

namespace ffi = xla::ffi;

namespace {

constexpr float kAlphaMin = 1.0f / 255.0f;

struct Rect {
  int32_t x0, x1, y0, y1;
};

// tiles.tile_rects, one Gaussian.
Rect TileRect(float mx, float my, int32_t rx, int32_t ry, bool visible, int64_t tile,
              int64_t tiles_x, int64_t tiles_y) {
  if (!visible) { mx = my = 0.0f; rx = ry = 0; }
  const float ts = static_cast<float>(tile);
  const float lox = std::floor((mx - static_cast<float>(rx)) / ts);
  const float hix = std::ceil((mx + static_cast<float>(rx)) / ts);
  const float loy = std::floor((my - static_cast<float>(ry)) / ts);
  const float hiy = std::ceil((my + static_cast<float>(ry)) / ts);
  auto clip = [](float v, int64_t hi) {  // NaN -> 0, as XLA converts it
    return v >= 0.0f ? static_cast<int32_t>(std::min(v, static_cast<float>(hi))) : 0;
  };
  Rect r{clip(lox, tiles_x), clip(hix, tiles_x), clip(loy, tiles_y), clip(hiy, tiles_y)};
  if (!visible || r.x1 <= r.x0 || r.y1 <= r.y0) { r.x1 = r.x0; r.y1 = r.y0; }
  return r;
}

// tiles._tile_reaches, one pair.
bool TileReaches(int64_t tile, int64_t tiles_x, int64_t t, float mx, float my, float a,
                 float b, float c, float opac) {
  const float ts = static_cast<float>(tile);
  const float ox = static_cast<float>((t % tiles_x) * tile);
  const float oy = static_cast<float>((t / tiles_x) * tile);
  const float dx0 = mx - (ox + ts - 0.5f), dx1 = mx - (ox + 0.5f);
  const float dy0 = my - (oy + ts - 0.5f), dy1 = my - (oy + 0.5f);
  const float a_s = a > 0.0f ? a : 1.0f;
  const float c_s = c > 0.0f ? c : 1.0f;
  auto sig = [&](float dx, float dy) { return 0.5f * (a * dx * dx + c * dy * dy) + b * dx * dy; };
  auto clampf = [](float v, float lo, float hi) { return std::min(std::max(v, lo), hi); };
  const bool inside = (dx0 <= 0.0f) & (dx1 >= 0.0f) & (dy0 <= 0.0f) & (dy1 >= 0.0f);
  float smin = 0.0f;
  if (!inside) {
    const float b0 = sig(dx0, clampf(-b * dx0 / c_s, dy0, dy1));
    const float b1 = sig(dx1, clampf(-b * dx1 / c_s, dy0, dy1));
    const float b2 = sig(clampf(-b * dy0 / a_s, dx0, dx1), dy0);
    const float b3 = sig(clampf(-b * dy1 / a_s, dx0, dx1), dy1);
    smin = std::min(std::min(b0, b1), std::min(b2, b3));
  }
  const float thresh = std::log(std::max(opac, kAlphaMin) * 255.0f);
  return smin <= thresh * (1.0f + 1e-3f) + 1e-3f;
}

ffi::Error BinImpl(ffi::Buffer<ffi::F32> means2d, ffi::Buffer<ffi::S32> radii,
                   ffi::Buffer<ffi::F32> depths, ffi::Buffer<ffi::PRED> visible,
                   ffi::Buffer<ffi::F32> conics, ffi::Buffer<ffi::F32> opacities,
                   ffi::ResultBuffer<ffi::S32> unit_tile, ffi::ResultBuffer<ffi::S32> unit_first,
                   ffi::ResultBuffer<ffi::S32> unit_last, ffi::ResultBuffer<ffi::S32> unit_count,
                   ffi::ResultBuffer<ffi::S32> unit_gid, ffi::ResultBuffer<ffi::S32> stats,
                   int64_t width, int64_t height, int64_t tile, int64_t max_intersections,
                   int64_t chunk, int64_t reach) {
  const int64_t n = static_cast<int64_t>(depths.element_count());
  const int64_t tiles_x = (width + tile - 1) / tile, tiles_y = (height + tile - 1) / tile;
  const int64_t nt = tiles_x * tiles_y;
  const int64_t u_cap = static_cast<int64_t>(unit_tile->element_count());
  if (static_cast<int64_t>(means2d.element_count()) != 2 * n ||
      static_cast<int64_t>(radii.element_count()) != 2 * n ||
      static_cast<int64_t>(visible.element_count()) != n ||
      static_cast<int64_t>(conics.element_count()) != 3 * n ||
      static_cast<int64_t>(opacities.element_count()) != n ||
      static_cast<int64_t>(unit_gid->element_count()) != u_cap * chunk || chunk < 1 ||
      tile < 1 || stats->element_count() != 4)
    return ffi::Error::InvalidArgument("jaxrig binning: buffer shapes");
  const float* m2 = means2d.typed_data();
  const int32_t* rad = radii.typed_data();
  const float* dep = depths.typed_data();
  const bool* vis = visible.typed_data();
  const float* con = conics.typed_data();
  const float* opa = opacities.typed_data();

  // Depth order.
  std::vector<int32_t> order;
  order.reserve(n);
  for (int64_t i = 0; i < n; ++i)
    if (vis[i] && std::isfinite(dep[i]) && dep[i] > 0.0f) order.push_back(static_cast<int32_t>(i));
  std::stable_sort(order.begin(), order.end(),
                   [dep](int32_t a, int32_t b) { return dep[a] < dep[b]; });
  for (int64_t i = 0; i < n; ++i)
    if (!(vis[i] && std::isfinite(dep[i]) && dep[i] > 0.0f)) order.push_back(static_cast<int32_t>(i));

  // Expansion in rank order with the capacity cut and the reach test.
  std::vector<int32_t> pair_tile, pair_gid, tcount(nt, 0), lost(nt, 0);
  pair_tile.reserve(std::min<int64_t>(max_intersections, 1 << 20));
  pair_gid.reserve(pair_tile.capacity());
  int64_t total = 0;
  for (int64_t r = 0; r < n; ++r) {
    const int32_t g = order[r];
    const Rect rc = TileRect(m2[2 * g], m2[2 * g + 1], rad[2 * g], rad[2 * g + 1], vis[g], tile,
                             tiles_x, tiles_y);
    const int64_t w = rc.x1 - rc.x0, cnt = w * (rc.y1 - rc.y0);
    if (cnt <= 0) continue;
    const int64_t start = total;
    total += cnt;
    if (total > max_intersections) {  // this Gaussian loses pairs: its tiles are truncated
      for (int32_t y = rc.y0; y < rc.y1; ++y)
        for (int32_t x = rc.x0; x < rc.x1; ++x) lost[y * tiles_x + x] = 1;
    }
    const int64_t keep = std::min(cnt, max_intersections - start);
    for (int64_t l = 0; l < keep; ++l) {
      const int64_t t = (rc.y0 + l / w) * tiles_x + rc.x0 + l % w;
      if (reach && !TileReaches(tile, tiles_x, t, m2[2 * g], m2[2 * g + 1], con[3 * g],
                                con[3 * g + 1], con[3 * g + 2], opa[g]))
        continue;
      pair_tile.push_back(static_cast<int32_t>(t));
      pair_gid.push_back(g);
      ++tcount[t];
    }
  }

  // Counting sort by tile (stable: rank order within a tile).
  std::vector<int64_t> tstart(nt + 1, 0);
  for (int64_t t = 0; t < nt; ++t) tstart[t + 1] = tstart[t] + tcount[t];
  std::vector<int32_t> sorted(pair_gid.size());
  {
    std::vector<int64_t> fill(tstart.begin(), tstart.end() - 1);
    for (size_t i = 0; i < pair_gid.size(); ++i) sorted[fill[pair_tile[i]]++] = pair_gid[i];
  }

  // Work units, tile by tile.
  int32_t* ut = unit_tile->typed_data();
  int32_t* uf = unit_first->typed_data();
  int32_t* ul = unit_last->typed_data();
  int32_t* uc = unit_count->typed_data();
  int32_t* ug = unit_gid->typed_data();
  std::fill(ut, ut + u_cap, static_cast<int32_t>(nt));
  std::fill(uf, uf + u_cap, 0);
  std::fill(ul, ul + u_cap, 0);
  std::fill(uc, uc + u_cap, 0);
  std::fill(ug, ug + u_cap * chunk, static_cast<int32_t>(n));
  int64_t u = 0;
  for (int64_t t = 0; t < nt; ++t) {
    const int64_t tc = tcount[t];
    for (int64_t k = 0; k * chunk < tc; ++k, ++u) {
      if (u >= u_cap) return ffi::Error::Internal("jaxrig binning: unit capacity exceeded");
      const int64_t c = std::min<int64_t>(chunk, tc - k * chunk);
      ut[u] = static_cast<int32_t>(t);
      uf[u] = k == 0;
      ul[u] = (k + 1) * chunk >= tc;
      uc[u] = static_cast<int32_t>(c);
      std::copy(sorted.begin() + tstart[t] + k * chunk,
                sorted.begin() + tstart[t] + k * chunk + c, ug + u * chunk);
    }
  }
  int64_t truncated = 0;
  for (int64_t t = 0; t < nt; ++t) {
    if (!lost[t]) continue;
    const int64_t pw = std::min(tile, width - (t % tiles_x) * tile);
    const int64_t ph = std::min(tile, height - (t / tiles_x) * tile);
    truncated += pw * ph;
  }
  int32_t* st = stats->typed_data();
  st[0] = static_cast<int32_t>(u);
  st[1] = static_cast<int32_t>(total);
  st[2] = static_cast<int32_t>(std::max<int64_t>(total - max_intersections, 0));
  st[3] = static_cast<int32_t>(truncated);
  return ffi::Error::Success();
}

}  // namespace

using I32s = ffi::Buffer<ffi::S32>;
using F32s = ffi::Buffer<ffi::F32>;

XLA_FFI_DEFINE_HANDLER_SYMBOL(JaxrigBinGaussians, BinImpl,
                              ffi::Ffi::Bind()
                                  .Arg<F32s>()  // means2d
                                  .Arg<I32s>()  // radii
                                  .Arg<F32s>()  // depths
                                  .Arg<ffi::Buffer<ffi::PRED>>()  // visible
                                  .Arg<F32s>()  // conics
                                  .Arg<F32s>()  // opacities
                                  .Ret<I32s>().Ret<I32s>().Ret<I32s>().Ret<I32s>().Ret<I32s>()
                                  .Ret<I32s>()  // unit arrays, stats
                                  .Attr<int64_t>("width")
                                  .Attr<int64_t>("height")
                                  .Attr<int64_t>("tile")
                                  .Attr<int64_t>("max_intersections")
                                  .Attr<int64_t>("chunk")
                                  .Attr<int64_t>("reach"));
