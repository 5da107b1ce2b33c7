// Exact tile compositing of binned 2D Gaussians on the CPU, forward and backward, as
// XLA FFI custom calls (see jaxrig/native/__init__.py, which builds and registers this
// file, and jaxrig/tiles.py, whose pure-JAX `composite` is the reference it must equal).
//
// Why a kernel at all: the pure-JAX compositor is a while loop over unit batches with a
// sequential loop over depth slots inside; on XLA:CPU every slot iteration is a handful
// of small thunks, so the loops cost far more in dispatch than in arithmetic. Here one
// call walks every tile's front-to-back list in plain loops vectorised over the tile's
// pixels, and tiles are shared among threads.
//
// Semantics (gsplat's, identical to tiles.py): pixel centres at +0.5; per slot
//   sigma = 0.5 (a dx^2 + c dy^2) + b dx dy, dx = mean_x - px,
//   alpha = min(0.99, o exp(-sigma)); skip when sigma < 0 or alpha < 1/255;
//   stop before the Gaussian that brings T(1 - alpha) to <= 1e-4; C += alpha T (r, g, b, z).
// The backward recomputes T front to back (no division), starting every pixel's
// cotangent-weighted remainder at A_0 = g_rgbd . rgbd + g_T T_final (everything the
// pixel's output holds), so dL/dalpha_k = T_k gdot_k - A_k / (1 - alpha_k).
//
// Inputs (pool layout of tiles.pool_views; R = V N parameter rows, nt = V T tiles):
//   unit_tile  int32 [U]      pool tile of each unit (>= nt: unused)
//   unit_count int32 [U]      valid slots of each unit
//   unit_gid   int32 [U, C]   parameter row of each slot (>= R: empty)
//   params     f32   [R, 10]  mean_x, mean_y, conic a, b, c, opacity, r, g, b, z
// Units of one tile must be contiguous and front to back (bin_gaussians builds them so).

#include <algorithm>
#include <bit>
#include <atomic>
#include <cstdint>
#include <cstring>
#include <string>
#include <thread>
#include <utility>
#include <vector>

#if defined(__x86_64__) || defined(_M_X64)
#include <xmmintrin.h>
#endif

#include "xla/ffi/api/ffi.h"

namespace ffi = xla::ffi;

namespace {

constexpr float kAlphaMin = 1.0f / 255.0f;
constexpr float kAlphaMax = 0.99f;
constexpr float kTMin = 1e-4f;
constexpr int kNumParams = 10;
constexpr int kMaxPixels = 32 * 32;  // tiles up to 32 px (per-tile state on the stack)

// Eight floats processed together (GCC/Clang vector extensions: AVX with
// -march=native where the CPU has it, pairs of SSE registers otherwise). The pixel
// loops are written on them directly: the auto-vectoriser left them scalar.
typedef float V8 __attribute__((vector_size(32)));
typedef int32_t I8 __attribute__((vector_size(32)));
constexpr int kLanes = 8;

inline V8 Splat(float x) { return V8{} + x; }
inline V8 Select(I8 mask, V8 a, V8 b) { return mask ? a : b; }
inline float Sum(V8 v) {
  float s = 0.0f;
  for (int i = 0; i < kLanes; ++i) s += v[i];
  return s;
}

// exp(x) on [-60, 88] to ~2 ulp (Cephes' expf polynomial). Below -60 the result is
// only ever compared with 1/255 (skipped slots): clamping there keeps every product
// of it far from subnormal floats.
inline V8 ExpNeg(V8 x) {
  x = Select(x < -60.0f, Splat(-60.0f), x);
  x = Select(x > 88.0f, Splat(88.0f), x);
  const V8 h = x * 1.44269504088896341f + 0.5f;
  const I8 ti = __builtin_convertvector(h, I8);  // floor by truncation
  const V8 tr = __builtin_convertvector(ti, V8);
  const V8 fx = Select(tr > h, tr - 1.0f, tr);
  const V8 r = x - fx * 0.693359375f + fx * 2.12194440e-4f;
  V8 y = Splat(1.9875691500e-4f);
  y = y * r + 1.3981999507e-3f;
  y = y * r + 8.3334519073e-3f;
  y = y * r + 4.1665795894e-2f;
  y = y * r + 1.6666665459e-1f;
  y = y * r + 5.0000001201e-1f;
  y = y * r * r + r + 1.0f;
  const I8 bits = (__builtin_convertvector(fx, I8) + 127) << 23;
  return y * std::bit_cast<V8>(bits);
}

struct Layout {
  int64_t tile, tiles_x, tiles_view, num_tiles, num_rows, chunk, num_units;
};

struct TileRange {
  int32_t tile, begin, end;  // units [begin, end)
  int64_t work;              // valid slots, for the schedule
};

// The occupied tiles with their unit ranges, most work first, and the total of their
// valid slots; an error message when some tile's units are not contiguous.
std::string TileRanges(const Layout& L, const int32_t* unit_tile, const int32_t* unit_count,
                       std::vector<TileRange>* out, int64_t* work) {
  std::vector<int32_t> seen(L.num_tiles, 0);
  int32_t prev = -1;
  for (int64_t u = 0; u < L.num_units; ++u) {
    int32_t t = unit_tile[u];
    if (t < 0 || t >= L.num_tiles) { prev = -1; continue; }
    int32_t cnt = std::clamp<int32_t>(unit_count[u], 0, static_cast<int32_t>(L.chunk));
    if (t == prev) {
      out->back().end = static_cast<int32_t>(u + 1);
      out->back().work += cnt;
      continue;
    }
    if (seen[t]) return "units of tile " + std::to_string(t) + " are not contiguous";
    seen[t] = 1;
    out->push_back({t, static_cast<int32_t>(u), static_cast<int32_t>(u + 1), cnt});
    prev = t;
  }
  std::stable_sort(out->begin(), out->end(),
                   [](const TileRange& a, const TileRange& b) { return a.work > b.work; });
  *work = 0;
  for (const auto& r : *out) *work += r.work;
  return "";
}

int NumThreads(int64_t work) {
  int hw = static_cast<int>(std::thread::hardware_concurrency());
  if (const char* env = std::getenv("JAXRIG_NATIVE_THREADS")) hw = std::atoi(env);
  hw = std::clamp(hw, 1, 16);
  if (work < 4096) return 1;  // a thread costs more than it saves
  return hw;
}

// Flush subnormal floats to zero while alive (as XLA:CPU runs its own kernels): a
// subnormal operand costs ~100 cycles on x86, and far-away pixels make many.
class FlushDenormals {
 public:
#if defined(__x86_64__) || defined(_M_X64)
  FlushDenormals() : saved_(_mm_getcsr()) { _mm_setcsr(saved_ | 0x8040); }
  ~FlushDenormals() { _mm_setcsr(saved_); }

 private:
  unsigned int saved_;
#endif
};

// Runs fn(tile_index) over the tiles on `threads` workers (dynamic schedule).
template <typename F>
void ParallelTiles(int threads, size_t num, F&& fn) {
  std::atomic<size_t> next{0};
  auto worker = [&] {
    FlushDenormals ftz;
    for (size_t i = next++; i < num; i = next++) fn(i);
  };
  std::vector<std::thread> pool;
  for (int w = 1; w < threads; ++w) pool.emplace_back(worker);
  worker();
  for (auto& th : pool) th.join();
}

// Pixel-centre coordinates of one tile, row-major, padded to whole vectors with far
// away points (alpha 0 there).
struct Pixels {
  V8 px[kMaxPixels / kLanes], py[kMaxPixels / kLanes];
  int n, nv;  // pixels, vectors
  Pixels(const Layout& L, int32_t pool_tile) {
    const int64_t t = pool_tile % L.tiles_view;
    const float ox = static_cast<float>((t % L.tiles_x) * L.tile);
    const float oy = static_cast<float>((t / L.tiles_x) * L.tile);
    n = static_cast<int>(L.tile * L.tile);
    nv = (n + kLanes - 1) / kLanes;
    for (int p = 0; p < nv * kLanes; ++p) {
      const bool in = p < n;
      px[p / kLanes][p % kLanes] = in ? ox + static_cast<float>(p % L.tile) + 0.5f : -1e6f;
      py[p / kLanes][p % kLanes] = in ? oy + static_cast<float>(p / L.tile) + 0.5f : -1e6f;
    }
  }
};

struct Slot {
  float mx, my, ca, cb, cc, op, r, g, b, z;
};

inline bool LoadSlot(const Layout& L, const float* params, int32_t gid, Slot* q) {
  if (gid < 0 || gid >= L.num_rows) return false;
  std::memcpy(q, params + static_cast<int64_t>(gid) * kNumParams, sizeof(Slot));
  return q->op > 0.0f;
}

// Alpha terms of one slot over one vector of pixels: sigma, e^-sigma, o e^-sigma and
// the clamped alpha, with `ok` = the slot is not skipped here.
struct AlphaTerms {
  V8 dx, dy, e, g, a;
  I8 ok;
  AlphaTerms(const Slot& q, V8 px, V8 py) {
    dx = q.mx - px;
    dy = q.my - py;
    const V8 sig = 0.5f * (q.ca * dx * dx + q.cc * dy * dy) + q.cb * dx * dy;
    e = ExpNeg(-sig);
    g = q.op * e;
    a = Select(g < kAlphaMax, g, Splat(kAlphaMax));
    ok = (sig >= 0.0f) & (a >= kAlphaMin);
  }
};

// One slot's front-to-back step over one vector of pixels (gsplat's skip and stop
// rules): the compositing weight `w` (0 where skipped or stopped) from the
// transmittance `t` in front of the slot; advances T, clears `live` where the stop
// rule fires, and ORs the remaining live lanes into `still`.
struct Step {
  V8 t, w;
  I8 inc;
  Step(const AlphaTerms& at, V8& T, I8& live, I8& still) {
    t = T;
    const I8 ok = at.ok & live;
    const V8 tn = t * (1.0f - at.a);
    inc = ok & (tn > kTMin);
    w = Select(inc, at.a * t, V8{});
    T = Select(inc, tn, t);
    live &= ~(ok & ~inc);
    still |= live;
  }
};

inline bool AnyLane(I8 mask) {
  bool any = false;
  for (int i = 0; i < kLanes; ++i) any |= mask[i] != 0;
  return any;
}

void ForwardTile(const Layout& L, const TileRange& tr, const int32_t* unit_count,
                 const int32_t* unit_gid, const float* params, float* rgbd, float* trans) {
  const Pixels pix(L, tr.tile);
  const int nv = pix.nv;
  V8 T[kMaxPixels / kLanes], C0[kMaxPixels / kLanes], C1[kMaxPixels / kLanes],
      C2[kMaxPixels / kLanes], C3[kMaxPixels / kLanes];
  I8 live[kMaxPixels / kLanes];
  for (int v = 0; v < nv; ++v) {
    T[v] = Splat(1.0f); C0[v] = C1[v] = C2[v] = C3[v] = V8{};
    live[v] = I8{} - 1;
  }
  bool any_live = true;
  for (int32_t u = tr.begin; u < tr.end && any_live; ++u) {
    const int32_t cnt = std::clamp<int32_t>(unit_count[u], 0, static_cast<int32_t>(L.chunk));
    for (int32_t k = 0; k < cnt; ++k) {
      Slot q;
      if (!LoadSlot(L, params, unit_gid[u * L.chunk + k], &q)) continue;
      I8 still = I8{};
      for (int v = 0; v < nv; ++v) {
        const Step st(AlphaTerms(q, pix.px[v], pix.py[v]), T[v], live[v], still);
        C0[v] += st.w * q.r; C1[v] += st.w * q.g; C2[v] += st.w * q.b; C3[v] += st.w * q.z;
      }
      if (!AnyLane(still)) { any_live = false; break; }
    }
  }
  const int n = pix.n;
  float* out = rgbd + static_cast<int64_t>(tr.tile) * 4 * n;
  float* out_t = trans + static_cast<int64_t>(tr.tile) * n;
  for (int p = 0; p < n; ++p) {
    const int v = p / kLanes, i = p % kLanes;
    out[p] = C0[v][i]; out[n + p] = C1[v][i]; out[2 * n + p] = C2[v][i];
    out[3 * n + p] = C3[v][i]; out_t[p] = T[v][i];
  }
}

// Writes every visited slot's gradient to its own row of `slot_grad` ([U, C, 10], the
// layout of unit_gid) and the number of visited slots of each unit to `visited`
// (zeroed by the caller; units after the tile's stop stay 0).
void BackwardTile(const Layout& L, const TileRange& tr, const int32_t* unit_count,
                  const int32_t* unit_gid, const float* params, const float* g_rgbd,
                  const float* g_t, const float* rgbd, const float* trans, float* slot_grad,
                  int32_t* visited) {
  const Pixels pix(L, tr.tile);
  const int n = pix.n, nv = pix.nv;
  const int64_t base = static_cast<int64_t>(tr.tile) * n;
  V8 G0[kMaxPixels / kLanes], G1[kMaxPixels / kLanes], G2[kMaxPixels / kLanes],
      G3[kMaxPixels / kLanes], T[kMaxPixels / kLanes], acc[kMaxPixels / kLanes];
  I8 live[kMaxPixels / kLanes];
  const float* Gi = g_rgbd + 4 * base;
  const float* O = rgbd + 4 * base;
  for (int v = 0; v < nv; ++v) {
    T[v] = Splat(1.0f); live[v] = I8{} - 1;
    for (int i = 0; i < kLanes; ++i) {
      const int p = v * kLanes + i;
      const bool in = p < n;
      G0[v][i] = in ? Gi[p] : 0.0f; G1[v][i] = in ? Gi[n + p] : 0.0f;
      G2[v][i] = in ? Gi[2 * n + p] : 0.0f; G3[v][i] = in ? Gi[3 * n + p] : 0.0f;
      acc[v][i] = in ? Gi[p] * O[p] + Gi[n + p] * O[n + p] + Gi[2 * n + p] * O[2 * n + p] +
                           Gi[3 * n + p] * O[3 * n + p] + g_t[base + p] * trans[base + p]
                     : 0.0f;
    }
  }
  bool any_live = true;
  for (int32_t u = tr.begin; u < tr.end && any_live; ++u) {
    const int32_t cnt = std::clamp<int32_t>(unit_count[u], 0, static_cast<int32_t>(L.chunk));
    for (int32_t k = 0; k < cnt; ++k) {
      const int64_t slot = static_cast<int64_t>(u) * L.chunk + k;
      float* d = slot_grad + slot * kNumParams;
      visited[u] = k + 1;
      Slot q;
      if (!LoadSlot(L, params, unit_gid[slot], &q)) {
        std::fill(d, d + kNumParams, 0.0f);
        continue;
      }
      V8 s_mx{}, s_my{}, s_a{}, s_b{}, s_c{}, s_o{}, s_r{}, s_g{}, s_bl{}, s_z{};
      I8 still = I8{};
      for (int v = 0; v < nv; ++v) {
        const AlphaTerms at(q, pix.px[v], pix.py[v]);
        const Step st(at, T[v], live[v], still);
        const V8 w = st.w;
        const V8 gdot = G0[v] * q.r + G1[v] * q.g + G2[v] * q.b + G3[v] * q.z;
        const V8 ac = acc[v] - gdot * w;
        acc[v] = ac;
        const V8 da = Select(st.inc, st.t * gdot - ac / (1.0f - at.a), V8{});
        const V8 dg = Select(at.g < kAlphaMax, da, V8{});
        const V8 ds = -dg * at.g;
        s_mx += ds * (q.ca * at.dx + q.cb * at.dy);
        s_my += ds * (q.cc * at.dy + q.cb * at.dx);
        s_a += ds * at.dx * at.dx;
        s_b += ds * at.dx * at.dy;
        s_c += ds * at.dy * at.dy;
        s_o += dg * at.e;
        s_r += w * G0[v]; s_g += w * G1[v]; s_bl += w * G2[v]; s_z += w * G3[v];
      }
      d[0] = Sum(s_mx); d[1] = Sum(s_my); d[2] = 0.5f * Sum(s_a); d[3] = Sum(s_b);
      d[4] = 0.5f * Sum(s_c); d[5] = Sum(s_o);
      d[6] = Sum(s_r); d[7] = Sum(s_g); d[8] = Sum(s_bl); d[9] = Sum(s_z);
      if (!AnyLane(still)) { any_live = false; break; }
    }
  }
}

ffi::Error CheckLayout(const Layout& L, ffi::Buffer<ffi::S32>& unit_gid,
                       ffi::Buffer<ffi::F32>& params) {
  if (L.tile < 1 || L.tile * L.tile > kMaxPixels)
    return ffi::Error::InvalidArgument("jaxrig composite: tile side must be 1..32");
  if (L.tiles_x < 1 || L.tiles_view < 1 || L.num_tiles % L.tiles_view != 0)
    return ffi::Error::InvalidArgument("jaxrig composite: inconsistent tile counts");
  if (static_cast<int64_t>(unit_gid.element_count()) != L.num_units * L.chunk)
    return ffi::Error::InvalidArgument("jaxrig composite: unit_gid is not [U, chunk]");
  if (static_cast<int64_t>(params.element_count()) != L.num_rows * kNumParams)
    return ffi::Error::InvalidArgument("jaxrig composite: params is not [R, 10]");
  return ffi::Error::Success();
}

Layout MakeLayout(ffi::Buffer<ffi::S32>& unit_tile, ffi::Buffer<ffi::F32>& params,
                  int64_t tile, int64_t tiles_x, int64_t tiles_view, int64_t num_tiles,
                  int64_t chunk) {
  Layout L;
  L.tile = tile; L.tiles_x = tiles_x; L.tiles_view = tiles_view; L.num_tiles = num_tiles;
  L.chunk = chunk;
  L.num_units = static_cast<int64_t>(unit_tile.element_count());
  L.num_rows = static_cast<int64_t>(params.element_count()) / kNumParams;
  return L;
}

ffi::Error ForwardImpl(ffi::Buffer<ffi::S32> unit_tile, ffi::Buffer<ffi::S32> unit_count,
                       ffi::Buffer<ffi::S32> unit_gid, ffi::Buffer<ffi::F32> params,
                       ffi::ResultBuffer<ffi::F32> rgbd, ffi::ResultBuffer<ffi::F32> trans,
                       int64_t tile, int64_t tiles_x, int64_t tiles_view, int64_t num_tiles,
                       int64_t chunk) {
  const Layout L = MakeLayout(unit_tile, params, tile, tiles_x, tiles_view, num_tiles, chunk);
  if (ffi::Error err = CheckLayout(L, unit_gid, params); err.failure()) return err;
  const int64_t npx = L.tile * L.tile;
  if (static_cast<int64_t>(trans->element_count()) != L.num_tiles * npx ||
      static_cast<int64_t>(rgbd->element_count()) != L.num_tiles * 4 * npx)
    return ffi::Error::InvalidArgument("jaxrig composite: output shapes");
  float* out_rgbd = rgbd->typed_data();
  float* out_t = trans->typed_data();
  // Tiles without units are empty: colour 0, transmittance 1.
  std::fill(out_rgbd, out_rgbd + L.num_tiles * 4 * npx, 0.0f);
  std::fill(out_t, out_t + L.num_tiles * npx, 1.0f);
  std::vector<TileRange> ranges;
  int64_t work = 0;
  std::string msg =
      TileRanges(L, unit_tile.typed_data(), unit_count.typed_data(), &ranges, &work);
  if (!msg.empty()) return ffi::Error::InvalidArgument("jaxrig composite: " + msg);
  const int32_t* cnt = unit_count.typed_data();
  const int32_t* gid = unit_gid.typed_data();
  const float* prm = params.typed_data();
  ParallelTiles(NumThreads(work), ranges.size(), [&](size_t i) {
    ForwardTile(L, ranges[i], cnt, gid, prm, out_rgbd, out_t);
  });
  return ffi::Error::Success();
}

ffi::Error BackwardImpl(ffi::Buffer<ffi::S32> unit_tile, ffi::Buffer<ffi::S32> unit_count,
                        ffi::Buffer<ffi::S32> unit_gid, ffi::Buffer<ffi::F32> params,
                        ffi::Buffer<ffi::F32> g_rgbd, ffi::Buffer<ffi::F32> g_t,
                        ffi::Buffer<ffi::F32> rgbd, ffi::Buffer<ffi::F32> trans,
                        ffi::ResultBuffer<ffi::F32> d_params, int64_t tile, int64_t tiles_x,
                        int64_t tiles_view, int64_t num_tiles, int64_t chunk) {
  const Layout L = MakeLayout(unit_tile, params, tile, tiles_x, tiles_view, num_tiles, chunk);
  if (ffi::Error err = CheckLayout(L, unit_gid, params); err.failure()) return err;
  const int64_t npx = L.tile * L.tile;
  if (static_cast<int64_t>(g_t.element_count()) != L.num_tiles * npx ||
      static_cast<int64_t>(trans.element_count()) != L.num_tiles * npx ||
      static_cast<int64_t>(g_rgbd.element_count()) != L.num_tiles * 4 * npx ||
      static_cast<int64_t>(rgbd.element_count()) != L.num_tiles * 4 * npx ||
      d_params->element_count() != params.element_count())
    return ffi::Error::InvalidArgument("jaxrig composite backward: buffer shapes");
  std::vector<TileRange> ranges;
  int64_t work = 0;
  std::string msg =
      TileRanges(L, unit_tile.typed_data(), unit_count.typed_data(), &ranges, &work);
  if (!msg.empty()) return ffi::Error::InvalidArgument("jaxrig composite: " + msg);
  const int64_t size = L.num_rows * kNumParams;
  float* out = d_params->typed_data();
  std::fill(out, out + size, 0.0f);
  // Slot gradients go to their own rows, then are summed per Gaussian in unit order:
  // the result is the same whatever the thread count and schedule.
  thread_local std::vector<float> slot_grad;
  thread_local std::vector<int32_t> visited;
  slot_grad.resize(static_cast<size_t>(L.num_units * L.chunk * kNumParams));
  visited.assign(static_cast<size_t>(L.num_units), 0);
  const int32_t* cnt = unit_count.typed_data();
  const int32_t* gid = unit_gid.typed_data();
  const float* prm = params.typed_data();
  float* sg = slot_grad.data();
  int32_t* vis = visited.data();
  ParallelTiles(NumThreads(work), ranges.size(), [&](size_t i) {
    BackwardTile(L, ranges[i], cnt, gid, prm, g_rgbd.typed_data(), g_t.typed_data(),
                 rgbd.typed_data(), trans.typed_data(), sg, vis);
  });
  for (int64_t u = 0; u < L.num_units; ++u) {
    for (int32_t k = 0; k < vis[u]; ++k) {
      const int64_t slot = u * L.chunk + k;
      const int32_t g = gid[slot];
      if (g < 0 || g >= L.num_rows) continue;
      const float* src = sg + slot * kNumParams;
      float* dst = out + static_cast<int64_t>(g) * kNumParams;
      for (int j = 0; j < kNumParams; ++j) dst[j] += src[j];
    }
  }
  return ffi::Error::Success();
}

}  // namespace

// The bindings share their leading arguments (unit_tile, unit_count, unit_gid,
// params) and their attributes.
using I32s = ffi::Buffer<ffi::S32>;
using F32s = ffi::Buffer<ffi::F32>;

static auto UnitArgs() { return ffi::Ffi::Bind().Arg<I32s>().Arg<I32s>().Arg<I32s>().Arg<F32s>(); }

template <typename Binding>
static auto TileAttrs(Binding b) {
  return std::move(b)
      .template Attr<int64_t>("tile")
      .template Attr<int64_t>("tiles_x")
      .template Attr<int64_t>("tiles_view")
      .template Attr<int64_t>("num_tiles")
      .template Attr<int64_t>("chunk");
}

XLA_FFI_DEFINE_HANDLER_SYMBOL(JaxrigCompositeForward, ForwardImpl,
                              TileAttrs(UnitArgs().Ret<F32s>().Ret<F32s>()));

XLA_FFI_DEFINE_HANDLER_SYMBOL(
    JaxrigCompositeBackward, BackwardImpl,
    TileAttrs(UnitArgs().Arg<F32s>().Arg<F32s>().Arg<F32s>().Arg<F32s>().Ret<F32s>()));
