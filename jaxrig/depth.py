"""Depth and confidence for Gaussian insertion: a guided multi-view plane sweep in JAX.

One *reference* view (a keyframe camera) is matched against ``S`` *source* views with
known poses: the overlapping cameras of the same rig timestep and previous keyframes of
the same camera (the caller chooses; this module only needs images, intrinsics and
``src_from_ref`` transforms). The result is a z-depth map, a confidence in [0, 1] and a
validity mask; pixels whose depth is ambiguous are *flagged* (``valid = False``,
``depth = 0``), never guessed.

Algorithm (all vectorised over pixels x depth hypotheses, no Python loop over pixels):

1. **Coarse sweep** at half resolution over ``num_depths`` fronto-parallel planes spaced
   uniformly in inverse depth between ``min_depth`` and ``max_depth``.
2. **Guided sweep** at full resolution over ``num_fine`` per-pixel hypotheses spaced in
   inverse depth around a prior: the coarse winner, or a caller's prior (e.g. the
   render's depth where its alpha is high, or interpolated triangulated keypoints)
   where ``prior_valid``. Each pixel is warped at its own hypothesis, so a patch
   follows the prior surface rather than a fronto-parallel plane.
3. **Cost**: zero-mean normalised cross-correlation (ZNCC) of grey ``(2r+1)^2``
   patches (clipped by the image border, so border pixels are matched too), averaged
   over the sources in which the patch projects inside the image in front of the camera,
   each weighted by its parallax (so a tiny rig baseline cannot outvote a wide temporal
   one). Sub-hypothesis precision by a parabola through the
   best score and its two neighbours (in inverse depth).
4. **Confidence** requires all of: aggregated ZNCC >= ``min_score``; a distinct coarse
   peak (best minus the best score more than two planes away >= ``min_margin``); a
   guided peak that is interior (not at either end of the fine range); enough
   reference texture (patch std >= ``min_std``); and enough parallax: the best
   source's pixel moves by >= ``min_parallax`` pixels per unit of log depth, so
   that a fraction of a pixel of matching error is a small relative depth error.
   Pixels near the epipole of a forward-moving camera or seen only across a tiny
   rig baseline fail the last test. ``confidence`` grows with the score and the
   parallax; the caller turns it into opacity.

Frames and conventions are `jaxrig.camera`'s: OpenCV axes, pixel centres at +0.5,
intrinsics ``(fx, fy, cx, cy)``, transforms ``a_from_b`` as ``[4, 4]`` matrices here
(``p_a = a_from_b @ p_b``). Nothing is jitted inside; jit with the keyword sizes
static (``num_depths``, ``num_fine``, ``radius``, ...).
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jax import Array

__all__ = [
    "DepthResult",
    "depth_range_from_sparse",
    "plane_sweep_depth",
    "relative_poses",
    "splat_sparse_depth",
    "to_gray",
    "zncc_volume",
]


class DepthResult(eqx.Module):
    """Depth of one reference view (``H x W``); all arrays finite."""

    depth: Array
    """``[H, W]`` float32 camera-frame z-depth in metres; 0 where not ``valid``."""
    confidence: Array
    """``[H, W]`` float32 in [0, 1]; 0 where not ``valid``."""
    valid: Array
    """``[H, W]`` bool, depth passed every confidence test."""
    score: Array
    """``[H, W]`` float32 aggregated ZNCC of the chosen hypothesis (-1 where unseen)."""
    parallax: Array
    """``[H, W]`` float32 best-source pixel motion per unit log depth at the chosen depth."""
    margin: Array
    """``[H, W]`` float32 coarse peak distinctness (best minus best far score; inf at a prior)."""
    sharpness: Array
    """``[H, W]`` float32 ``-(s₋ − 2 s₀ + s₊)`` of the guided score around its peak."""
    worst_source: Array
    """``[H, W]`` float32 lowest ZNCC among sources with enough parallax (1 when none)."""


def to_gray(images: Array) -> Array:
    """``[..., H, W, 3]`` RGB in [0, 1] → ``[..., H, W]`` luma (Rec. 601 weights)."""
    w = jnp.asarray([0.299, 0.587, 0.114], images.dtype)
    return jnp.einsum("...c,c->...", images, w)


def relative_poses(ref_cam_from_world: Array, src_cam_from_world: Array) -> Array:
    """``src_from_ref [S, 4, 4]`` from ``ref_cam_from_world [4, 4]`` and sources ``[S, 4, 4]``."""
    ref_inv = jnp.linalg.inv(ref_cam_from_world)
    return jnp.einsum("sij,jk->sik", src_cam_from_world, ref_inv)


def depth_range_from_sparse(
    z: np.ndarray, lo_pct: float = 2.0, hi_pct: float = 98.0, widen: float = 1.5
) -> tuple[float, float]:
    """Host helper: a sweep range ``(min_depth, max_depth)`` from triangulated depths.

    ``z`` is a 1-D array of camera z-depths of triangulated keypoints in the reference
    view (non-finite or non-positive entries ignored). The percentiles are widened by
    ``widen`` (divide / multiply). Raises ``ValueError`` with fewer than 5 usable points.
    """
    z = np.asarray(z, np.float64).ravel()
    z = z[np.isfinite(z) & (z > 0)]
    if z.size < 5:
        raise ValueError(f"depth_range_from_sparse: need >= 5 positive depths, got {z.size}")
    lo, hi = np.percentile(z, [lo_pct, hi_pct])
    return float(lo / widen), float(hi * widen)


def splat_sparse_depth(
    uv: Array, z: Array, valid: Array, width: int, height: int, radius: int = 4
) -> tuple[Array, Array]:
    """A depth prior from sparse keypoints: ``(prior [H, W], prior_valid [H, W])``.

    Each valid keypoint (pixel coordinates ``uv [P, 2]``, centres at +0.5, camera z-depth
    ``z [P]``) is written to its pixel, keeping the nearest depth where several land,
    then spread to the ``(2 radius + 1)^2`` neighbourhood by a min filter (the nearer
    surface wins). Feed it to `plane_sweep_depth` as ``prior_depth``/``prior_valid``
    (window mode) so that triangulated points guide the sweep.
    """
    ok = valid & jnp.isfinite(z) & (z > 0) & jnp.all(jnp.isfinite(uv), axis=-1)
    x = jnp.floor(jnp.where(ok, uv[:, 0], -1.0)).astype(jnp.int32)
    y = jnp.floor(jnp.where(ok, uv[:, 1], -1.0)).astype(jnp.int32)
    ok = ok & (x >= 0) & (y >= 0) & (x < width) & (y < height)
    lin = jnp.where(ok, y * width + x, height * width)
    img = jnp.full((height * width,), jnp.inf, jnp.float32)
    img = img.at[lin].min(jnp.where(ok, z, jnp.inf).astype(jnp.float32), mode="drop")
    img = img.reshape(height, width)
    k = 2 * radius + 1
    img = jax.lax.reduce_window(img, jnp.inf, jax.lax.min, (k, k), (1, 1),
                                [(radius, radius), (radius, radius)])
    pv = jnp.isfinite(img)
    return jnp.where(pv, img, 0.0), pv


# --------------------------------------------------------------------------- helpers


def _box_sum(x: Array, r: int) -> Array:
    """Sum over ``(2r+1)^2`` windows of the last two axes (zero padding), separable.

    Two 1-D ``reduce_window`` passes; faster on CPU than a 2-D window, cumsums,
    shifted-slice sums or a convolution (measured).
    """
    k = 2 * r + 1
    lead = (1,) * (x.ndim - 2)
    nopad = [(0, 0)] * (x.ndim - 2)
    x = jax.lax.reduce_window(
        x, 0.0, jax.lax.add, lead + (1, k), lead + (1, 1), nopad + [(0, 0), (r, r)]
    )
    return jax.lax.reduce_window(
        x, 0.0, jax.lax.add, lead + (k, 1), lead + (1, 1), nopad + [(r, r), (0, 0)]
    )


def _bilinear_flat(flat, h: int, w: int, u: Array, v: Array) -> tuple[Array, Array]:
    """`_bilinear` of an ``h x w`` image (``flat``: the image raveled) at ``u, v [...]``.

    Four scalar gathers (measured faster on XLA CPU than one gather of packed 2x2 rows).
    """
    x = u - 0.5
    y = v - 0.5
    finite = jnp.isfinite(x) & jnp.isfinite(y)
    x = jnp.where(finite, x, -10.0)
    y = jnp.where(finite, y, -10.0)
    inside = finite & (x >= 0) & (y >= 0) & (x <= w - 1) & (y <= h - 1)
    x0 = jnp.clip(jnp.floor(x), 0, w - 2)
    y0 = jnp.clip(jnp.floor(y), 0, h - 2)
    fx = jnp.clip(x - x0, 0.0, 1.0)
    fy = jnp.clip(y - y0, 0.0, 1.0)
    i = y0.astype(jnp.int32) * w + x0.astype(jnp.int32)
    v00 = flat[i]
    v01 = flat[i + 1]
    v10 = flat[i + w]
    v11 = flat[i + w + 1]
    top = v00 + fx * (v01 - v00)
    bot = v10 + fx * (v11 - v10)
    val = top + fy * (bot - top)
    return jnp.where(inside, val, 0.0), inside


def _bilinear(img: Array, uv: Array) -> tuple[Array, Array]:
    """Sample ``img [H, W]`` at continuous pixel coordinates ``uv [..., 2]`` (centres +0.5).

    Returns ``(values [...], inside [...])``; ``inside`` is False (value 0) when any of the
    four taps falls outside the image or ``uv`` is not finite.
    """
    h, w = img.shape
    return _bilinear_flat(img.ravel(), h, w, uv[..., 0], uv[..., 1])


def _warp_terms(src_from_ref: Array, k_ref: Array, k_src: Array, uv: Array):
    """Per-pixel terms ``a [H, W, 3]``, ``b [3]`` with ``h(d) = d a + b`` the source homog pixel.

    For reference pixel ``uv`` at z-depth ``d`` the point is ``d K_ref^-1 [u, v, 1]``; in
    the source it projects to ``K_src (R d K_ref^-1 x + t)`` = ``d a + b``.
    """
    fx, fy, cx, cy = k_ref[0], k_ref[1], k_ref[2], k_ref[3]
    ray = jnp.stack([(uv[..., 0] - cx) / fx, (uv[..., 1] - cy) / fy, jnp.ones_like(uv[..., 0])], -1)
    ks = jnp.asarray(
        [[k_src[0], 0.0, k_src[2]], [0.0, k_src[1], k_src[3]], [0.0, 0.0, 1.0]], jnp.float32
    )
    rot = src_from_ref[:3, :3]
    t = src_from_ref[:3, 3]
    m = ks @ rot
    # elementwise (the ray's z is 1): an einsum of [H*W, 3] x [3, 3] is a slow small-K
    # matmul call on XLA CPU
    a = jnp.stack([m[i, 0] * ray[..., 0] + m[i, 1] * ray[..., 1] + m[i, 2] for i in range(3)],
                  -1)
    b = ks @ t
    return a, b


def _planes(a: Array, b: Array):
    """`_warp_terms`' ``a [H, W, 3]`` as contiguous planes ``(ax, ay, az)`` plus
    ``|a_xy b_z − b_xy a_z| [H, W]`` (the parallax numerator), computed once per level."""
    ax, ay, az = a[..., 0], a[..., 1], a[..., 2]
    cx = ax * b[2] - b[0] * az
    cy = ay * b[2] - b[1] * az
    return ax, ay, az, jnp.sqrt(cx * cx + cy * cy)


def _project_hyp(a: Array, b: Array, depth: Array) -> tuple[Array, Array]:
    """Source pixel ``uv [D, H, W, 2]`` and source z ``[D, H, W]`` for hypotheses ``depth``."""
    h = depth[..., None] * a[None] + b[None, None, None]
    z = h[..., 2]
    zs = jnp.where(z > 1e-6, z, 1e-6)
    uv = h[..., :2] / zs[..., None]
    return uv, z


def _taps(h: int, w: int, radius: int) -> np.ndarray:
    """``[H, W]`` number of taps of each ``(2r+1)^2`` patch inside the image (host constant)."""
    def one(n):
        i = np.arange(n)
        return (np.minimum(i, radius) + np.minimum(n - 1 - i, radius) + 1).astype(np.float32)
    return np.outer(one(h), one(w))


def _ref_stats(ref: Array, radius: int):
    """Box statistics of the reference, computed once per level: ``(inv_taps, mean, var,
    usable)``, each ``[H, W]``.

    A patch that the image border clips is used with the taps it has (``inv_taps`` is
    one over their number): border pixels are matched, not dropped. ``usable`` (all
    True) is kept for callers that mask more.
    """
    hh, ww = ref.shape
    inv_taps = jnp.asarray(1.0 / _taps(hh, ww, radius))
    usable = jnp.ones((hh, ww), bool)
    mr = _box_sum(ref, radius) * inv_taps
    vr = jnp.maximum(_box_sum(ref * ref, radius) * inv_taps - mr * mr, 0.0)
    return inv_taps, mr, vr, usable


def _zncc(ref: Array, stats, warped: Array, radius: int, eps: float = 1e-6):
    """ZNCC ``[D, H, W]`` of the reference patches (`_ref_stats`) against ``warped
    [D, H, W]``, and the mask ``(vw > eps) & (vr > eps) & usable``. Three separate box
    sums: stacking them into one array was measured 2x slower on XLA CPU."""
    inv_taps, mr, vr, usable = stats
    it = inv_taps[None]
    mw = _box_sum(warped, radius) * it
    vw = jnp.maximum(_box_sum(warped * warped, radius) * it - mw * mw, 0.0)
    cov = _box_sum(warped * ref[None], radius) * it - mw * mr[None]
    z = cov * jax.lax.rsqrt(jnp.maximum(vr[None] * vw, eps * eps))
    return jnp.clip(z, -1.0, 1.0), (vw > eps) & ((vr > eps) & usable)[None]


def zncc_volume(
    ref: Array, warped: Array, inside: Array, radius: int, eps: float = 1e-6,
    patch_inside: bool = False,
):
    """ZNCC of ``(2r+1)^2`` patches of ``ref [H, W]`` against each ``warped [D, H, W]``.

    Patches are clipped by the image border: a border pixel is compared over the taps
    of its patch that lie inside the image. Returns ``(zncc [D, H, W], ok [D, H, W],
    ref_std [H, W])``; ``ok`` is True where every in-image tap of the warped patch was
    ``inside`` and both patches have non-zero variance. With ``patch_inside=True`` the
    caller's ``inside`` already says that per patch (no box sum).
    """
    stats = _ref_stats(ref, radius)
    z, nonflat = _zncc(ref, stats, warped, radius, eps)
    if patch_inside:
        full = inside
    else:
        taps = jnp.asarray(_taps(*ref.shape, radius))
        full = _box_sum(inside.astype(jnp.float32), radius) > taps[None] - 0.5
    ok = full & nonflat
    return jnp.where(ok, z, -1.0), ok, jnp.sqrt(stats[2])


def _sweep(ref, stats, srcs, a_s, b_s, depth_hyp, radius, par_ref, per_source=False):
    """Parallax-weighted mean ZNCC over sources ``[D, H, W]`` and valid-source count.

    ``srcs`` are the flattened source images (``(flat, h, w)`` per source). Each
    source's weight is its pixel motion per unit log depth at the hypothesis,
    ``d |a_xy b_z − b_xy a_z| / h_z²``, divided by ``par_ref`` and clipped to [0.05, 1],
    so a tiny-baseline source cannot outvote a wide one. Sources where the patch does
    not project fully inside the image (or has no variance) are left out.
    """
    total = jnp.zeros(depth_hyp.shape, jnp.float32)
    worst = jnp.ones(depth_hyp.shape, jnp.float32)
    per_src = []
    wsum = jnp.zeros(depth_hyp.shape, jnp.float32)
    count = jnp.zeros(depth_hyp.shape, jnp.float32)
    for s, (flat, hs, ws) in enumerate(srcs):
        ax, ay, az, cn = a_s[s]
        b = b_s[s]
        hz = depth_hyp * az[None] + b[2]
        iz = 1.0 / jnp.where(hz > 1e-3, hz, 1e-3)
        u = (depth_hyp * ax[None] + b[0]) * iz
        v = (depth_hyp * ay[None] + b[1]) * iz
        val, _ = _bilinear_flat(flat, hs, ws, u, v)
        # the patch is inside when its centre is, with a margin of radius + 1 pixels
        # (neighbouring pixels land about one pixel apart): saves a box sum
        m = radius + 1.0
        inside = (hz > 1e-3) & (u >= m) & (v >= m) & (u <= ws - m) & (v <= hs - m)
        zn, nonflat = _zncc(ref, stats, val, radius)
        ok = inside & nonflat
        par = depth_hyp * cn[None] * (iz * iz)
        wgt = jnp.where(ok, jnp.clip(par / par_ref, 0.05, 1.0), 0.0)
        zn = jnp.where(ok, zn, -1.0)
        total = total + wgt * zn
        informative = ok & (par >= par_ref)
        worst = jnp.where(informative, jnp.minimum(worst, zn), worst)
        if per_source:
            per_src.append(jnp.where(informative, zn, -2.0))
        wsum = wsum + wgt
        count = count + ok.astype(jnp.float32)
    mean = jnp.where(count > 0, total / jnp.maximum(wsum, 1e-6), -1.0)
    return mean, count, jnp.sqrt(stats[2]), worst, per_src


def _downsample(x: Array, f: int) -> Array:
    """``f x f`` box downsample of the last two axes (sizes divisible by ``f``)."""
    if f == 1:
        return x
    h, w = x.shape[-2:]
    x = x.reshape(*x.shape[:-2], h // f, f, w // f, f)
    return x.mean(axis=(-3, -1))


def _pixel_grid(width: int, height: int) -> Array:
    u = jnp.arange(width, dtype=jnp.float32) + 0.5
    v = jnp.arange(height, dtype=jnp.float32) + 0.5
    uu, vv = jnp.meshgrid(u, v, indexing="xy")
    return jnp.stack([uu, vv], axis=-1)


# --------------------------------------------------------------------------- public


def plane_sweep_depth(
    ref_image: Array,
    ref_intrinsics: Array,
    src_images: Array,
    src_intrinsics: Array,
    src_from_ref: Array,
    *,
    min_depth: float | Array = 1.0,
    max_depth: float | Array = 150.0,
    prior_depth: Array | None = None,
    prior_valid: Array | None = None,
    src_valid: Array | None = None,
    num_depths: int = 48,
    num_fine: int = 12,
    radius: int = 3,
    coarse_radius: int = 3,
    coarse_factor: int = 2,
    coarse_chunk_size: int = 8,
    fine_chunk_size: int = 3,
    coarse_sources: int | None = None,
    min_sharpness: float = 0.0,
    min_source_score: float = -1.0,
    check_agreement: bool = False,
    fine_span: float = 3.0,
    refine_passes: int = 1,
    prior_mode: str = "window",
    prior_span: float = 0.25,
    min_score: float = 0.45,
    min_margin: float = 0.0,
    min_std: float = 0.01,
    min_parallax: float = 2.0,
) -> DepthResult:
    """Depth and confidence of one reference view by a guided multi-view plane sweep.

    Args:
      ref_image: ``[H, W, 3]`` float RGB in [0, 1] (H, W even), the keyframe camera.
      ref_intrinsics: ``[4]`` ``(fx, fy, cx, cy)`` of the reference camera.
      src_images: ``[S, H, W, 3]`` source views (same size), S >= 1 static.
      src_intrinsics: ``[S, 4]``.
      src_from_ref: ``[S, 4, 4]`` rigid transforms, reference camera frame → source
        camera frame (see `relative_poses`).
      min_depth, max_depth: sweep range in metres (z-depth), e.g. from
        `depth_range_from_sparse` on triangulated keypoints.
      prior_depth: optional ``[H, W]`` z-depth prior (render depth where its alpha is
        high, interpolated sparse depth), used where ``prior_valid [H, W]``. With
        ``prior_mode="window"`` (static) the coarse winner is searched only within
        ``+-prior_span`` relative depth of the prior (it picks the right one of several
        repetitive matches); with ``"centre"`` the prior replaces the coarse winner as the
        centre of a ``+-prior_span`` guided window (the prior may lie outside the range).
      src_valid: optional ``[S]`` bool; a False source is ignored (padding, so a fixed
        S compiles once).
      num_depths, num_fine: coarse planes and guided hypotheses per pixel (static). The
        cost is ~60 % the sweep over num_depths x sources at 1/4 the pixels, ~40 % the
        guided pass; 48 x 12 costs what 64 x 9 did and, with its guided window of
        +-1.5 coarse steps of 1/47 of the range, confirms more pixels (a peak at the
        window's end is rejected): street/front3 coverage 0.77 -> 0.80 (9 of 24
        frames), front3 / helmet5 seed 1 0.79 -> 0.83 / 0.67 -> 0.72 (8 of 12 frames,
        fine_span 3.08), median error +0.2 points.
      radius, coarse_radius: ZNCC patch half-sizes at full and coarse resolution.
      coarse_factor: downsampling of the coarse sweep (static, divides H and W).
      coarse_chunk_size: planes per `jax.lax.map` step of the coarse sweep (static).
      coarse_sources: use only the first this many *valid* sources (``src_valid``, order
        kept) in the coarse sweep (static; e.g. the previous keyframes, whose baselines
        are widest, and the other cameras until they exist); None: all.
      fine_span: width of the guided window around the coarse winner, in coarse planes.
      refine_passes: guided passes (static); each further pass narrows the window to
        +-1 step of the previous one.
      prior_span: half-width of the window around a prior, relative depth.
      min_score, min_margin, min_std, min_parallax: confidence tests (module doc); the
        defaults were chosen on street/front3 (frames 5, 12, 18) for coverage of textured
        pixels at a median error well under 3 %; ``min_margin = 0`` disables the
        distinctness test (0.02–0.05 halves coverage but also the share of outliers),
        ``min_parallax = 2`` admits pixels whose depth is only good to ~10 % (their
        confidence, hence opacity, is low: it scales with parallax / 16 px);
        min_sharpness (curvature of the guided score at its peak) and
        min_source_score (lowest ZNCC of any source with enough parallax) are optional
        extra tests, off by default.
      check_agreement: (off by default: on street it cuts outliers 19 -> 15 % but coverage
        80 -> 57 %) require every source with enough parallax to peak within one
        guided step of the joint peak (static; catches repetitive-texture mismatches).

    Returns:
      A `DepthResult`; never NaN/inf; ``depth = 0`` and ``confidence = 0`` where invalid.
    """
    h, w = ref_image.shape[:2]
    if h % coarse_factor or w % coarse_factor:
        raise ValueError(
            f"plane_sweep_depth: image size {w}x{h} not divisible by coarse_factor {coarse_factor}"
        )
    ref_g = to_gray(ref_image.astype(jnp.float32))
    src_g = to_gray(src_images.astype(jnp.float32))
    if src_valid is not None:
        # an ignored source becomes a flat image: zero variance, never ok
        src_g = jnp.where(src_valid[:, None, None], src_g, 0.0)
    num_src = src_g.shape[0]
    nc = num_src if coarse_sources is None else max(1, min(coarse_sources, num_src))
    min_depth = jnp.asarray(min_depth, jnp.float32)
    max_depth = jnp.asarray(max_depth, jnp.float32)

    # ---- coarse sweep at half resolution, shared planes
    cf = coarse_factor
    kc = ref_intrinsics / cf
    kcs = src_intrinsics / cf
    uv_c = _pixel_grid(w // cf, h // cf)
    if nc < num_src and src_valid is not None:
        # the coarse sweep takes the first nc *valid* sources (order kept): with the
        # previous keyframes first, the other cameras stand in until they exist
        order = jnp.argsort((~src_valid).astype(jnp.int32), stable=True)[:nc]
    else:
        order = jnp.arange(nc)
    a_c, b_c = [], []
    for s in range(nc):
        a, b = _warp_terms(src_from_ref[order[s]], kc, kcs[order[s]], uv_c)
        a_c.append(a)
        b_c.append(b)
    inv_lo, inv_hi = 1.0 / max_depth, 1.0 / min_depth
    inv_planes = inv_lo + (inv_hi - inv_lo) * jnp.linspace(0.0, 1.0, num_depths)
    inv_step = (inv_hi - inv_lo) / (num_depths - 1)
    hyp_c = jnp.broadcast_to((1.0 / inv_planes)[:, None, None], (num_depths, h // cf, w // cf))
    ref_c, src_c = _downsample(ref_g, cf), _downsample(src_g[order], cf)

    stats_c = _ref_stats(ref_c, coarse_radius)
    planes_c = [_planes(a, b) for a, b in zip(a_c, b_c, strict=True)]
    flat_c = [(src_c[s].ravel(), h // cf, w // cf) for s in range(nc)]

    def coarse_chunk(hyp):
        return _sweep(ref_c, stats_c, flat_c, planes_c, b_c, hyp, coarse_radius,
                      min_parallax / cf)[0]

    # planes in chunks (lax.map): the working set stays in cache, ~1.5x faster on CPU
    chunk = coarse_chunk_size if num_depths % coarse_chunk_size == 0 else num_depths
    score_c = jax.lax.map(
        coarse_chunk, hyp_c.reshape(num_depths // chunk, chunk, *hyp_c.shape[1:])
    ).reshape(hyp_c.shape)
    idx = jnp.arange(num_depths)[:, None, None]
    if prior_depth is not None:
        pv = jnp.ones((h, w), bool) if prior_valid is None else prior_valid
        pv = pv & jnp.isfinite(prior_depth) & (prior_depth > 0)
        inv_prior = 1.0 / jnp.where(pv, prior_depth, 1.0)
        if prior_mode == "window":
            # coarse planes restricted to +-prior_span (relative) around the prior
            # coarse pixel prior: the nearest valid prior of its cf x cf block
            blk = jnp.where(pv, inv_prior, 0.0).reshape(h // cf, cf, w // cf, cf)
            ip_c = blk.max(axis=(1, 3))
            pv_c = ip_c > 0
            ip_c = jnp.where(pv_c, ip_c, 1.0)
            near = jnp.argmin(jnp.abs(inv_planes[:, None, None] - ip_c[None]), axis=0)
            allowed = jnp.abs(inv_planes[:, None, None] - ip_c[None]) <= prior_span * ip_c[None]
            allowed = allowed | (idx == near[None]) | ~pv_c[None]
            score_c = jnp.where(allowed, score_c, -1.0)
        elif prior_mode != "centre":
            raise ValueError(f"plane_sweep_depth: prior_mode {prior_mode!r} not in window/centre")
    best_c = jnp.argmax(score_c, axis=0)
    best_score_c = jnp.max(score_c, axis=0)
    far = jnp.abs(idx - best_c[None]) > 2
    second = jnp.max(jnp.where(far, score_c, -1.0), axis=0)
    margin_c = best_score_c - second
    inv_c = inv_planes[best_c]

    def up(x):
        return jnp.repeat(jnp.repeat(x, cf, axis=0), cf, axis=1)

    inv_centre = up(inv_c)
    margin = up(margin_c)
    coarse_seen = up(best_score_c > -1.0 + 1e-6)  # some plane (in the window) was seen
    if prior_depth is not None and prior_mode == "centre":
        inv_centre = jnp.where(pv, inv_prior, inv_centre)
        margin = jnp.where(pv, jnp.inf, margin)
        coarse_seen = coarse_seen | pv

    # ---- guided sweep at full resolution, per-pixel hypotheses in inverse depth
    fine_step = jnp.broadcast_to(fine_span * inv_step / (num_fine - 1), (h, w))
    if prior_depth is not None and prior_mode == "centre":
        # around a prior the window is +-prior_span relative depth
        fine_step = jnp.where(pv, 2.0 * prior_span * inv_centre / (num_fine - 1), fine_step)
    offs = jnp.arange(num_fine, dtype=jnp.float32) - (num_fine - 1) / 2
    inv_hyp = jnp.maximum(inv_centre[None] + offs[:, None, None] * fine_step[None], 1e-4)
    uv = _pixel_grid(w, h)
    a_f, b_f = [], []
    for s in range(num_src):
        a, b = _warp_terms(src_from_ref[s], ref_intrinsics, src_intrinsics[s], uv)
        a_f.append(a)
        b_f.append(b)

    stats_f = _ref_stats(ref_g, radius)
    planes_f = [_planes(a, b) for a, b in zip(a_f, b_f, strict=True)]
    flat_f = [(src_g[s].ravel(), h, w) for s in range(num_src)]

    def refine(inv_hyp, step):
        def fine_chunk(inv):
            sc, cn, _, wo, ps = _sweep(ref_g, stats_f, flat_f, planes_f, b_f, 1.0 / inv, radius,
                                       min_parallax, per_source=check_agreement)
            # one stacked output: separate outputs were each fused with (and recomputed)
            # the aggregation over the sources
            return (jnp.stack([sc, cn, wo]),) + ((jnp.stack(ps),) if check_agreement else ())

        # hypotheses in chunks (lax.map), as the coarse planes: ~12 % less CPU
        fc = fine_chunk_size if num_fine % fine_chunk_size == 0 else num_fine
        outs = jax.lax.map(fine_chunk, inv_hyp.reshape(num_fine // fc, fc, h, w))
        score_f, count_f, worst_f = (
            x.reshape(num_fine, h, w) for x in jnp.moveaxis(outs[0], 1, 0))
        per_src = []
        if check_agreement:
            per_src = list(jnp.swapaxes(outs[1], 0, 1).reshape(num_src, num_fine, h, w))
        ref_std = jnp.sqrt(stats_f[2])
        j = jnp.argmax(score_f, axis=0)
        s0 = jnp.max(score_f, axis=0)
        sm = jnp.take_along_axis(score_f, jnp.clip(j - 1, 0, num_fine - 1)[None], axis=0)[0]
        sp = jnp.take_along_axis(score_f, jnp.clip(j + 1, 0, num_fine - 1)[None], axis=0)[0]
        inv_j = jnp.take_along_axis(inv_hyp, j[None], axis=0)[0]
        count = jnp.take_along_axis(count_f, j[None], axis=0)[0]
        worst = jnp.take_along_axis(worst_f, j[None], axis=0)[0]
        interior = (j > 0) & (j < num_fine - 1)
        denom = sm - 2.0 * s0 + sp
        delta = jnp.where(interior & (denom < -1e-6),
                          0.5 * (sm - sp) / jnp.minimum(denom, -1e-6), 0.0)
        delta = jnp.clip(delta, -0.5, 0.5)
        inv_best = inv_j + delta * step
        inv_best = jnp.maximum(inv_best, 1e-4)
        # every source with enough parallax must peak within one step of the joint peak
        agree = jnp.ones(j.shape, bool)
        for zs in per_src:
            informative = jnp.max(zs, axis=0) > -1.5
            agree = agree & ~(informative & (jnp.abs(jnp.argmax(zs, axis=0) - j) > 1))
        worst = jnp.where(agree, worst, -1.5) if check_agreement else worst
        return inv_best, s0, interior, denom, count, ref_std, worst

    inv_best, s0, interior, denom, best_count, ref_std, worst = refine(inv_hyp, fine_step)
    step = fine_step
    for _ in range(refine_passes - 1):
        # a narrower pass around the estimate: the peak of the first pass stays covered
        step = step * 2.0 / (num_fine - 1)
        inv_k = jnp.maximum(inv_best[None] + offs[:, None, None] * step[None], 1e-4)
        inv_best, s0, _, denom, best_count, ref_std, worst = refine(inv_k, step)
    depth = 1.0 / inv_best

    # ---- parallax of the best source at the chosen depth (px per unit log depth)
    par = jnp.zeros((h, w), jnp.float32)
    for s in range(num_src):
        uv0, z0 = _project_hyp(a_f[s], b_f[s], depth[None])
        uv1, z1 = _project_hyp(a_f[s], b_f[s], depth[None] * 1.01)
        u0, v0 = uv0[0, ..., 0], uv0[0, ..., 1]
        ins = (u0 >= 0.5) & (v0 >= 0.5) & (u0 <= w - 0.5) & (v0 <= h - 0.5)
        ok = ins & (z0[0] > 1e-3) & (z1[0] > 1e-3)
        if src_valid is not None:
            ok = ok & src_valid[s]
        motion = jnp.linalg.norm(uv1[0] - uv0[0], axis=-1) / jnp.log(1.01)
        par = jnp.maximum(par, jnp.where(ok, motion, 0.0))

    valid = (
        (s0 >= min_score)
        & (margin >= min_margin)
        & interior
        & (ref_std >= min_std)
        & (par >= min_parallax)
        & (-denom >= min_sharpness)
        & (worst >= min_source_score)
        & (worst > -1.5)
        & coarse_seen
        & (best_count > 0)
        & jnp.isfinite(depth)
    )
    conf = jnp.clip((s0 - min_score) / (1.0 - min_score + 1e-6), 0.0, 1.0)
    conf = conf * jnp.clip(par / 16.0, 0.0, 1.0)  # 16 px per log depth: full confidence
    conf = jnp.where(valid, jnp.maximum(conf, 1e-3), 0.0)
    return DepthResult(
        depth=jnp.where(valid, depth, 0.0).astype(jnp.float32),
        confidence=conf.astype(jnp.float32),
        valid=valid,
        score=jnp.where(jnp.isfinite(s0), s0, -1.0).astype(jnp.float32),
        parallax=par.astype(jnp.float32),
        margin=jnp.where(jnp.isfinite(margin), margin, 2.0).astype(jnp.float32),
        sharpness=(-denom).astype(jnp.float32),
        worst_source=worst.astype(jnp.float32),
    )
