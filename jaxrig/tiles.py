"""Tile binning and exact, work-balanced alpha compositing with a hand-written VJP.

This is the core of `jaxrig.render`; it works on already-projected 2D Gaussians.

Binning
  Gaussians are ranked by camera depth. Each visible Gaussian is expanded, in rank
  order, into the tiles its screen-space bounding box ``mean ± radius`` touches (the
  box is exact for the 1/255 alpha threshold: outside it every pixel has
  ``α < 1/255``). The (tile, rank) intersections, at most ``max_intersections`` of
  them, are sorted by one packed int32 key ``tile << b | rank`` when
  ``bits(tiles) + b <= 31`` and by a two-key sort otherwise, so every tile gets a
  front-to-back list. Intersections past the capacity are dropped, counted, and
  the pixels of the tiles that lost any are reported as truncated.

Work balancing
  Each tile's list is cut into *units* of at most ``chunk`` consecutive entries. A
  crowded tile simply owns many units. Units are processed in batches of ``batch``
  units (a ``while_loop`` whose trip count is the number of *occupied* batches, so
  work follows the real intersection count, not the capacity), each batch looping
  over its slots with ``batch × tile × tile`` pixels vectorised. The K cameras of a
  rig are composited together: `pool_views` merges their units into one pool (tile
  and Gaussian ids offset per view), so one loop serves all views and its trip
  count follows their total work (a ``vmap`` of the loops would instead run every
  view for the longest view's trip count, with selects over whole carried buffers).
  Slot parameters are gathered per batch inside the loop, and results are written
  straight to their units, so the loop touches only occupied batches.

  Compositing is exact (gsplat semantics, stop rule included) in two passes:

  1. every unit computes its transmittance product ``P_u = Π (1 − α)`` over the
     Gaussians that pass the 1/255 test;
  2. a segmented exclusive product over each tile's units gives the transmittance
     ``T_in`` in front of every unit, and each unit composites its slots starting
     from ``T_in``. Because transmittance only decreases, gsplat's stop rule
     ("stop before the Gaussian that would bring T to ≤ 1e-4") is the same as
     "include a Gaussian iff the un-stopped product through it is > 1e-4", which
     each unit can decide locally from ``T_in``. Unit results are then summed
     per tile (the associative "over" of pre-multiplied colours).

Backward (custom VJP)
  Per pixel, ``dL/dα_i = T_i (g_c·c_i + g_d z_i) − A_i / (1 − α_i)`` with ``A_i`` the
  cotangent-weighted sum of everything behind Gaussian ``i`` (later contributions and
  the final transmittance). ``A`` at the start of every unit comes from a
  segmented suffix sum of the units' saved contributions, so each unit walks its
  slots front to back (recomputing ``T`` exactly as the forward did) independently
  of the others. Per-slot gradients are summed over the tile's pixels and
  scattered to the Gaussians. Residual memory is O(units × tile²), no per-slot
  state is stored.

On the CPU
  `bin_gaussians` and `composite` run the C++ kernels of `jaxrig.native` by default
  (`RasterConfig.native`). The binning kernel builds the same unit arrays by one pass
  over the Gaussians in depth order and a counting sort by tile. The compositor has
  the same semantics, each tile's list walked front to back in plain loops vectorised
  over its pixels, tiles shared among threads, slot gradients summed per Gaussian in
  unit order (independent of the thread count). The loops above are the reference it
  is tested against and the path on other backends. Measured on the bench's 3-camera
  training step at 320x240 (2-core AMD EPYC): 258-275 ms with the pure-JAX code, 178 ms
  with the native compositor, 134-141 ms with both kernels.

Packed per-Gaussian parameters (``params [N, 10]``, or ``[V, N, 10]`` for V pooled
views; columns): ``mean_x, mean_y`` (pixels, centres at +0.5), conic ``a, b, c``
(``Σ₂⁻¹ = [[a, b], [b, c]]``), opacity, ``r, g, b``, camera depth ``z``.
"""

from __future__ import annotations

import dataclasses
import functools

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jax import Array, lax

__all__ = ["Binning", "RasterConfig", "bin_gaussians", "composite", "pool_views", "NUM_PARAMS"]

NUM_PARAMS = 10
ALPHA_MIN = 1.0 / 255.0
ALPHA_MAX = 0.99
T_MIN = 1e-4
_INT32_MAX = 2**31 - 1


@dataclasses.dataclass(frozen=True)
class RasterConfig:
    """Static rasterizer sizes (hashable; part of the compiled shape).

    Attributes:
      width, height: image size in pixels.
      tile: tile side in pixels.
      chunk: maximum intersections per work unit.
      batch: work units composited together (vectorised) per loop step.
      max_intersections: capacity of the (tile, Gaussian) intersection list.
      num_gaussians: N, the Gaussian capacity.
      force_two_key_sort: use the two-key sort even when a packed key fits (tests).
      num_views: V views composited together from one pool of work units (see
        `pool_views`); `bin_gaussians` bins one view at a time whatever V is.
      native: bin and composite with the CPU kernels of `jaxrig.native` (True), with
        the pure-JAX code of this module (False), or the kernels whenever they are
        built, the default backend is the CPU, the parameters float32 and tiles at most
        32 px (None). Both give the same result to float rounding; the pure-JAX code is
        the reference and the path on GPUs.
    """

    width: int
    height: int
    tile: int
    chunk: int
    batch: int
    max_intersections: int
    num_gaussians: int
    force_two_key_sort: bool = False
    num_views: int = 1
    native: bool | None = None

    @property
    def tiles_x(self) -> int:
        return -(-self.width // self.tile)

    @property
    def tiles_y(self) -> int:
        return -(-self.height // self.tile)

    @property
    def num_tiles(self) -> int:
        return self.tiles_x * self.tiles_y

    @property
    def max_units(self) -> int:
        """Static unit capacity: enough for ``max_intersections`` in any tile layout."""
        u = -(-self.max_intersections // self.chunk) + self.num_tiles
        return -(-u // self.batch) * self.batch

    @property
    def rank_bits(self) -> int:
        return max(1, (self.num_gaussians - 1).bit_length())

    @property
    def packed_key(self) -> bool:
        """Whether ``tile << rank_bits | rank`` fits a non-negative int32 (with a sentinel)."""
        return (not self.force_two_key_sort) and (
            self.num_tiles + 1 <= 2 ** (31 - self.rank_bits) - 1
        )


class Binning(eqx.Module):
    """Work units of the tile lists (all integer, non-differentiable).

    ``U = config.max_units``, ``C = config.chunk``, ``N`` the Gaussian capacity.
    """

    unit_tile: Array
    """``[U]`` int32 tile id of each unit (``num_tiles`` for unused units)."""
    unit_first: Array
    """``[U]`` bool, unit is the first (front-most) of its tile."""
    unit_last: Array
    """``[U]`` bool, unit is the last (back-most) of its tile."""
    unit_count: Array
    """``[U]`` int32 number of valid slots in the unit (0..C)."""
    unit_gid: Array
    """``[U, C]`` int32 Gaussian index per slot, front to back (``N`` for empty slots)."""
    num_units: Array
    """``[]`` int32 number of used units."""
    num_intersections: Array
    """``[]`` int32 number of (tile, Gaussian) intersections before any capacity cut."""
    overflow: Array
    """``[]`` int32 intersections dropped because ``max_intersections`` was too small."""
    truncated_pixels: Array
    """``[]`` int32 image pixels in tiles that lost intersections to the overflow."""


def tile_rects(tile: int, tiles_x: int, tiles_y: int, means2d, radii, visible):
    """Tile rectangle ``[x0, x1) × [y0, y1)`` (int32 ``[N]`` each) of every Gaussian's box.

    Empty (``x0 == x1``) for invisible Gaussians. Pixel ``j`` (centre ``j + 0.5``) lies in
    tile ``j // tile``; the box ``mean ± radius`` covers every pixel with ``α >= 1/255``.
    """
    f = means2d.dtype
    mxy = jnp.where(visible[:, None], means2d, 0.0)
    rad = jnp.where(visible[:, None], radii, 0).astype(f)
    lo = jnp.floor((mxy - rad) / tile)
    hi = jnp.ceil((mxy + rad) / tile)
    x0 = jnp.clip(lo[:, 0], 0, tiles_x).astype(jnp.int32)
    x1 = jnp.clip(hi[:, 0], 0, tiles_x).astype(jnp.int32)
    y0 = jnp.clip(lo[:, 1], 0, tiles_y).astype(jnp.int32)
    y1 = jnp.clip(hi[:, 1], 0, tiles_y).astype(jnp.int32)
    empty = ~visible | (x1 <= x0) | (y1 <= y0)
    x1 = jnp.where(empty, x0, x1)
    y1 = jnp.where(empty, y0, y1)
    return x0, x1, y0, y1


def tile_counts(tiles_x: int, tiles_y: int, x0, x1, y0, y1) -> Array:
    """Exact Gaussians per tile ``[tiles_y, tiles_x]`` int32 via a 2D difference array."""
    one = ((x1 > x0) & (y1 > y0)).astype(jnp.int32)
    diff = jnp.zeros((tiles_y + 1, tiles_x + 1), jnp.int32)
    diff = diff.at[y0, x0].add(one).at[y0, x1].add(-one).at[y1, x0].add(-one).at[y1, x1].add(one)
    return jnp.cumsum(jnp.cumsum(diff, axis=0), axis=1)[:tiles_y, :tiles_x]


def _tile_reaches(cfg: RasterConfig, tile: Array, mxy: Array, conic: Array, opac: Array):
    """Whether a Gaussian can reach ``α >= 1/255`` anywhere in its tile.

    ``tile [M]``, ``mxy [M, 2]``, ``conic [M, 3]``, ``opac [M]``. α >= 1/255 needs
    ``σ <= ln(255 o)``; the minimum of the convex ``σ`` over the rectangle spanned by
    the tile's pixel centres is a lower bound of its minimum over those pixels, so
    dropping the pair when that minimum exceeds the threshold (with a margin) never
    drops a contribution.
    """
    ts = cfg.tile
    f = mxy.dtype
    ox = ((tile % cfg.tiles_x) * ts).astype(f)
    oy = ((tile // cfg.tiles_x) * ts).astype(f)
    # d = mean − pixel over the rectangle of pixel centres.
    dx0, dx1 = mxy[:, 0] - (ox + ts - 0.5), mxy[:, 0] - (ox + 0.5)
    dy0, dy1 = mxy[:, 1] - (oy + ts - 0.5), mxy[:, 1] - (oy + 0.5)
    a, b, c = conic[:, 0], conic[:, 1], conic[:, 2]
    a_s = jnp.where(a > 0, a, 1.0)
    c_s = jnp.where(c > 0, c, 1.0)

    def sig(dx, dy):
        return 0.5 * (a * dx * dx + c * dy * dy) + b * dx * dy

    best = []
    for dx in (dx0, dx1):  # vertical edges: minimise over dy
        best.append(sig(dx, jnp.clip(-b * dx / c_s, dy0, dy1)))
    for dy in (dy0, dy1):  # horizontal edges: minimise over dx
        best.append(sig(jnp.clip(-b * dy / a_s, dx0, dx1), dy))
    inside = (dx0 <= 0) & (dx1 >= 0) & (dy0 <= 0) & (dy1 >= 0)
    smin = jnp.where(inside, 0.0, jnp.minimum(jnp.minimum(best[0], best[1]),
                                              jnp.minimum(best[2], best[3])))
    thresh = jnp.log(jnp.maximum(opac, ALPHA_MIN) * 255.0)
    return smin <= thresh * (1 + 1e-3) + 1e-3


def depth_order(depths: Array, visible: Array) -> Array:
    """``[N]`` int32: the visible entries by increasing ``depths`` (ties by index), then
    every other entry by index — ``argsort(where(visible, depths, inf), stable=True)``
    for visible entries of positive finite depth (a projection's, in front of its near
    plane); a visible entry of any other depth goes with the invisible ones.

    An LSD radix sort of single-operand int32 sorts: positive float32 depths keep their
    order as int32 bit patterns, and those minus the nearest visible one's fit in 31
    bits. Each pass sorts the keys ``digit << b | position`` (``b = bits(N - 1)``, a
    ``31 - b``-bit digit, the position in the previous pass's order breaking ties), and
    only as many passes run as the deepest key needs (two for depths within a factor
    ``2^(2^(2(31-b)-23))`` of each other: 2^32 at N = 2^17). XLA:CPU sorts a
    single int32 operand ~6x faster than the (key, index) pair of a stable argsort
    (131072 entries: 4.6 vs 30 ms).
    """
    n = depths.shape[0]
    ib = max((n - 1).bit_length(), 1)
    db = 31 - ib
    ok = visible & jnp.isfinite(depths) & (depths > 0)
    if db < 8:  # > 2^23 entries: digits too narrow to pay off
        return jnp.argsort(jnp.where(ok, depths, jnp.inf), stable=True).astype(jnp.int32)
    bits = lax.bitcast_convert_type(jnp.where(ok, depths, 1.0).astype(jnp.float32), jnp.int32)
    rel = bits - jnp.min(jnp.where(ok, bits, _INT32_MAX))
    deepest = jnp.max(jnp.where(ok, rel, -1))
    key = jnp.where(ok, rel, deepest + 1)  # the rest: after every visible entry, by index
    iota = jnp.arange(n, dtype=jnp.int32)

    def more(carry):
        p, _ = carry
        return (p * db < 31) & (lax.shift_right_logical(deepest + 1, jnp.minimum(p * db, 30)) > 0)

    def radix_pass(carry):
        p, order = carry
        digit = lax.shift_right_logical(key[order], p * db) & ((1 << db) - 1)
        packed = lax.sort((digit << ib) | iota, is_stable=False)  # keys are unique
        return p + 1, order[packed & ((1 << ib) - 1)]

    return lax.while_loop(more, radix_pass, (jnp.int32(0), iota))[1]


def bin_gaussians(
    cfg: RasterConfig,
    means2d: Array,
    radii: Array,
    depths: Array,
    visible: Array,
    conics: Array | None = None,
    opacities: Array | None = None,
) -> Binning:
    """Build the front-to-back work units of every tile.

    Args:
      cfg: static sizes.
      means2d: ``[N, 2]`` float pixel coordinates (finite for visible Gaussians).
      radii: ``[N, 2]`` int32 screen radii ``(rx, ry)`` in pixels.
      depths: ``[N]`` float camera depth, the sort key (ties keep index order).
      visible: ``[N]`` bool; invisible Gaussians are not binned.
      conics, opacities: optional ``[N, 3]`` / ``[N]``; when given, (tile, Gaussian)
        pairs of the bounding box whose tile the ellipse cannot reach with
        ``α >= 1/255`` are dropped (exact: they would contribute nothing).
    """
    if use_native(cfg, means2d.dtype):
        return _native_bin(cfg, means2d, radii, depths, visible, conics, opacities)
    n = means2d.shape[0]
    ts, tx, ty, nt = cfg.tile, cfg.tiles_x, cfg.tiles_y, cfg.num_tiles
    m_cap, c, u_cap = cfg.max_intersections, cfg.chunk, cfg.max_units

    order = depth_order(depths, visible)
    x0, x1, y0, y1 = tile_rects(cfg.tile, tx, ty, means2d[order], radii[order], visible[order])
    w = x1 - x0
    cnt = w * (y1 - y0)
    vis = cnt > 0
    csum = jnp.cumsum(cnt)
    gstart = csum - cnt
    total = csum[-1]
    # Tiles that lose pairs when the capacity overflows: those of every Gaussian whose
    # range of the depth-major expansion crosses the capacity (its pairs are dropped).
    lost = vis & (csum > m_cap)
    lost_tiles = tile_counts(
        tx, ty, x0, jnp.where(lost, x1, x0), y0, jnp.where(lost, y1, y0)
    ).reshape(nt)

    # Expand: slot m belongs to the (rank-ordered) Gaussian whose range holds m.
    slots = jnp.arange(m_cap, dtype=jnp.int32)
    rank = jnp.zeros((m_cap,), jnp.int32).at[jnp.where(vis, gstart, m_cap)].max(
        jnp.arange(n, dtype=jnp.int32), mode="drop"
    )
    rank = lax.cummax(rank)
    local = slots - gstart[rank]
    wr = jnp.maximum(w[rank], 1)
    tile = (y0[rank] + local // wr) * tx + x0[rank] + local % wr
    slot_ok = slots < total
    if conics is not None:
        g_sorted = order[rank]
        slot_ok &= _tile_reaches(
            cfg, tile, means2d[g_sorted], conics[g_sorted], opacities[g_sorted]
        )
    if cfg.packed_key:
        rb = cfg.rank_bits
        key = jnp.where(slot_ok, (tile << rb) | rank, _INT32_MAX)
        # Valid keys are unique and the sentinels equal: an unstable sort gives the
        # same array (XLA:CPU's is ~7 % faster than its stable one).
        key = lax.sort(key, is_stable=False)
        tile_s = key >> rb
        rank_s = key & ((1 << rb) - 1)
    else:
        tile_s, rank_s = lax.sort(
            (jnp.where(slot_ok, tile, nt), jnp.where(slot_ok, rank, 0)), num_keys=2
        )
    bounds = jnp.searchsorted(tile_s, jnp.arange(nt + 1, dtype=jnp.int32), side="left")
    bounds = bounds.astype(jnp.int32)
    tstart = bounds[:-1]
    tcount = bounds[1:] - bounds[:-1]

    # Truncation report.
    tid = jnp.arange(nt, dtype=jnp.int32)
    pw = jnp.minimum(ts, cfg.width - (tid % tx) * ts)
    ph = jnp.minimum(ts, cfg.height - (tid // tx) * ts)
    truncated = jnp.sum(jnp.where(lost_tiles > 0, pw * ph, 0)).astype(jnp.int32)

    # Work units.
    tunits = (tcount + c - 1) // c
    ucsum = jnp.cumsum(tunits)
    ustart = ucsum - tunits
    n_units = ucsum[-1]
    uid = jnp.arange(u_cap, dtype=jnp.int32)
    utile = jnp.zeros((u_cap,), jnp.int32).at[jnp.where(tunits > 0, ustart, u_cap)].max(
        tid, mode="drop"
    )
    utile = lax.cummax(utile)
    uok = uid < n_units
    chunk = uid - ustart[utile]
    ucount = jnp.where(uok, jnp.clip(tcount[utile] - chunk * c, 0, c), 0)
    idx = (tstart[utile] + chunk * c)[:, None] + jnp.arange(c, dtype=jnp.int32)[None, :]
    sok = jnp.arange(c, dtype=jnp.int32)[None, :] < ucount[:, None]
    gid = jnp.where(sok, order[rank_s[jnp.clip(idx, 0, m_cap - 1)]], n)
    return Binning(
        unit_tile=jnp.where(uok, utile, nt),
        unit_first=uok & (chunk == 0),
        unit_last=uok & ((chunk + 1) * c >= tcount[utile]),
        unit_count=ucount,
        unit_gid=gid.astype(jnp.int32),
        num_units=n_units.astype(jnp.int32),
        num_intersections=total.astype(jnp.int32),
        overflow=jnp.maximum(total - m_cap, 0).astype(jnp.int32),
        truncated_pixels=truncated,
    )


def _native_bin(cfg, means2d, radii, depths, visible, conics, opacities) -> Binning:
    """`bin_gaussians` by the CPU kernel of `jaxrig.native` (the same unit arrays)."""
    from jaxrig import native

    n, u, c = means2d.shape[0], cfg.max_units, cfg.chunk
    reach = conics is not None
    if not reach:
        conics, opacities = jnp.zeros((n, 3), jnp.float32), jnp.zeros((n,), jnp.float32)
    i32 = functools.partial(jax.ShapeDtypeStruct, dtype=jnp.int32)
    sg = lax.stop_gradient
    tile, first, last, count, gid, stats = jax.ffi.ffi_call(
        native.BIN, (i32((u,)), i32((u,)), i32((u,)), i32((u,)), i32((u, c)), i32((4,))),
        vmap_method="sequential")(
        sg(means2d).astype(jnp.float32), radii.astype(jnp.int32),
        sg(depths).astype(jnp.float32), visible.astype(bool),
        sg(conics).astype(jnp.float32), sg(opacities).astype(jnp.float32),
        width=np.int64(cfg.width), height=np.int64(cfg.height), tile=np.int64(cfg.tile),
        max_intersections=np.int64(cfg.max_intersections), chunk=np.int64(c),
        reach=np.int64(reach))
    return Binning(unit_tile=tile, unit_first=first != 0, unit_last=last != 0,
                   unit_count=count, unit_gid=gid, num_units=stats[0],
                   num_intersections=stats[1], overflow=stats[2], truncated_pixels=stats[3])


# ----------------------------------------------------------------------------- views


def pool_views(cfg: RasterConfig, binning: Binning) -> Binning:
    """Pool the work units of ``V = cfg.num_views`` views into one set of ``V·U`` units.

    ``binning`` is `bin_gaussians` vmapped over the views (every field with a leading
    ``[V]``). In the pool, view ``v``'s tile ``t`` is tile ``v·T + t`` (``T`` tiles per
    view, sentinel ``V·T``) and its Gaussian ``i`` is row ``v·N + i`` of the views'
    stacked parameters ``[V·N, 10]`` (sentinel ``V·N``), so one `composite` call
    balances the work of all views at once (a crowded view or tile simply owns more
    units). Counters (``num_intersections``, ``overflow``, ``truncated_pixels``) stay
    per view, ``[V]``; ``num_units`` is the pool's total.
    """
    v = binning.unit_tile.shape[0]
    nt, n = cfg.num_tiles, cfg.num_gaussians
    view = jnp.arange(v, dtype=jnp.int32)
    tile = jnp.where(binning.unit_tile < nt, binning.unit_tile + (view * nt)[:, None], v * nt)
    gid = jnp.where(
        binning.unit_gid < n, binning.unit_gid + (view * n)[:, None, None], v * n
    )
    return Binning(
        unit_tile=tile.reshape(-1),
        unit_first=binning.unit_first.reshape(-1),
        unit_last=binning.unit_last.reshape(-1),
        unit_count=binning.unit_count.reshape(-1),
        unit_gid=gid.reshape(-1, gid.shape[-1]),
        num_units=jnp.sum(binning.num_units).astype(jnp.int32),
        num_intersections=binning.num_intersections,
        overflow=binning.overflow,
        truncated_pixels=binning.truncated_pixels,
    )


# ----------------------------------------------------------------------------- core


def _unit_pixels(cfg: RasterConfig, unit_tile: Array, dtype) -> tuple[Array, Array]:
    """Pixel-centre coordinates ``px, py [..., ts*ts]`` of units' tiles (row-major).

    ``unit_tile [...]`` are pool tile ids (``view · T + tile``; sentinels clamp).
    """
    ts = cfg.tile
    t = jnp.minimum(unit_tile, cfg.num_views * cfg.num_tiles - 1) % cfg.num_tiles
    lx = jnp.tile(jnp.arange(ts, dtype=dtype), ts) + 0.5
    ly = jnp.repeat(jnp.arange(ts, dtype=dtype), ts) + 0.5
    ox = ((t % cfg.tiles_x) * ts).astype(dtype)
    oy = ((t // cfg.tiles_x) * ts).astype(dtype)
    shape = (1,) * ox.ndim + lx.shape
    return ox[..., None] + lx.reshape(shape), oy[..., None] + ly.reshape(shape)


def _alpha_block(tab: Array, px: Array, py: Array):
    """Alphas of a batch: ``tab [10, C, B]``, ``px, py [B, P]`` → arrays ``[C, B, P]``.

    Returns ``(e^{-σ}, o e^{-σ}, α)`` with ``α = 0`` where the slot is skipped
    (``σ < 0`` or ``α < 1/255``; empty slots have opacity 0).
    """
    mx, my, ca, cb, cc, op = (tab[i][..., None] for i in range(6))
    dx = mx - px[None]
    dy = my - py[None]
    sigma = 0.5 * (ca * dx * dx + cc * dy * dy) + cb * dx * dy
    e = jnp.exp(-sigma)
    g = op * e
    alpha = jnp.minimum(ALPHA_MAX, g)
    ok = (sigma >= 0) & (alpha >= ALPHA_MIN)
    return e, g, jnp.where(ok, alpha, 0.0)


def _weights(alpha: Array, t_in: Array, kmax: Array):
    """Compositing weights ``α_k T_k`` of a batch with gsplat's skip and stop rules.

    ``alpha [C, B, P]`` with skipped slots already at 0, ``t_in [B, P]`` the un-stopped
    transmittance in front of the unit, ``kmax`` the slots to visit (later ones are
    empty). Since transmittance never increases, "stop before the Gaussian that brings
    T to <= 1e-4" is exactly "include iff the un-stopped product through it is
    > 1e-4", so only the un-stopped product is carried (a sequential loop over the
    slots, everything else vectorised around it). Returns ``(Σ_k w_k [B, P], w [C, B, P])``
    with ``w = 0`` where not composited.
    """

    def slot(k, st):
        t, wsum, wgt = st
        a = alpha[k]
        tn = t * (1.0 - a)
        w = jnp.where(tn > T_MIN, a * t, 0.0)
        wgt = lax.dynamic_update_index_in_dim(wgt, w, k, 0)
        return jnp.maximum(tn, 1e-30), wsum + w, wgt

    init = (t_in, jnp.zeros_like(t_in), jnp.zeros_like(alpha))
    return lax.fori_loop(0, jnp.minimum(kmax, alpha.shape[0]), slot, init)[1:]


def _backward_slots(alpha: Array, gdot: Array, t_in: Array, a_start: Array, kmax: Array):
    """The sequential part of the VJP: per-slot weights and ``dL/dα``.

    ``alpha, gdot [C, B, P]`` (``gdot = g_rgbd · (r, g, b, z)`` of the slot), ``t_in,
    a_start [B, P]``: transmittance and cotangent-weighted remainder ``A`` in front of
    the unit. With ``A_k`` what lies behind slot k (later contributions and the final
    transmittance), ``dL/dα_k = T_k gdot_k − A_k / (1 − α_k)``.
    """

    def slot(k, st):
        t, acc, wgt, d_alpha = st
        a = alpha[k]
        tn = t * (1.0 - a)
        inc = (tn > T_MIN) & (a > 0)
        w = jnp.where(inc, a * t, 0.0)
        acc = acc - gdot[k] * w
        da = jnp.where(inc, t * gdot[k] - acc / (1.0 - a), 0.0)
        wgt = lax.dynamic_update_index_in_dim(wgt, w, k, 0)
        d_alpha = lax.dynamic_update_index_in_dim(d_alpha, da, k, 0)
        return jnp.maximum(tn, 1e-30), acc, wgt, d_alpha

    init = (t_in, a_start, jnp.zeros_like(alpha), jnp.zeros_like(alpha))
    return lax.fori_loop(0, jnp.minimum(kmax, alpha.shape[0]), slot, init)[2:]


class _Work(eqx.Module):
    """Units in processing order: the first ``n`` of ``perm``, longest first."""

    perm: Array  # [U] unit ids
    n: Array  # [] how many of them need processing
    gid: Array  # [nb, C, B] parameter row of every slot (empty slots: the zero row)
    tile: Array  # [nb, B] pool tile id of every unit
    kmax: Array  # [nb] occupied slots per batch


def _work(cfg: RasterConfig, binning: Binning, need: Array) -> _Work:
    """Order the units with ``need`` first (longest first, so slot loops are short)."""
    b, c = cfg.batch, cfg.chunk
    u = binning.unit_tile.shape[0]
    nb = u // b
    cnt = jnp.where(need, binning.unit_count, -1)
    ib = max((u - 1).bit_length(), 1)
    if (c + 1).bit_length() + ib <= 31:  # = argsort(-cnt, stable=True), one int32 sort
        key = ((c - cnt) << ib) | jnp.arange(u, dtype=jnp.int32)  # unique keys
        perm = lax.sort(key, is_stable=False) & ((1 << ib) - 1)
    else:
        perm = jnp.argsort(-cnt, stable=True).astype(jnp.int32)
    return _Work(
        perm=perm,
        n=jnp.sum(need).astype(jnp.int32),
        gid=binning.unit_gid[perm].reshape(nb, b, c).transpose(0, 2, 1),
        tile=binning.unit_tile[perm].reshape(nb, b),
        kmax=jnp.maximum(cnt[perm], 0).reshape(nb, b).max(axis=1),
    )


def _table(ext: Array, gid: Array) -> Array:
    """Slot parameters ``[10, C, B]`` of one batch (``ext [R + 1, 10]``, ``gid [C, B]``)."""
    return jnp.moveaxis(ext[gid], -1, 0)


def _unpermute(perm: Array, x: Array, fill) -> Array:
    """Results ``[nb, B, ...]`` in processing order → ``[U, ...]`` in unit order."""
    x = x.reshape((perm.shape[0],) + x.shape[2:])
    return jnp.full(x.shape, fill, x.dtype).at[perm].set(x)


def _batched(cfg: RasterConfig, num_units: Array, body, init):
    """``while`` over the occupied unit batches: ``body(i, carry) -> carry``."""
    nb_used = (num_units + cfg.batch - 1) // cfg.batch

    def cond(st):
        return st[0] < nb_used

    def step(st):
        return st[0] + 1, body(st[0], st[1])

    return lax.while_loop(cond, step, (jnp.int32(0), init))[1]


def _segmented_scan(op, values: Array, flags: Array, reverse: bool = False) -> Array:
    """Inclusive segmented scan over axis 0; a segment starts where ``flags`` (in scan order)."""
    fl = flags.reshape(flags.shape + (1,) * (values.ndim - 1))

    def combine(a, b):
        fa, va = a
        fb, vb = b
        return fa | fb, jnp.where(fb, vb, op(va, vb))

    return lax.associative_scan(combine, (fl, values), reverse=reverse)[1]


def _extended(params: Array) -> Array:
    """``[..., N, 10]`` → ``[R + 1, 10]`` rows of all views plus a zero row (empty slots)."""
    flat = params.reshape(-1, NUM_PARAMS)
    return jnp.concatenate([flat, jnp.zeros((1, NUM_PARAMS), flat.dtype)], axis=0)


def _forward(cfg: RasterConfig, binning: Binning, params: Array):
    ts, b = cfg.tile, cfg.batch
    npx = ts * ts
    u = binning.unit_tile.shape[0]
    nb = u // b
    nt = cfg.num_views * cfg.num_tiles
    f = params.dtype
    ext = _extended(params)
    valid = binning.unit_tile < nt

    # Pass 1: transmittance product of every unit that has a successor (no stop rule).
    w1 = _work(cfg, binning, valid & ~binning.unit_last)

    def body1(i, prod):
        px, py = _unit_pixels(cfg, w1.tile[i], f)
        alpha = _alpha_block(_table(ext, w1.gid[i]), px, py)[2]
        pr = jnp.prod(1.0 - alpha, axis=0)
        return lax.dynamic_update_index_in_dim(prod, pr, i, 0)

    prod = _batched(cfg, w1.n, body1, jnp.ones((nb, b, npx), f))
    prod = _unpermute(w1.perm, prod, 1.0)
    incl = _segmented_scan(jnp.multiply, prod, binning.unit_first)
    shifted = jnp.concatenate([jnp.ones((1, npx), f), incl[:-1]])
    t_in = jnp.where(binning.unit_first[:, None], 1.0, shifted)

    # Pass 2: composite every unit that is not hidden, from its incoming transmittance.
    active = valid & jnp.any(t_in > T_MIN, axis=1)
    w2 = _work(cfg, binning, active)
    t_in_b = t_in[w2.perm].reshape(nb, b, npx)

    perm2 = w2.perm.reshape(nb, b)

    def body2(i, acc):
        contrib, t_end = acc
        tab = _table(ext, w2.gid[i])
        px, py = _unit_pixels(cfg, w2.tile[i], f)
        alpha = _alpha_block(tab, px, py)[2]
        wsum, wgt = _weights(alpha, t_in_b[i], w2.kmax[i])
        rgbd = jnp.einsum("kbp,ckb->bcp", wgt, tab[6:10])
        te = t_in_b[i] - wsum  # Σ α_i T_i telescopes to T_in − T_end
        # Results go straight to their units (in-place row scatters of this batch).
        contrib = contrib.at[perm2[i]].set(rgbd, unique_indices=True)
        t_end = t_end.at[perm2[i]].set(te, unique_indices=True)
        return contrib, t_end

    contrib, t_end = _batched(
        cfg, w2.n, body2, (jnp.zeros((u, 4, npx), f), jnp.ones((u, npx), f))
    )
    tile_rgbd = jnp.zeros((nt, 4, npx), f).at[binning.unit_tile].add(contrib, mode="drop")
    t_fin_u = jnp.where(t_in > T_MIN, t_end, 1.0)
    tile_t = jnp.ones((nt, npx), f).at[binning.unit_tile].min(t_fin_u, mode="drop")
    return tile_rgbd, tile_t, (t_in, contrib, active)


def _tiles_to_image(cfg: RasterConfig, x: Array) -> Array:
    """``[V·T, ..., ts·ts]`` → ``[V, H, W, ...]``."""
    ts, tx, ty, v = cfg.tile, cfg.tiles_x, cfg.tiles_y, cfg.num_views
    extra = x.shape[1:-1]
    nd = len(extra)
    x = x.reshape((v, ty, tx) + extra + (ts, ts))
    perm = (0, 1, nd + 3, 2, nd + 4) + tuple(range(3, 3 + nd))
    x = x.transpose(perm).reshape((v, ty * ts, tx * ts) + extra)
    return x[:, : cfg.height, : cfg.width]


def _image_to_tiles(cfg: RasterConfig, x: Array) -> Array:
    """``[V, H, W, ...]`` → ``[V·T, ..., ts·ts]`` (zero padded); inverse of `_tiles_to_image`."""
    ts, tx, ty, v = cfg.tile, cfg.tiles_x, cfg.tiles_y, cfg.num_views
    extra = x.shape[3:]
    nd = len(extra)
    pad = [(0, 0), (0, ty * ts - cfg.height), (0, tx * ts - cfg.width)] + [(0, 0)] * nd
    x = jnp.pad(x, pad).reshape((v, ty, ts, tx, ts) + extra)
    perm = (0, 1, 3) + tuple(range(5, 5 + nd)) + (2, 4)
    return x.transpose(perm).reshape((v * ty * tx,) + extra + (ts * ts,))


def _views_shape(cfg: RasterConfig, params: Array) -> tuple[int, ...]:
    lead = params.shape[:-2]
    if int(np.prod(lead)) != cfg.num_views:
        raise ValueError(f"composite: params {params.shape} for {cfg.num_views} views")
    return lead


def _outputs(cfg: RasterConfig, params: Array, tile_rgbd: Array, tile_t: Array):
    lead = _views_shape(cfg, params)
    hw = (cfg.height, cfg.width)
    rgbd = _tiles_to_image(cfg, tile_rgbd).reshape(lead + hw + (4,))
    return rgbd, _tiles_to_image(cfg, tile_t).reshape(lead + hw)


def use_native(cfg: RasterConfig, dtype=jnp.float32) -> bool:
    """Whether `bin_gaussians` and `composite` run the CPU kernels for ``cfg`` (see
    `RasterConfig.native`)."""
    if cfg.native is False:
        return False
    from jaxrig import native

    fits = jax.default_backend() == "cpu" and jnp.dtype(dtype) == jnp.float32 and cfg.tile <= 32
    if cfg.native is None:
        return fits and native.available()
    if not fits:
        raise ValueError("RasterConfig(native=True) needs the CPU backend, float32 and tiles "
                         "of at most 32 px")
    if not native.available():
        raise RuntimeError(f"the native kernels are unavailable: {native.unavailable_reason()}")
    return True


def _native_attrs(cfg: RasterConfig) -> dict:
    return dict(tile=np.int64(cfg.tile), tiles_x=np.int64(cfg.tiles_x),
                tiles_view=np.int64(cfg.num_tiles),
                num_tiles=np.int64(cfg.num_views * cfg.num_tiles), chunk=np.int64(cfg.chunk))


def _native_forward(cfg: RasterConfig, binning: Binning, params: Array):
    """`_forward`'s ``(tile_rgbd [V·T, 4, P], tile_t [V·T, P])`` by the CPU kernel."""
    from jaxrig import native

    nt, npx = cfg.num_views * cfg.num_tiles, cfg.tile * cfg.tile
    out = (jax.ShapeDtypeStruct((nt, 4, npx), jnp.float32),
           jax.ShapeDtypeStruct((nt, npx), jnp.float32))
    return jax.ffi.ffi_call(native.FORWARD, out, vmap_method="sequential")(
        binning.unit_tile, binning.unit_count, binning.unit_gid,
        params.reshape(-1, NUM_PARAMS), **_native_attrs(cfg))


def _native_backward(cfg, binning, params, tile_rgbd, tile_t, g_rgbd, g_t):
    """``d params`` (shape of ``params``) by the CPU kernel; cotangents in tile layout."""
    from jaxrig import native

    flat = params.reshape(-1, NUM_PARAMS)
    d = jax.ffi.ffi_call(native.BACKWARD, jax.ShapeDtypeStruct(flat.shape, jnp.float32),
                         vmap_method="sequential")(
        binning.unit_tile, binning.unit_count, binning.unit_gid, flat, g_rgbd, g_t,
        tile_rgbd, tile_t, **_native_attrs(cfg))
    return d.reshape(params.shape)


@functools.partial(jax.custom_vjp, nondiff_argnums=(0,))
def composite(cfg: RasterConfig, binning: Binning, params: Array) -> tuple[Array, Array]:
    """Exact front-to-back compositing of binned 2D Gaussians.

    Args:
      cfg: static sizes (``cfg.native`` picks the CPU kernel or the pure-JAX loops).
      binning: from `bin_gaussians` (one view) or `pool_views` (``cfg.num_views``
        views); not differentiated.
      params: ``[N, 10]`` packed per-Gaussian parameters (see the module docstring),
        or ``[V, N, 10]`` for a pool of ``V = cfg.num_views`` views.

    Returns:
      ``(rgbd [..., H, W, 4], transmittance [..., H, W])`` with the leading dims of
      ``params``: ``Σ w_i (r, g, b, z)_i`` with ``w_i = α_i T_i`` and the final
      transmittance (``alpha = 1 − T``).
    """
    return _composite_fwd(cfg, binning, params)[0]


def _composite_fwd(cfg, binning, params):
    if use_native(cfg, params.dtype):
        tile_rgbd, tile_t = _native_forward(cfg, binning, params)
        out = _outputs(cfg, params, tile_rgbd, tile_t)
        return out, (binning, params, tile_rgbd, tile_t)
    tile_rgbd, tile_t, (t_in, contrib, active) = _forward(cfg, binning, params)
    out = _outputs(cfg, params, tile_rgbd, tile_t)
    return out, (binning, params, t_in, contrib, active, tile_t)


def _composite_bwd(cfg, res, cts):
    params = res[1]
    f = params.dtype
    hw = (cfg.height, cfg.width)
    g_rgbd = _image_to_tiles(cfg, cts[0].astype(f).reshape((cfg.num_views,) + hw + (4,)))
    g_t = _image_to_tiles(cfg, cts[1].astype(f).reshape((cfg.num_views,) + hw))
    if use_native(cfg, f):  # the same choice as `_composite_fwd`: its residuals
        binning, _, tile_rgbd, tile_t = res
        return None, _native_backward(cfg, binning, params, tile_rgbd, tile_t, g_rgbd, g_t)
    binning, _, t_in, contrib, active, tile_t = res
    ts, b = cfg.tile, cfg.batch
    u = binning.unit_tile.shape[0]
    npx = ts * ts
    nb = u // b
    nt = cfg.num_views * cfg.num_tiles
    ut = jnp.minimum(binning.unit_tile, nt - 1)
    g_u = g_rgbd[ut]  # [U, 4, P]
    q = jnp.sum(g_u * contrib, axis=1)  # [U, P]
    # A at the start of every unit: everything it and the units behind it add, plus T_final.
    a_start = _segmented_scan(jnp.add, q, binning.unit_last, reverse=True) + (g_t * tile_t)[ut]

    ext = _extended(params)
    wk = _work(cfg, binning, active)
    t_in_b = t_in[wk.perm].reshape(nb, b, npx)
    a_b = a_start[wk.perm].reshape(nb, b, npx)

    # Pixel-centre moments (1, x, y, x², xy, y²) in tile-local coordinates: the
    # per-slot sums Σ_p dσ·(dx, dy, dx², dx dy, dy²) with dx = m_x − p_x are
    # polynomials in the local mean of six matmul moments Σ_p dσ·p^k.
    lx = jnp.tile(jnp.arange(ts, dtype=f), ts) + 0.5
    ly = jnp.repeat(jnp.arange(ts, dtype=f), ts) + 0.5
    moments = jnp.stack([jnp.ones_like(lx), lx, ly, lx * lx, lx * ly, ly * ly], axis=1)  # [P, 6]

    def body(i, d_params):
        gid = wk.gid[i]
        tab = _table(ext, gid)
        ut_i = jnp.minimum(wk.tile[i], nt - 1)
        pxi, pyi = _unit_pixels(cfg, wk.tile[i], f)
        _, g, alpha = _alpha_block(tab, pxi, pyi)
        gi = g_rgbd[ut_i]  # [B, 4, P]
        gdot = sum(gi[None, :, k, :] * tab[6 + k][..., None] for k in range(4))
        wgt, d_alpha = _backward_slots(alpha, gdot, t_in_b[i], a_b[i], wk.kmax[i])
        d_g = jnp.where(g < ALPHA_MAX, d_alpha, 0.0)
        d_sigma = -d_g * g
        cb_ = d_sigma.shape[:2]
        s = jnp.dot(d_sigma.reshape(-1, npx), moments).reshape(cb_ + (6,))
        s = jnp.moveaxis(s, -1, 0)  # [6, C, B]
        mx = tab[0] - (pxi[:, 0] - 0.5)[None, :]  # local mean [C, B]
        my = tab[1] - (pyi[:, 0] - 0.5)[None, :]
        sdx = mx * s[0] - s[1]
        sdy = my * s[0] - s[2]
        sdxx = mx * mx * s[0] - 2.0 * mx * s[1] + s[3]
        sdxy = mx * my * s[0] - mx * s[2] - my * s[1] + s[4]
        sdyy = my * my * s[0] - 2.0 * my * s[2] + s[5]
        ca, cb, cc = tab[2], tab[3], tab[4]
        geo = jnp.stack(
            [
                ca * sdx + cb * sdy,
                cc * sdy + cb * sdx,
                0.5 * sdxx,
                sdxy,
                0.5 * sdyy,
                # Σ_p dα/do: dσ-weighted sum / (−o) (d_g·e = −dσ/o; empty slots have o = 0)
                -s[0] / jnp.where(tab[5] > 0, tab[5], 1.0),
            ],
            axis=-1,
        )  # [C, B, 6]
        d_col = jnp.einsum("kbp,bcp->kbc", wgt, gi)  # [C, B, 4]
        out = jnp.concatenate([geo, d_col], axis=-1)  # [C, B, 10]
        return d_params.at[gid.reshape(-1)].add(out.reshape(-1, NUM_PARAMS))

    d_ext = _batched(cfg, wk.n, body, jnp.zeros_like(ext))
    return None, d_ext[:-1].reshape(params.shape)


composite.defvjp(_composite_fwd, _composite_bwd)
