"""Redundancy-free Gaussian insertion: LoG sampling against the render, inter-camera merging.

Section 3.2 of the paper, Eq. 4–8, for one rig timestep:

* **Eq. 5** ``P(I) = min(‖∇²G_σ * I‖, 1)``: the Laplacian of a Gaussian (standard deviation
  ``sigma`` pixels) applied to each RGB channel of an image in [0, 1], the norm taken
  over the three channels (``norm="l1"`` by default, as the peer implementation does;
  ``"l2"`` optional), clamped at 1. The kernel is the separable sampled second
  derivative of a normalised sampled Gaussian truncated at 4σ, with symmetric
  (edge-repeating) borders — the same operator as ``scipy.ndimage.gaussian_laplace``.
* **Eq. 4** ``P_a = max(P(I) − P(Ĩ), 0)`` against the render ``Ĩ`` of the current model;
  a pixel is a candidate where ``P_a > τ_a`` (``tau_a = 0.2``), or, with
  ``stochastic=True`` (the peer's variant), where ``U < min(g P_a, 1)`` for ``U ~ U(0, 1)``
  (``gain`` g: the peer's 2).
* **Eq. 6** scale ``S = d / (2 √P(I) f)`` with ``d`` the distance from the camera centre
  to the new mean (not z-depth) and ``f = (fx + fy) / 2``: an isotropic Gaussian whose
  image-space standard deviation is ``1 / (2 √P)`` pixels.
* Opacity from the depth confidence ``c`` in [0, 1]:
  ``o = min_opacity + (max_opacity − min_opacity) c``; the DC colour is the image blurred
  by ``G_σ`` at the pixel (``sh_dc = (rgb − 0.5) / C0``, the inverse of ``eval_sh + 0.5``).
* **Eq. 7–8 merging.** Cameras are inserted in order. Before camera ``i`` inserts, the
  Gaussians placed in this call by cameras ``0..i−1`` are projected into camera ``i``
  (``x'``, distance ``d'``). A projected Gaussian is paired with a sample of camera ``i``
  at one of the four pixels that bilinear interpolation at ``x'`` touches (the largest
  bilinear weight among depth-consistent samples); at most one existing Gaussian per
  sample (the lowest slot). A pair with ``|d' − d_i| > τ_d d_i`` is never merged
  (different surfaces, occlusion kept); ``tau_d`` is *relative* here because street
  depths span two orders of magnitude. For a pair the image-space scales
  ``s' = S' f_i / d'`` and ``s_i = 1 / (2 √P_i)`` are compared (the paper writes
  ``s' = 2 S f / d'``; we drop its factor 2 so that a Gaussian compared with the sample it
  came from gives ``s' = s_i``). The smaller survives with all its attributes except the
  DC colour, which becomes the mean of the two, and its mean is moved along its ray
  from camera ``i`` to the mean distance ``(d' + d_i) / 2`` (depth re-alignment). Unpaired
  existing Gaussians stay; merged samples are not inserted again. ``merge=False``
  disables all of it (the ablation).
* New Gaussians go to the first dead slots of the capacity-padded `Gaussians`; samples
  that find no free slot are counted in ``dropped_capacity``. `insert_with_growth` (host)
  grows the buffer to the next power of two beforehand, up to a maximum.

Static shapes: each camera contributes at most ``max_samples`` candidates (the top by
``P_a``, with a mask), so `insert_timestep` compiles once per (image size, K, capacity).
Pure functions; nothing jitted here.
"""

from __future__ import annotations

import dataclasses
import functools
import math
import warnings

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jax import Array

from jaxrig.gaussians import Gaussians

__all__ = [
    "InsertConfig",
    "InsertCounters",
    "blur",
    "grow",
    "insert_timestep",
    "insert_with_growth",
    "insertion_probability",
    "log_probability",
    "next_capacity",
]

_C0 = 0.28209479177387814


@dataclasses.dataclass(frozen=True)
class InsertConfig:
    """Static configuration of `insert_timestep` (hashable: pass it as a static argument)."""

    tau_a: float = 0.2
    """Insertion threshold on ``P_a`` (Eq. 4); the paper's value. With this module's
    ``P`` (Eq. 5 as above) it passes only strong edges: a view that sees close up what
    earlier keyframes saw from afar (a rig driving forward) is covered by their larger
    Gaussians, renders blurred, and still has few candidates (0.7 % of the pixels of a
    blurred held-out view of the default scene at ``P_a > 0.2``, 7 % at 0.1). The
    product's configs use ``stochastic`` instead; ``configs/default_threshold.py`` is this
    rule and gives the figures of both."""
    sigma: float = 1.0
    """Standard deviation of the LoG / blur Gaussian, pixels."""
    norm: str = "l1"
    """Norm over RGB in Eq. 5: ``"l1"`` or ``"l2"``."""
    stochastic: bool = False
    """Peer's variant: candidate where ``U < min(gain P_a, 1)`` (``gain``: the peer's 2)
    instead of ``P_a > tau_a``."""
    gain: float = 2.0
    """Density of the stochastic draw (candidates per pixel ``min(gain P_a, 1)``)."""
    max_samples: int = 4096
    """Static per-camera candidate buffer (top ``P_a``); the rest are counted as capped."""
    merge: bool = True
    """Inter-camera merging (Eq. 7–8); False for the ablation."""
    tau_d: float = 0.1
    """Relative depth gate of merging: pairs with ``|d' − d| > tau_d d`` are kept apart."""
    min_confidence: float = 0.0
    """Samples need depth confidence ``> min_confidence`` (and a valid depth)."""
    min_opacity: float = 0.05
    max_opacity: float = 0.5
    """Opacity ``min + (max − min) * confidence``."""


class InsertCounters(eqx.Module):
    """What `insert_timestep` did, per camera ``[K]`` int32 unless stated."""

    candidates: Array
    """Pixels passing the LoG test (``P_a > tau_a`` or the stochastic draw)."""
    no_depth: Array
    """Candidates without a confident, finite, positive depth (not inserted)."""
    capped: Array
    """Candidates with depth beyond the ``max_samples`` buffer (not inserted)."""
    sampled: Array
    """Samples in the buffer (candidates with depth, at most ``max_samples``)."""
    merged: Array
    """Samples merged with an existing Gaussian of cameras ``0..i-1``."""
    replaced: Array
    """Of the merged: the sample survived (smaller image-space scale) and overwrote it."""
    rejected_tau_d: Array
    """Existing Gaussians that met a sample pixel but differed in depth by more than τ_d."""
    inserted: Array
    """New slots written."""
    dropped_capacity: Array
    """Samples that found no free slot."""
    no_confident_depth: Array
    """``[K]`` bool: the camera had no confident depth pixel at all (inserted nothing)."""
    grows: Array
    """``[]`` int32 buffer growths before this call (set by `insert_with_growth`)."""


# --------------------------------------------------------------------------- filters


def _gauss_kernels(sigma: float) -> tuple[np.ndarray, np.ndarray]:
    """Sampled normalised Gaussian and its second derivative, radius ``int(4σ + 0.5)``."""
    r = int(4.0 * sigma + 0.5)
    x = np.arange(-r, r + 1, dtype=np.float64)
    g = np.exp(-0.5 * x * x / sigma**2)
    g /= g.sum()
    # d²/dx² of exp(-x²/2σ²) is (x²/σ⁴ − 1/σ²) exp(-x²/2σ²); applied to the normalised taps
    g2 = (x * x / sigma**4 - 1.0 / sigma**2) * g
    return g.astype(np.float32), g2.astype(np.float32)


def _conv1d(x: Array, k: np.ndarray, axis: int) -> Array:
    """Correlate ``x`` with the symmetric kernel ``k`` along ``axis``.

    Borders repeat the edge sample (``np.pad(mode="symmetric")``, scipy's ``reflect``).
    Pairs of taps share a weight (``k[i] = k[-1-i]``): half the multiplies.
    """
    r = (len(k) - 1) // 2
    pad = [(0, 0)] * x.ndim
    pad[axis] = (r, r)
    # a barrier: fused into its consumer, a producer pass would be recomputed per tap
    xp = jnp.pad(jax.lax.optimization_barrier(x), pad, mode="symmetric")
    n = x.shape[axis]

    def tap(i):
        return jax.lax.slice_in_dim(xp, i, i + n, axis=axis)

    out = float(k[r]) * tap(r)
    for i in range(r):
        out = out + float(k[i]) * (tap(i) + tap(2 * r - i))
    return out


def _log_blur(images: Array, sigma: float, norm: str, with_blur: bool):
    """``(P [..., H, W], blur [..., H, W, C] or None)`` of ``images [..., H, W, C]``.

    Channels are moved first so every 1-D pass runs along contiguous rows (the
    ``[H, W, 3]`` layout was ~5x slower on XLA CPU); the horizontal Gaussian pass is
    shared by the Laplacian and the blur.
    """
    if norm not in ("l1", "l2"):
        raise ValueError(f"log_probability: norm must be 'l1' or 'l2', got {norm!r}")
    img = jnp.where(jnp.isfinite(images), images, 0.0).astype(jnp.float32)
    x = jnp.moveaxis(img, -1, -3)  # [..., C, H, W]
    g, g2 = _gauss_kernels(sigma)
    gx = _conv1d(x, g, x.ndim - 1)
    lap = _conv1d(gx, g2, x.ndim - 2) + _conv1d(_conv1d(x, g2, x.ndim - 1), g, x.ndim - 2)
    chans = [jax.lax.index_in_dim(lap, c, axis=-3, keepdims=False) for c in range(x.shape[-3])]
    if norm == "l1":
        mag = functools.reduce(jnp.add, [jnp.abs(c) for c in chans])
    else:
        mag = jnp.sqrt(functools.reduce(jnp.add, [c * c for c in chans]))
    # the colour blur of the first image only (the render's is never used)
    blurred = None
    if with_blur:
        g0 = jax.lax.index_in_dim(gx, 0, axis=0, keepdims=False)
        blurred = jnp.moveaxis(_conv1d(g0, g, g0.ndim - 2), -3, -1)
    # materialised once: several consumers (candidates, counts, top-k) would each
    # recompute the fused last filter pass (XLA CPU removes the barrier before fusion:
    # `_filtered` materialises through a lax.map instead)
    return jax.lax.optimization_barrier((jnp.minimum(mag, 1.0), blurred))


def blur(image: Array, sigma: float = 1.0) -> Array:
    """Gaussian blur of ``image [H, W, C]`` (separable, truncated at 4σ, symmetric borders)."""
    g, _ = _gauss_kernels(sigma)
    x = jnp.moveaxis(image.astype(jnp.float32), -1, 0)
    return jnp.moveaxis(_conv1d(_conv1d(x, g, 2), g, 1), 0, -1)


def log_probability(image: Array, sigma: float = 1.0, norm: str = "l1") -> Array:
    """Eq. 5: ``P(I) = min(‖∇²G_σ * I‖, 1)`` ``[H, W]`` for ``image [H, W, 3]`` in [0, 1].

    Non-finite pixels are treated as 0 (so they never create candidates by themselves).
    """
    return _log_blur(image, sigma, norm, False)[0]


def insertion_probability(
    image: Array, render: Array, sigma: float = 1.0, norm: str = "l1"
) -> tuple[Array, Array]:
    """Eq. 4: ``(P_a [H, W], P(I) [H, W])`` for an image and the render of the model."""
    p = _log_blur(jnp.stack([image, render]), sigma, norm, False)[0]
    return jnp.maximum(p[0] - p[1], 0.0), p[0]


# --------------------------------------------------------------------------- buffer


def next_capacity(needed: int, minimum: int = 1024) -> int:
    """Smallest power of two ``>= max(needed, minimum)``."""
    return 1 << max(int(math.ceil(math.log2(max(needed, minimum, 1)))), 0)


def grow(gaussians: Gaussians, capacity: int) -> Gaussians:
    """Copy into a buffer of ``capacity >= gaussians.capacity`` slots (new slots dead)."""
    n = gaussians.capacity
    if capacity < n:
        raise ValueError(f"grow: capacity {capacity} < current {n}")
    extra = Gaussians.empty(capacity - n, gaussians.sh_degree, gaussians.means.dtype)
    return jax.tree.map(lambda a, b: jnp.concatenate([a, b], axis=0), gaussians, extra)


# --------------------------------------------------------------------------- insertion


def _filtered(images, renders, cfg):
    """``(P(I) [K, H, W], P_a [K, H, W], blur(I) [K, H, W, 3])`` of all K cameras.

    One `jax.lax.map` step per camera (both LoGs and the colour blur in one pass over
    ``[2, 3, H, W]``): the loop's outputs are materialised buffers, so the several
    consumers of ``P`` read it instead of each recomputing the last filter pass
    (XLA CPU drops ``optimization_barrier`` before fusion; measured ~2x on the filters).
    """
    def one(x):
        p, blurred = _log_blur(jnp.stack(x), cfg.sigma, cfg.norm, True)
        return p[0], jnp.maximum(p[0] - p[1], 0.0), blurred

    return jax.lax.map(one, (images, renders))


def _camera_samples(filtered, depth, conf, valid, intr, world_from_cam, cfg, key):
    """Top-``max_samples`` samples of one camera (all arrays ``[M, ...]``) and counts.

    ``filtered``: this camera's ``(P(I), P_a, blur(I))`` from `_filtered`.
    """
    p_img, p_a, blurred = filtered
    h, w = p_img.shape
    if cfg.stochastic:
        u = jax.random.uniform(key, (h, w))
        cand = u < jnp.minimum(cfg.gain * p_a, 1.0)
    else:
        cand = p_a > cfg.tau_a
    cand = cand & (p_img > 0)
    has_depth = valid & jnp.isfinite(depth) & (depth > 0) & jnp.isfinite(conf)
    has_depth = has_depth & (conf > cfg.min_confidence)
    ok = cand & has_depth
    m = min(cfg.max_samples, h * w)
    score = jnp.where(ok, p_a + 1.0, 0.0).ravel()
    top, idx = jax.lax.top_k(score, m)
    sel = top > 0.0
    n_ok = jnp.sum(ok)
    yy = (idx // w).astype(jnp.float32)
    xx = (idx % w).astype(jnp.float32)
    uv = jnp.stack([xx + 0.5, yy + 0.5], -1)
    z = jnp.where(sel, depth.ravel()[idx], 1.0)
    p = jnp.where(sel, p_img.ravel()[idx], 1.0)
    c = jnp.where(sel, conf.ravel()[idx], 0.0)
    fx, fy, cx, cy = intr[0], intr[1], intr[2], intr[3]
    p_cam = jnp.stack([(uv[:, 0] - cx) / fx * z, (uv[:, 1] - cy) / fy * z, z], -1)
    dist = jnp.linalg.norm(p_cam, axis=-1)
    f = 0.5 * (fx + fy)
    scale = dist / (2.0 * jnp.sqrt(p) * f)
    p_world = jnp.einsum("ij,mj->mi", world_from_cam[:3, :3], p_cam) + world_from_cam[None, :3, 3]
    rgb = jnp.clip(blurred.reshape(h * w, 3)[idx], 0.0, 1.0)
    opac = cfg.min_opacity + (cfg.max_opacity - cfg.min_opacity) * jnp.clip(c, 0.0, 1.0)
    sel = sel & jnp.all(jnp.isfinite(p_world), -1) & jnp.isfinite(scale) & (scale > 0)
    counts = dict(
        candidates=jnp.sum(cand),
        no_depth=jnp.sum(cand & ~has_depth),
        capped=jnp.maximum(n_ok - m, 0),
        sampled=jnp.sum(sel),
        no_confident_depth=~jnp.any(has_depth),
    )
    return dict(
        pix=idx, sel=sel, dist=dist, means=p_world, scale=scale, rgb=rgb, opacity=opac
    ), counts


def _merge(g: Gaussians, born: Array, smp: dict, cam_from_world: Array, intr: Array, h, w, cfg):
    """Merge camera-i samples with the Gaussians born in this call (Eq. 7–8).

    ``born [B]`` int32 holds their slots (``capacity`` for padding): only those ``B``
    Gaussians are projected, compared and rewritten (a handful of rows scattered back),
    so the cost does not grow with the capacity.

    Returns ``(gaussians, keep_sample [M], counts)``.
    """
    n = g.capacity
    m = smp["sel"].shape[0]
    nb = born.shape[0]
    is_b = born < n
    slot = jnp.where(is_b, born, n)
    bi = jnp.minimum(born, n - 1)
    b_means = g.means[bi]
    b_logs = g.log_scales[bi]
    b_sh = g.sh[bi]
    b_quats = g.quats[bi]
    b_op = g.opacity_logits[bi]
    rot = cam_from_world[:3, :3]
    t = cam_from_world[:3, 3]
    means = jnp.where(is_b[:, None], b_means, 0.0)
    pc = jnp.einsum("ij,nj->ni", rot, means) + t[None]
    x, y, z = pc[:, 0], pc[:, 1], pc[:, 2]
    zs = jnp.where(z > 1e-6, z, 1.0)
    u = intr[0] * x / zs + intr[2] - 0.5
    v = intr[1] * y / zs + intr[3] - 0.5
    dist_e = jnp.sqrt(x * x + y * y + z * z)
    cand = is_b & (z > 1e-6) & (u > -1) & (v > -1) & (u < w) & (v < h)
    # per-pixel map of sample ids
    pixmap = jnp.full((h * w,), -1, jnp.int32)
    pixmap = pixmap.at[jnp.where(smp["sel"], smp["pix"], h * w)].set(
        jnp.arange(m, dtype=jnp.int32), mode="drop"
    )
    u0 = jnp.floor(u)
    v0 = jnp.floor(v)
    fu = u - u0
    fv = v - v0
    best_w = jnp.full((nb,), -1.0)
    best_j = jnp.full((nb,), -1, jnp.int32)
    met = jnp.zeros((nb,), bool)
    for du, dv in ((0, 0), (1, 0), (0, 1), (1, 1)):
        px = u0 + du
        py = v0 + dv
        inside = cand & (px >= 0) & (py >= 0) & (px < w) & (py < h)
        lin = jnp.where(inside, py * w + px, 0).astype(jnp.int32)
        j = jnp.where(inside, pixmap[lin], -1)
        wgt = (fu if du else 1.0 - fu) * (fv if dv else 1.0 - fv)
        has = j >= 0
        d_s = smp["dist"][jnp.maximum(j, 0)]
        consistent = has & (jnp.abs(dist_e - d_s) <= cfg.tau_d * d_s)
        met = met | has
        better = consistent & (wgt > best_w)
        best_w = jnp.where(better, wgt, best_w)
        best_j = jnp.where(better, j, best_j)
    paired = best_j >= 0
    rejected = jnp.sum(met & ~paired)
    # one existing Gaussian per sample: the lowest slot index wins
    winner = jnp.full((m,), n, jnp.int32).at[jnp.where(paired, best_j, m)].min(slot, mode="drop")
    won = paired & (winner[jnp.maximum(best_j, 0)] == slot)
    jj = jnp.maximum(best_j, 0)
    # image-space scales in camera i (pixels)
    f = 0.5 * (intr[0] + intr[1])
    b_max_log = jnp.maximum(jnp.maximum(b_logs[:, 0], b_logs[:, 1]), b_logs[:, 2])
    s_exist = jnp.exp(b_max_log) * f / jnp.maximum(dist_e, 1e-6)
    s_new = smp["scale"][jj] * f / smp["dist"][jj]
    take_new = won & (s_new < s_exist * (1.0 - 1e-3))  # ties keep the existing one
    # depth re-alignment: survivor's mean to the mean distance along its ray from camera i
    centre = -jnp.einsum("ji,j->i", rot, t)  # camera i centre, world frame
    d_mid = 0.5 * (dist_e + smp["dist"][jj])
    surv_mean = jnp.where(take_new[:, None], smp["means"][jj], b_means)
    surv_dist = jnp.where(take_new, smp["dist"][jj], dist_e)
    ray = surv_mean - centre[None]
    new_mean = centre[None] + ray * (d_mid / jnp.maximum(surv_dist, 1e-6))[:, None]
    dc_new = (smp["rgb"][jj] - 0.5) / _C0
    dc = 0.5 * (b_sh[:, 0, :] + dc_new)
    op_new = jnp.log(smp["opacity"][jj]) - jnp.log1p(-smp["opacity"][jj])
    logs_new = jnp.broadcast_to(jnp.log(smp["scale"][jj])[:, None], (nb, 3))
    quat_id = jnp.broadcast_to(jnp.asarray([1.0, 0.0, 0.0, 0.0], g.quats.dtype), (nb, 4))
    tn = take_new[:, None]
    sh = b_sh.at[:, 0, :].set(dc)
    sh = jnp.where(take_new[:, None, None] & (jnp.arange(sh.shape[1]) > 0)[None, :, None],
                   0.0, sh)
    # only the merged rows go back
    dst = jnp.where(won, slot, n)

    def put(a, rows):
        return a.at[dst].set(rows.astype(a.dtype), mode="drop")

    g = Gaussians(
        means=put(g.means, new_mean),
        log_scales=put(g.log_scales, jnp.where(tn, logs_new, b_logs)),
        quats=put(g.quats, jnp.where(tn, quat_id, b_quats)),
        opacity_logits=put(g.opacity_logits, jnp.where(take_new, op_new, b_op)),
        sh=put(g.sh, sh),
        alive=g.alive,
    )
    merged_sample = jnp.zeros((m,), bool).at[jnp.where(won, best_j, m)].set(True, mode="drop")
    keep = smp["sel"] & ~merged_sample
    counts = dict(
        merged=jnp.sum(won), replaced=jnp.sum(take_new), rejected_tau_d=rejected
    )
    return g, keep, counts


def _write(g: Gaussians, smp: dict, keep: Array):
    """Write the kept samples into the first dead slots.

    Returns ``(g, slots [M] int32 (capacity where nothing was written), inserted, dropped)``.
    """
    n = g.capacity
    m = keep.shape[0]
    free = jnp.nonzero(~g.alive, size=m, fill_value=n)[0]
    rank = jnp.cumsum(keep) - 1
    dst = jnp.where(keep, free[jnp.clip(rank, 0, m - 1)], n)
    fits = keep & (dst < n)
    dst = jnp.where(fits, dst, n)
    k = g.sh.shape[1]
    sh = jnp.zeros((m, k, 3), g.sh.dtype).at[:, 0, :].set((smp["rgb"] - 0.5) / _C0)
    op = jnp.clip(smp["opacity"], 1e-4, 1 - 1e-4)
    new = Gaussians(
        means=smp["means"].astype(g.means.dtype),
        log_scales=jnp.broadcast_to(jnp.log(smp["scale"])[:, None], (m, 3)).astype(
            g.log_scales.dtype
        ),
        quats=jnp.broadcast_to(jnp.asarray([1.0, 0.0, 0.0, 0.0], g.quats.dtype), (m, 4)),
        opacity_logits=(jnp.log(op) - jnp.log1p(-op)).astype(g.opacity_logits.dtype),
        sh=sh,
        alive=jnp.ones((m,), bool),
    )
    g = jax.tree.map(lambda a, b: a.at[dst].set(b, mode="drop"), g, new)
    return g, dst.astype(jnp.int32), jnp.sum(fits), jnp.sum(keep & ~fits)


def insert_timestep(
    gaussians: Gaussians,
    images: Array,
    cam_from_world: Array,
    intrinsics: Array,
    renders: Array,
    depths: Array,
    confidences: Array,
    depth_valid: Array | None = None,
    *,
    config: InsertConfig = InsertConfig(),
    key: Array | None = None,
) -> tuple[Gaussians, InsertCounters]:
    """Insert the Gaussians of one rig timestep (K cameras, in order), merging across cameras.

    Args:
      gaussians: capacity-padded current model (world frame).
      images: ``[K, H, W, 3]`` float RGB in [0, 1], the keyframe images ``I``.
      cam_from_world: ``[K, 4, 4]`` float camera poses (OpenCV axes).
      intrinsics: ``[K, 4]`` ``(fx, fy, cx, cy)``.
      renders: ``[K, H, W, 3]`` renders ``Ĩ`` of the current model from the same cameras.
      depths: ``[K, H, W]`` camera z-depth for insertion (e.g. `jaxrig.depth`); any value
        where not valid (NaN/inf/≤ 0 are never used).
      confidences: ``[K, H, W]`` depth confidence in [0, 1] (sets the opacity).
      depth_valid: optional ``[K, H, W]`` bool (default: ``confidences > 0``).
      config: static `InsertConfig`.
      key: PRNG key, needed only for ``config.stochastic``.

    Returns:
      ``(gaussians, counters)``: same capacity; new Gaussians alive in former dead slots.
    """
    num_cams, h, w = images.shape[:3]
    if config.stochastic and key is None:
        raise ValueError("insert_timestep: config.stochastic needs a PRNG key")
    keys = (jax.random.split(key, num_cams) if key is not None else [None] * num_cams)
    if depth_valid is None:
        depth_valid = confidences > 0
    born = []  # slots written by the cameras before i (capacity: none)
    g = gaussians
    rows = []
    p_img, p_a, blurred = _filtered(images, renders, config)
    for i in range(num_cams):
        world_from_cam = jnp.linalg.inv(cam_from_world[i])
        smp, cnt = _camera_samples(
            (p_img[i], p_a[i], blurred[i]), depths[i], confidences[i], depth_valid[i],
            intrinsics[i], world_from_cam, config, keys[i],
        )
        zero = jnp.zeros((), jnp.int32)
        if config.merge and i > 0:
            g, keep, mc = _merge(g, jnp.concatenate(born), smp, cam_from_world[i],
                                 intrinsics[i], h, w, config)
        else:
            keep, mc = smp["sel"], dict(merged=zero, replaced=zero, rejected_tau_d=zero)
        g, slots, ins, drop = _write(g, smp, keep)
        born.append(slots)
        rows.append({**cnt, **mc, "inserted": ins, "dropped_capacity": drop})

    def col(name, dtype=jnp.int32):
        return jnp.stack([jnp.asarray(r[name]) for r in rows]).astype(dtype)

    counters = InsertCounters(
        candidates=col("candidates"),
        no_depth=col("no_depth"),
        capped=col("capped"),
        sampled=col("sampled"),
        merged=col("merged"),
        replaced=col("replaced"),
        rejected_tau_d=col("rejected_tau_d"),
        inserted=col("inserted"),
        dropped_capacity=col("dropped_capacity"),
        no_confident_depth=col("no_confident_depth", bool),
        grows=jnp.zeros((), jnp.int32),
    )
    return g, counters


def insert_with_growth(
    insert_fn,
    gaussians: Gaussians,
    *args,
    num_cameras: int,
    max_samples: int,
    max_capacity: int | None = None,
    **kwargs,
) -> tuple[Gaussians, InsertCounters]:
    """Host wrapper: grow the buffer so ``insert_fn`` cannot run out of slots, then call it.

    ``insert_fn(gaussians, *args, **kwargs)`` is `insert_timestep` (typically jitted with
    ``config`` static). Before the call, if the dead slots are fewer than the worst case
    ``num_cameras * max_samples``, the capacity grows to the next power of two that
    holds it (one recompile of a jitted ``insert_fn`` per new bucket), capped at
    ``max_capacity``. At the cap the insertion runs anyway: samples without a slot are
    counted in ``dropped_capacity`` and a ``RuntimeWarning`` is issued — never an error.
    The returned counters' ``grows`` holds the number of growths (0 or 1).
    """
    n = gaussians.capacity
    free = int(n - int(jnp.sum(gaussians.alive)))
    need = num_cameras * max_samples
    grows = 0
    if free < need:
        target = next_capacity(n - free + need, minimum=n)
        if max_capacity is not None:
            target = min(target, max(int(max_capacity), n))
        if target > n:
            gaussians = grow(gaussians, target)
            grows = 1
    out, counters = insert_fn(gaussians, *args, **kwargs)
    dropped = int(jnp.sum(counters.dropped_capacity))
    if dropped:
        warnings.warn(
            f"insert_with_growth: capacity {out.capacity} exhausted (max {max_capacity}); "
            f"{dropped} samples not inserted",
            RuntimeWarning,
            stacklevel=2,
        )
    return out, eqx.tree_at(lambda c: c.grows, counters, jnp.asarray(grows, jnp.int32))
