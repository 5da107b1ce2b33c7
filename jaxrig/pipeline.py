"""The on-the-fly pipeline: one rig timestep at a time, bootstrap → pose → keyframe →
depth → insertion + merging → scheduled optimisation (DESIGN.md, "The stages").

Two layers:

* **Pure step functions** (jit them; all shapes static, capacities in power-of-two
  buckets): `keyframe_depth` (plane-sweep depth of the K cameras of a keyframe, vmapped),
  `fill_uncovered` (a strided fill of pixels the model leaves uncovered and the sweep
  could not measure), `render_views` (evaluation renders), and the optimisation /
  scheduler functions of `jaxrig.optimize` and `jaxrig.scheduler`. `make_steps` jits
  them once for a rig size; `Steps.compiles()` counts compilations.
* **The host driver** `Pipeline`: ``p = Pipeline(config, names, sizes)`` then
  ``p.step(frame)`` per `jaxrig.io.scene.RigFrame` (or ``p.run(scene)``). It owns the
  one `ReconState` pytree (everything numeric: Gaussians, keyframe buffer, camera
  deltas, Adam moments, scheduler, PRNG key, counters) plus small host bookkeeping
  (per-timestep poses, held-out views, timings). The result after timestep t depends
  only on timesteps ≤ t: nothing reads ahead, and held-out timesteps (``test_every``)
  never update the Gaussians.

Poses come from ``pose_source``: ``"track"`` (the real method: calibration-free
bootstrap, then `jaxrig.tracking`) or ``"gt"`` (oracle: the scene's ground-truth
poses and intrinsics, to isolate mapping quality). In ``"gt"`` mode the world is the
ground truth's (metres); in ``"track"`` mode it is the bootstrap's (central camera at
the first bootstrap timestep, mean step 0.1).

Frames: OpenCV camera axes; ``cam_from_world = cam_from_central · central_from_world``;
poses are jaxlie ``wxyz_xyz [7]`` arrays unless a name says ``_mat`` (``[4, 4]``).
"""

from __future__ import annotations

import atexit
import copy
import dataclasses
import functools
import queue
import threading
import time
import warnings
import weakref
from collections.abc import Callable, Iterable, Sequence
from typing import Any, NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import jaxlie
import numpy as np
from jax import Array

from jaxrig import depth as depth_mod
from jaxrig import jit_memory, sampling
from jaxrig import optimize as opt
from jaxrig import scheduler as sch
from jaxrig.bootstrap import BootstrapConfig
from jaxrig.gaussians import Gaussians
from jaxrig.metrics import psnr as psnr_fn
from jaxrig.metrics import ssim as ssim_fn

__all__ = [
    "DepthSettings",
    "PipelineConfig",
    "PipelineError",
    "Pipeline",
    "Prewarm",
    "ReconState",
    "Steps",
    "StreamEndedDuringBootstrap",
    "Tracker",
    "evaluate_views",
    "fill_uncovered",
    "keyframe_depth",
    "ExactKeyframeRender",
    "ExactTrain",
    "ViewBuckets",
    "ViewRenderer",
    "initial_capacities",
    "make_steps",
    "render_views",
    "view_counts",
    "view_intersections",
]

_C0 = 0.28209479177387814
STAGES = ("features_tracking", "depth", "insertion", "optimization", "scheduling")
"""Per-keyframe stage names of the timing breakdown (the paper's Table 3 rows)."""


class PipelineError(ValueError):
    """The stream cannot be reconstructed (message names the timestep / camera)."""


class StreamEndedDuringBootstrap(PipelineError):
    """The stream ended before the bootstrap had the frames it needs."""


# --------------------------------------------------------------------------- config


@dataclasses.dataclass(frozen=True)
class DepthSettings:
    """Plane-sweep depth for insertion (`jaxrig.depth.plane_sweep_depth`).

    Sources of camera k at keyframe t: the other K − 1 cameras at t and the previous
    ``prev_keyframes`` keyframes of camera k (padded and masked until they exist).
    Depths are in world units: ``min_depth``/``max_depth`` are used as given in
    ``"gt"`` mode (metres); in ``"track"`` mode the range comes from the bootstrap's
    points (2nd/98th percentile of their z in every camera, widened by ``widen``).
    """

    source: str = "sweep"
    """``"sweep"``: the plane sweep (the method). ``"gt"``: oracle depth, the scene's
    ground-truth depth maps (``SCENE/gt/depth``; sky, depth inf, is unmeasured and gets the
    fill's sky depth), confidence 1 — a diagnostic that isolates the mapping from the depth
    estimate, with ``pose_source="gt"`` only (ground-truth depth is metric; tracked poses
    are at the bootstrap's scale). ``configs/default_gt.py`` with ``insert.tau_a=0.1``
    (street/front3, 60 timesteps, 53 keyframes): held-out PSNR / SSIM 28.29 dB / 0.824
    with the sweep, 28.08 / 0.823 with ground-truth depth, so the sweep costs the mapping
    nothing there."""
    prev_keyframes: int = 2
    num_depths: int = 48
    num_fine: int = 9
    radius: int = 3
    min_depth: float = 1.0
    max_depth: float = 200.0
    widen: float = 2.0
    fill_stride: int = 6
    """Fill: one Gaussian per ``fill_stride``-th pixel that the render leaves uncovered
    (alpha < 0.5) (0 = off). Depth: the sweep's own where it measured the pixel (see
    ``fill_measured``), else the harmonic mean of the sweep's depths in the surrounding
    8×8 block, else 32×32 block, else ``sky_factor × max_depth`` (sky)."""
    sky_factor: float = 1.5
    fill_opacity: float = 0.5
    fill_measured: bool = True
    """Fill uncovered pixels that the sweep measured too (at their measured depth), not
    only the unmeasured ones. LoG insertion (Eq. 4) only samples where ``P_a > τ_a``:
    on the street scene at 320×240 that is 2–3 % of the pixels, so weakly textured
    surfaces with a good stereo depth (pavement, brick, facades; ``P`` of 0.05–0.2) got
    no Gaussian at all and were covered by Gaussians grown from their edges. Held-out
    PSNR / SSIM, unmeasured only -> this (street/front3, 60 timesteps, one 2-core AMD EPYC
    machine): default run 25.87 / 0.745 -> 26.16 / 0.759; ``data.scene_seed=1`` 24.52 /
    0.694 -> 24.98 / 0.713; ``configs/default_gt.py`` (oracle poses) 26.23 / 0.766 ->
    26.77 / 0.783; ~4 % more Gaussians. False: only the unmeasured pixels, as before."""


@dataclasses.dataclass(frozen=True)
class PipelineConfig:
    """Everything the pipeline needs, typed (experiments build it from a ConfigDict).

    The ``mode``/ablation switches are slots for the evaluation issue: only
    ``mode="full"`` is implemented here.
    """

    pose_source: str = "track"
    """``"track"`` (bootstrap + tracking) or ``"gt"`` (ground-truth poses/intrinsics)."""
    mode: str = "full"
    """``"full"`` rig; ``"mono"`` (central camera only) / ``"sequential"`` reserved."""
    test_every: int = 8
    """Timesteps with ``t % test_every == test_offset`` are held out (0 = none)."""
    test_offset: int = 4
    keyframe_every: int = 1
    """``"gt"`` mode keyframe rule: every this-many-th training timestep."""
    iters_per_keyframe: int = 10
    """Optimisation steps after each keyframe (one step = all K cameras of a keyframe)."""
    keyframe_capacity: int = 64
    """Initial keyframe slots (doubles when full)."""
    gaussian_capacity: int = 32768
    """Initial Gaussian slots (grows in powers of two)."""
    max_gaussians: int = 1 << 20
    max_visible: int = 0
    """Starting per-camera bucket of visible Gaussians compacted for each training step at
    full resolution (LOD factor n: ``/ n``; `ExactTrain`, grows exactly on overflow).
    0: no compaction (all slots every step)."""
    seed: int = 0
    bootstrap: BootstrapConfig = BootstrapConfig()
    last_try_focal_factor: float | None = 3.0
    """At the bootstrap's largest window (``3 n_init``) and at the end of the stream, the
    focal-determinacy gate (``bootstrap.max_focal_std``) relaxes to this multiple of
    itself (a warning says when the result needed it); a bootstrap beyond even that is
    not used (live: the window slides and it tries again; at the end of the stream:
    `StreamEndedDuringBootstrap`, naming the cameras). None: no gate at the last try.
    Measured on street/helmet5 at 160x120 (24 frames; stds 0.40-3.6 % against a 0.6 %
    gate): the ungated bootstrap had focal errors of 3-181 % and rotations 5-31 deg off
    at 0.49 px reprojection RMSE, and the mapped run an ATE of 2.4 m."""
    track: Any = None
    """``jaxrig.tracking.TrackConfig`` (None: its defaults)."""
    depth: DepthSettings = DepthSettings()
    insert: sampling.InsertConfig = sampling.InsertConfig(max_samples=2048, stochastic=True)
    """Insertion settings; the stochastic candidate draw, as ``configs/default.py`` (whose
    comment has the figures against the paper's threshold)."""
    optim: opt.OptimConfig = opt.OptimConfig(lod_factors=(4, 2, 1), prune_every=50)
    scheduler: sch.SchedulerConfig = sch.SchedulerConfig()
    prune_max_radius_frac: float = 0.0
    """Prune Gaussians whose screen radius exceeds this fraction of the image width
    (0: off). Off by default: with no densification to refill what it removes, at 0.5 it
    cost the offline refinement of street/front3 (24 timesteps) up to 1 dB (33.90 vs
    34.90 dB after 1050 steps) and the default job 0.1 dB."""
    iters_per_frame: int = 0
    """Optimisation steps on every training timestep that is not a keyframe (over the
    keyframes so far, drawn by the scheduler as after a keyframe): the mapping budget
    then follows the stream's length, not the tracker's keyframe rule. 0: none."""
    prewarm: bool = True
    """Compile training-step shapes ahead of need in a background thread (`Prewarm`)."""
    pose_gn: Any = None
    """``jaxrig.pose_gn.GNConfig`` (central poses only: ``rel=False``): after each
    keyframe's steps, Levenberg–Marquardt on the photometric residual refines the new
    keyframe's central pose and those of ``pose_gn_extra`` earlier keyframes (drawn from
    the seed and the slot, so a resumed run refines the same ones), at full resolution,
    Gaussians fixed. None: off (Adam alone moves the poses)."""
    pose_gn_extra: int = 2
    refine_iters: int = 0
    """Offline refinement steps after the stream (0 = pure on-the-fly)."""
    refine_lr_final: float = 0.01
    """The refinement's learning rates decay exponentially from the configured ones to
    this fraction of them at its last step (`jaxrig.optimize.refine_schedule`; 1.0:
    constant rates)."""
    sh_degree: int = 0
    """Spherical-harmonic degree of the Gaussians' colours (0..3)."""
    align_cameras: bool = True
    """Start the mapping from the bootstrap's ``cam_from_central`` (its inter-camera
    alignment). False is the paper's "w/o camera align" ablation: every camera starts
    at the central camera's pose (identity ``cam_from_central``) and the joint
    optimisation has to find the rig; tracking keeps the bootstrap's rig."""
    jit_map_fraction: float = 0.5
    """Before a timestep, drop JAX's compiled executables (`jaxrig.jit_memory.relieve`)
    when this process's memory mappings exceed this fraction of ``vm.max_map_count``:
    XLA:CPU maps each compiled kernel, and a long run that outgrows the limit dies in a
    compile. The executables still needed are loaded again (same binaries, same
    results). 0: never."""

    def __post_init__(self):
        if self.depth.source not in ("sweep", "gt"):
            raise ValueError("PipelineConfig.depth.source (config.depth.source) must be "
                             f"'sweep' or 'gt', got {self.depth.source!r}")
        if self.depth.source == "gt" and self.pose_source != "gt":
            raise ValueError("config.depth.source='gt' (oracle depth) needs "
                             "config.pose.source='gt': ground-truth depth is metric, tracked "
                             "poses are at the bootstrap's scale")
        if self.insert.stochastic and not self.insert.gain > 0:
            raise ValueError("PipelineConfig.insert.gain (config.insert.gain) must be > 0 "
                             f"with config.insert.stochastic=True, got {self.insert.gain}")
        if self.pose_gn is not None and self.pose_gn.rel:
            raise ValueError("PipelineConfig.pose_gn (config.optim.pose_gn_*) refines central "
                             "poses only: rel=True keeps a prior on cam_from_central that "
                             "checkpoints do not hold")
        # checked here, before a stream, not when the refinement starts after it
        try:
            opt.refine_schedule(1, self.refine_lr_final)
        except ValueError as e:
            raise ValueError(f"PipelineConfig.refine_lr_final (config.optim.refine_lr_final):"
                             f" {e}") from None


# ---------------------------------------------------------------------------- state


class ReconState(eqx.Module):
    """All numeric state of a reconstruction (the one thing a checkpoint saves).

    Fields:
      optim: `jaxrig.optimize.OptimState` — Gaussians (capacity N, world frame),
        keyframe buffer ``[C, K, H, W, 3]`` with initial central poses ``[C, 7]``,
        ``cam_from_central [K, 7]``, intrinsics ``[K, 4]``, the camera deltas and Adam.
      sched: `jaxrig.scheduler.SchedulerState` over the C keyframe slots.
      key: PRNG key.
      kf_timestep: ``[C] int32`` source timestep of each keyframe slot (−1 empty).
      num_keyframes: ``[] int32``.
      timestep: ``[] int32`` last consumed timestep index (−1: none yet).
      peak_gaussians: ``[] int32`` largest live count so far.
    """

    optim: opt.OptimState
    sched: sch.SchedulerState
    key: Array
    kf_timestep: Array
    num_keyframes: Array
    timestep: Array
    peak_gaussians: Array

    @property
    def keyframe_capacity(self) -> int:
        return int(self.kf_timestep.shape[0])

    @property
    def gaussian_capacity(self) -> int:
        return int(self.optim.alive.shape[0])

    def gaussians(self) -> Gaussians:
        return self.optim.gaussians()


def _se3_mat(p7) -> Array:
    return jaxlie.SE3(jnp.asarray(p7, jnp.float32)).as_matrix()


# ---------------------------------------------------------------- pure step functions


def keyframe_depth(
    images: Array,
    intrinsics: Array,
    cam_from_world: Array,
    prev_images: Array,
    prev_cam_from_world: Array,
    prev_valid: Array,
    min_depth: Array,
    max_depth: Array,
    settings: DepthSettings = DepthSettings(),
) -> depth_mod.DepthResult:
    """Plane-sweep depth of every camera of one keyframe (vmapped over the K cameras).

    Args:
      images: ``[K, H, W, 3]`` float in [0, 1], the keyframe's images.
      intrinsics: ``[K, 4]`` ``(fx, fy, cx, cy)``.
      cam_from_world: ``[K, 4, 4]`` the keyframe's camera poses.
      prev_images: ``[P, K, H, W, 3]`` previous keyframes (P = ``prev_keyframes``).
      prev_cam_from_world: ``[P, K, 4, 4]`` their camera poses.
      prev_valid: ``[P] bool`` which previous keyframes exist.
      min_depth, max_depth: ``[]`` sweep range (world units).

    Returns:
      `DepthResult` with leading ``[K]``. Sources of camera k: its own previous
      keyframes first (widest baselines, used by the coarse sweep), then the other
      cameras of this timestep.
    """
    k = images.shape[0]
    p = prev_images.shape[0]
    # static gather: for camera i, its P previous frames, then the other cameras at t
    others = np.asarray([[j for j in range(k) if j != i] for i in range(k)], np.int32)
    others = others.reshape(k, k - 1)
    src_img = jnp.concatenate(
        [jnp.swapaxes(prev_images, 0, 1), images[others]], axis=1)  # [K, S, H, W, 3]
    src_pose = jnp.concatenate(
        [jnp.swapaxes(prev_cam_from_world, 0, 1), cam_from_world[others]], axis=1)
    src_k = jnp.concatenate(
        [jnp.broadcast_to(intrinsics[:, None], (k, p, 4)), intrinsics[others]], axis=1)
    valid = jnp.concatenate([jnp.broadcast_to(prev_valid[None], (k, p)),
                             jnp.ones((k, k - 1), bool)], axis=1)

    def one(img, intr, pose, s_img, s_k, s_pose, s_valid):
        rel = depth_mod.relative_poses(pose, s_pose)
        return depth_mod.plane_sweep_depth(
            img, intr, s_img, s_k, rel, src_valid=s_valid,
            min_depth=min_depth, max_depth=max_depth, num_depths=settings.num_depths,
            num_fine=settings.num_fine, radius=settings.radius,
            coarse_sources=p if p > 0 else None,
        )

    return jax.vmap(one)(images, intrinsics, cam_from_world, src_img, src_k, src_pose, valid)


class OracleDepth(NamedTuple):
    """``depth.source="gt"``: the fields of `jaxrig.depth.DepthResult` that insertion
    uses, ``[K, H, W]`` each."""

    depth: Array
    confidence: Array
    valid: Array


def _block_inv_depth(depth: Array, valid: Array, b: int) -> tuple[Array, Array]:
    """Harmonic-mean depth of the valid pixels of each ``b × b`` block, upsampled.

    ``depth, valid [H, W]`` → ``(depth [H, W], has [H, W] bool)`` (edge blocks padded).
    """
    h, w = depth.shape
    hp, wp = -(-h // b) * b, -(-w // b) * b
    inv = jnp.where(valid, 1.0 / jnp.where(valid, depth, 1.0), 0.0)
    inv = jnp.pad(inv, ((0, hp - h), (0, wp - w)))
    cnt = jnp.pad(valid.astype(jnp.float32), ((0, hp - h), (0, wp - w)))
    s = inv.reshape(hp // b, b, wp // b, b).sum((1, 3))
    c = cnt.reshape(hp // b, b, wp // b, b).sum((1, 3))
    has = c >= max(2, b * b // 32)
    d = jnp.where(has, c / jnp.maximum(s, 1e-12), 0.0)
    up = jnp.repeat(jnp.repeat(d, b, 0), b, 1)[:h, :w]
    hup = jnp.repeat(jnp.repeat(has, b, 0), b, 1)[:h, :w]
    return up, hup


def fill_uncovered(
    gaussians: Gaussians,
    images: Array,
    cam_from_world: Array,
    intrinsics: Array,
    alpha: Array,
    depth: Array,
    depth_valid: Array,
    sky_depth: Array,
    settings: DepthSettings = DepthSettings(),
) -> tuple[Gaussians, Array]:
    """Strided fill of the pixels the model leaves uncovered.

    Flat regions (road, walls) and the sky have no texture for LoG insertion nor for
    stereo, and weakly textured ones (``P_a ≤ τ_a``) none for LoG insertion; without
    Gaussians there they render as background. One isotropic Gaussian per
    ``settings.fill_stride``-th pixel with ``alpha < 0.5``, at the sweep's depth where it
    is valid and else at the depth of its surroundings (see `DepthSettings.fill_stride`;
    ``settings.fill_measured=False``: unmeasured pixels only), DC colour from the image,
    scale ``z · stride / (2 f)``, opacity ``settings.fill_opacity``.

    Args:
      gaussians: capacity-padded model with at least ``K · (H/s) · (W/s)`` dead slots
        (the caller grows it; extra samples are dropped).
      images: ``[K, H, W, 3]`` float in [0, 1]; cam_from_world ``[K, 4, 4]``;
        intrinsics ``[K, 4]``; alpha ``[K, H, W]`` render opacity before insertion;
        depth, depth_valid ``[K, H, W]`` the sweep's z-depth; sky_depth ``[]``.

    Returns:
      ``(gaussians, inserted [] int32)``.
    """
    s = int(settings.fill_stride)
    k, h, w = alpha.shape
    ys = jnp.arange(s // 2, h, s)
    xs = jnp.arange(s // 2, w, s)
    yy, xx = jnp.meshgrid(ys, xs, indexing="ij")
    yy, xx = yy.ravel(), xx.ravel()
    means, cols, logs, sel = [], [], [], []
    for i in range(k):
        d8, h8 = _block_inv_depth(depth[i], depth_valid[i], 8)
        d32, h32 = _block_inv_depth(depth[i], depth_valid[i], 32)
        z_map = jnp.where(h8, d8, jnp.where(h32, d32, sky_depth))
        measured = depth_valid[i][yy, xx]
        z = z_map[yy, xx]
        if settings.fill_measured:
            z = jnp.where(measured, depth[i][yy, xx], z)
        ok = (alpha[i][yy, xx] < 0.5) & jnp.isfinite(z) & (z > 0)
        if not settings.fill_measured:
            ok &= ~measured
        fx, fy, cx, cy = intrinsics[i, 0], intrinsics[i, 1], intrinsics[i, 2], intrinsics[i, 3]
        u, v = xx.astype(jnp.float32) + 0.5, yy.astype(jnp.float32) + 0.5
        pc = jnp.stack([(u - cx) / fx * z, (v - cy) / fy * z, z], -1)
        wfc = jnp.linalg.inv(cam_from_world[i])
        means.append(pc @ wfc[:3, :3].T + wfc[None, :3, 3])
        cols.append(jnp.clip(images[i][yy, xx], 0.0, 1.0))
        logs.append(jnp.log(jnp.maximum(z * s / (fx + fy), 1e-8)))
        sel.append(ok)
    means, cols, logs, sel = (jnp.concatenate(a) for a in (means, cols, logs, sel))
    m = sel.shape[0]
    n = gaussians.capacity
    free = jnp.nonzero(~gaussians.alive, size=m, fill_value=n)[0]
    # the j-th selected sample goes to the j-th free slot
    rank = jnp.cumsum(sel) - 1
    dst = jnp.where(sel, free[jnp.clip(rank, 0, m - 1)], n)
    g = gaussians
    sh = jnp.zeros((m,) + g.sh.shape[1:], g.sh.dtype).at[:, 0].set((cols - 0.5) / _C0)
    op = jnp.full((m,), jnp.log(settings.fill_opacity / (1.0 - settings.fill_opacity)))
    new = Gaussians(
        means=means.astype(g.means.dtype),
        log_scales=jnp.repeat(logs[:, None], 3, axis=1).astype(g.log_scales.dtype),
        quats=jnp.zeros((m, 4), g.quats.dtype).at[:, 0].set(1.0),
        opacity_logits=op.astype(g.opacity_logits.dtype),
        sh=sh,
        alive=jnp.ones((m,), bool),
    )
    g = jax.tree.map(lambda a, b: a.at[dst].set(b, mode="drop"), g, new)
    return g, jnp.sum(dst < n).astype(jnp.int32)


def render_views(
    gaussians: Gaussians,
    cam_from_world: Array,
    intrinsics: Array,
    width: int,
    height: int,
    background: Array | None = None,
    max_intersections: int | None = None,
    max_visible: int | None = None,
    antialiased: bool = False,
) -> Array:
    """Render ``V`` views: ``cam_from_world [V, 7]`` (wxyz_xyz), ``intrinsics [V, 4]`` →
    ``rgb [V, H, W, 3]`` clipped to [0, 1]. ``max_intersections``: static (tile,
    Gaussian) capacity per view (None: the renderer's default, ``16 N`` — slow for large
    capacities); ``max_visible``: static visible-Gaussian capacity per view
    (`jaxrig.render.render_rig`; None: all N slots). `ViewRenderer` picks tight exact
    ones. ``antialiased``: as the model was trained (`OptimConfig.antialiased`).

    The views are composited as one pool of work (`jaxrig.render.render_rig`, as the
    training renders), not a ``vmap`` of `jaxrig.render.render`, whose batched
    compositing loops run every view for the longest view's trip count."""
    return _render_views_counted(gaussians, cam_from_world, intrinsics, width, height,
                                 background, max_intersections, max_visible, antialiased)[0]


def _render_views_counted(gaussians, cam_from_world, intrinsics, width, height, background=None,
                          max_intersections=None, max_visible=None, antialiased=False):
    """`render_views` plus ``(overflow, pairs, visible)``: whether any pair or visible
    Gaussian was dropped, and the most pairs / visible Gaussians one view needs."""
    from jaxrig.render import render_rig

    bg = None if background is None else jnp.asarray(background, jnp.float32)
    res = render_rig(gaussians, jaxlie.SE3(cam_from_world), intrinsics, width, height, bg,
                     max_intersections=max_intersections, max_visible=max_visible,
                     antialiased=antialiased)
    over = jnp.sum(res.overflow) + jnp.sum(res.visible_overflow)
    return (jnp.clip(res.rgb, 0.0, 1.0), over, jnp.max(res.num_intersections),
            jnp.max(res.num_visible))


def view_intersections(gaussians: Gaussians, cam_from_world: Array, intrinsics: Array,
                       width: int, height: int) -> Array:
    """``[V]`` int32: (tile, Gaussian) pairs an exact render of each view needs."""
    return view_counts(gaussians, cam_from_world, intrinsics, width, height)[0]


def view_counts(gaussians: Gaussians, cam_from_world: Array, intrinsics: Array,
                width: int, height: int) -> tuple[Array, Array]:
    """``(pairs [V], visible [V])`` int32 of ``V`` views (``cam_from_world [V, 7]``,
    ``intrinsics [V, 4]``): the (tile, Gaussian) pairs and the visible Gaussians an
    exact render of each view needs (one projection per view, no sort)."""
    from jaxrig.render import count_intersections

    return jax.vmap(lambda p, i: count_intersections(gaussians, jaxlie.SE3(p), i, width, height,
                                                     with_visible=True))(cam_from_world,
                                                                         intrinsics)


class ViewBuckets:
    """Tight exact capacities for renders of given views: a host callable
    ``(gaussians, cam_from_world [V, 7], intrinsics [V, 4]) -> (max_intersections,
    max_visible)`` for `render_views` / `jaxrig.render.render_rig`.

    Each call counts what the views need (`view_counts`, projection only) and returns
    the smallest power-of-two buckets ``>= headroom ×`` those counts (pairs never below
    ``minimum``; ``visible_headroom`` for the visible count, default ``headroom``), never
    shrinking, so no render is ever truncated and the number of
    compilations stays at a handful per Gaussian capacity. A bucket grows once a count
    reaches ``1 / margin`` of it (``margin`` 1: only when the count exceeds it, for
    renders at exactly the counted poses; > 1 for callers whose poses move after the
    count, e.g. `jaxrig.heldout.HeldOutPoseRefiner`). ``max_visible`` is None while
    the bucket is not smaller than the Gaussian capacity, or with ``compact=False`` (no
    compaction). Thread-safe.
    """

    def __init__(self, width: int, height: int, minimum: int = 4096, headroom: float = 1.5,
                 margin: float = 1.0, visible_headroom: float | None = None,
                 compact: bool = True):
        self.compact = bool(compact)
        self.width, self.height = int(width), int(height)
        self.capacity = int(minimum)
        self.visible = 0
        self.headroom, self.margin = float(headroom), float(margin)
        self.visible_headroom = self.headroom if visible_headroom is None else float(
            visible_headroom)
        self._lock = threading.Lock()
        self._count = jax.jit(functools.partial(view_counts, width=self.width,
                                                height=self.height))

    def __call__(self, gaussians: Gaussians, cam_from_world: Array,
                 intrinsics: Array) -> tuple[int, int | None]:
        pairs, seen = self._count(gaussians, cam_from_world, intrinsics)
        return self.update(int(jnp.max(pairs)), int(jnp.max(seen)), gaussians.capacity)

    def current(self, num_slots: int) -> tuple[int, int | None]:
        """The buckets as they stand, for ``num_slots`` Gaussian slots (as `__call__`)."""
        return self.update(0, 0, num_slots)

    def update(self, pairs: int, visible: int, num_slots: int) -> tuple[int, int | None]:
        """Grow the buckets for views that need ``pairs`` / ``visible`` (e.g. the counts a
        render reported) among ``num_slots`` Gaussian slots; returns them as `__call__`."""
        from jaxrig.render import visible_bucket

        with self._lock:  # callers may render from several threads (`export_video`)
            if pairs * self.margin > self.capacity:
                self.capacity = opt.intersection_bucket(pairs, self.headroom)
            if visible * self.margin > self.visible:
                self.visible = visible_bucket(visible, self.visible_headroom)
            vis = self.visible if self.compact and self.visible < num_slots else None
            return self.capacity, vis


class ViewRenderer:
    """Exact `render_views` with tight capacities (`ViewBuckets`; host callable, jitted
    inside): ``__call__(gaussians, cam_from_world [V, 7], intrinsics [V, 4]) -> rgb [V, H,
    W, 3]``.

    The first call counts what the views need; later calls render with the current
    buckets and, when the render reports a dropped pair (or visible Gaussian), grow them
    and render again, so every image is exact and no count pass precedes each render
    (default run's final model, a 3-camera timestep, 12 interleaved repeats: 651 -> 566
    ms median against counting before every render).

    ``compact``: also compact each view's visible Gaussians (`jaxrig.render.render_rig`'s
    ``max_visible``) — only they are sorted and binned (same timestep, same pair bucket:
    628 -> 538 ms). Off by default: by the end of the default run the forward camera
    sees 77k of the 131k slots, so the final evaluation and exports render uncompacted
    anyway, while the visible buckets of the partial (per-checkpoint) evaluations cost
    two more ~8 s compiles on a cold run. Worth it for many renders of a model much
    smaller than its capacity.
    """

    def __init__(self, width: int, height: int, background: Array | None = None,
                 minimum: int = 4096, headroom: float = 1.5, compact: bool = False,
                 antialiased: bool = False):
        self.width, self.height = int(width), int(height)
        # The visible bucket only needs room for the next views (renders are at the counted
        # poses): 1.25 keeps a forward camera's ~44k of 131k slots in a 64k bucket.
        self.buckets = ViewBuckets(width, height, minimum, headroom, visible_headroom=1.25,
                                   compact=compact)
        self._counted = False
        # Counts are of the plain projection: Mip-Splatting's compensation only lowers
        # opacities, so they bound what an antialiased render needs (exact either way).
        self._render = jax.jit(functools.partial(_render_views_counted, width=self.width,
                                                 height=self.height, background=background,
                                                 antialiased=bool(antialiased)),
                               static_argnames=("max_intersections", "max_visible"))

    @property
    def capacity(self) -> int:
        """The current (tile, Gaussian) pair bucket."""
        return self.buckets.capacity

    def __call__(self, gaussians: Gaussians, cam_from_world: Array, intrinsics: Array) -> Array:
        if not self._counted:
            cap, vis = self.buckets(gaussians, cam_from_world, intrinsics)
            self._counted = True
        else:
            cap, vis = self.buckets.current(gaussians.capacity)
        while True:
            rgb, over, pairs, seen = self._render(gaussians, cam_from_world, intrinsics,
                                                  max_intersections=cap, max_visible=vis)
            if int(over) == 0:
                return rgb
            cap, vis = self.buckets.update(int(pairs), int(seen), gaussians.capacity)

    def _cache_size(self) -> int:
        return int(self._render._cache_size())


@jax.jit
@jax.vmap
def _view_metrics(rgb: Array, gt: Array) -> tuple[Array, Array]:
    """PSNR and SSIM of K renders ``[K, H, W, 3]`` against their ground truths, jitted
    (eager SSIM costs ~8x as much: about 5 s per evaluation of the default run)."""
    return psnr_fn(rgb, gt), ssim_fn(rgb, gt)


def evaluate_views(
    state: ReconState,
    frames: Sequence[tuple[Sequence[np.ndarray], Array]],
    render_fn: Callable | None = None,
    pose_refiner: Callable | None = None,
    renders: list | None = None,
) -> list[dict]:
    """Per-view PSNR/SSIM of held-out frames, rendered from the current model.

    Args:
      state: the `ReconState`.
      frames: ``(images, central_from_world)`` pairs: K uint8 images ``[H, W, 3]`` and
        the central pose ``[7]`` (wxyz_xyz) of that timestep; camera k is rendered at
        ``cam_from_central_k · central_from_world`` with the optimised relative
        transforms. Held-out poses are not optimised (see ``pose_refiner``).
      render_fn: a jitted `render_views` (``render_fn(g, poses, intr)``); default jits one.
      pose_refiner: optional `jaxrig.heldout.HeldOutPoseRefiner`: each frame is also
        scored after its central pose is aligned to its own K images (Gaussians frozen).
      renders: optional list; each frame's K renders at the given pose are appended to
        it (uint8 ``[K, H, W, 3]``, ``round(255 rgb)``).

    Returns:
      One dict per (frame, camera): ``frame``, ``camera``, ``psnr``, ``ssim``; with a
      ``pose_refiner`` also ``psnr_pose_aligned``, ``ssim_pose_aligned`` and the
      alignment's size, ``pose_align_deg`` / ``pose_align_m`` (scene units).
    """
    kf = state.optim.keyframes
    w, h = kf.image_size
    if render_fn is None:
        render_fn = jax.jit(functools.partial(render_views, width=w, height=h))
    rel = _current_rel(state.optim)
    out = []
    g = state.gaussians()
    for fi, (images, central) in enumerate(frames):
        central = jnp.asarray(central, jnp.float32)
        gts = jnp.asarray(np.stack([np.asarray(img, np.float32) for img in images]) / 255.0)
        rgb = render_fn(g, _compose(rel, central), kf.intrinsics)
        p_, s_ = _view_metrics(rgb, gts)
        if renders is not None:
            renders.append((np.asarray(rgb) * 255).round().astype(np.uint8))
        rows = [{"frame": fi, "camera": k, "psnr": float(p_[k]), "ssim": float(s_[k])}
                for k in range(gts.shape[0])]
        if pose_refiner is not None:
            aligned, _, _ = pose_refiner(g, central, rel, kf.intrinsics, gts)
            change = (jaxlie.SE3(aligned) @ jaxlie.SE3(central).inverse()).log()
            p_, s_ = _view_metrics(render_fn(g, _compose(rel, aligned), kf.intrinsics), gts)
            for k, row in enumerate(rows):
                row.update(psnr_pose_aligned=float(p_[k]), ssim_pose_aligned=float(s_[k]),
                           pose_align_deg=float(jnp.degrees(jnp.linalg.norm(change[3:]))),
                           pose_align_m=float(jnp.linalg.norm(change[:3])))
        out.extend(rows)
    return out


def _current_rel(optim: opt.OptimState) -> Array:
    """``cam_from_central [K, 7]`` with the optimised deltas."""
    kf = optim.keyframes
    rel = optim.params["rel_delta"]
    is_c = (jnp.arange(rel.shape[0]) == kf.central)[:, None]
    rel = jnp.where(is_c, 0.0, rel)
    return jax.vmap(lambda c, d: (jaxlie.SE3.exp(d) @ jaxlie.SE3(c)).wxyz_xyz)(
        kf.cam_from_central, rel)


def _compose(rel: Array, central: Array) -> Array:
    c = jaxlie.SE3(central)
    return jax.vmap(lambda r: (jaxlie.SE3(r) @ c).wxyz_xyz)(rel)


def keyframe_central_poses(state: ReconState) -> Array:
    """``[C, 7]`` optimised central poses of the keyframe slots (``exp(δ) · initial``)."""
    kf = state.optim.keyframes
    return jax.vmap(lambda d, p: (jaxlie.SE3.exp(d) @ jaxlie.SE3(p)).wxyz_xyz)(
        state.optim.params["central_delta"], kf.central_from_world)


# -------------------------------------------------------------------------- jitting


class Prewarm:
    """Compiles jitted steps before they are needed, in one background (daemon) thread.

    XLA compiles on one core while the host loop computes on the others, so a step shape
    the run will need (the training step of an LOD level not reached yet, the next
    capacity bucket when a bucket is nearly full) costs little wall time when it is
    compiled ahead. ``submit(key, fn)`` queues ``fn()`` (a ``jit(f).lower(...).compile()``:
    jax keeps the executable, so the later call with the same shapes does not compile
    again); ``wait(key)`` before that call waits for a running compile of it, or takes a
    queued one off the queue (the caller then compiles it itself). Results are unchanged:
    the same executable runs either way.
    """

    def __init__(self) -> None:
        self._q: queue.Queue = queue.Queue()
        self._jobs: dict = {}  # key -> [state, Event]; state: queued|running|done|dropped
        self._lock = threading.Lock()
        self._thread: threading.Thread | None = None
        self.compiled: list = []
        self.seconds = 0.0

    def submit(self, key, fn: Callable[[], Any]) -> None:
        with self._lock:
            if key in self._jobs:
                return
            job = ["queued", threading.Event()]
            self._jobs[key] = job
            if self._thread is None:
                self._thread = threading.Thread(target=self._run, name="jaxrig-prewarm",
                                                daemon=True)
                self._thread.start()
        self._q.put((key, fn, job))

    def wait(self, key) -> None:
        with self._lock:
            job = self._jobs.get(key)
            if job is None or job[0] == "done":
                return
            if job[0] == "queued":
                job[0] = "dropped"
                return
        job[1].wait()

    def pending(self) -> int:
        with self._lock:
            return sum(j[0] in ("queued", "running") for j in self._jobs.values())

    def close(self) -> None:
        """Drop queued compiles and wait for a running one (call before exiting)."""
        with self._lock:
            for j in self._jobs.values():
                if j[0] == "queued":
                    j[0] = "dropped"
            thread = self._thread
        if thread is not None:
            self._q.put(None)
            thread.join()
            with self._lock:
                self._thread = None

    def reset(self) -> None:
        """`close`, then forget every job, so that any key can be submitted again (after
        `jax.clear_caches` has dropped the executables the done ones left)."""
        self.close()
        with self._lock:
            self._jobs.clear()

    def _run(self) -> None:
        while True:
            item = self._q.get()
            if item is None:
                return
            key, fn, job = item
            with self._lock:
                if job[0] != "queued":
                    job[1].set()
                    continue
                job[0] = "running"
            t0 = time.perf_counter()
            try:
                fn()
                ok = True
            except Exception as e:  # a failed prewarm only means the call compiles
                _debug("prewarm failed", key, repr(e))
                ok = False
            with self._lock:
                job[0] = "done"
                if ok:
                    self.compiled.append(key)
                    self.seconds += time.perf_counter() - t0
            job[1].set()


class ExactTrain:
    """The training step as a host callable: ``(optim, sched, slot, level) -> (optim,
    sched, metrics)`` — one jitted `jaxrig.optimize.optimize_step` through
    `jaxrig.optimize.capacity_step` (per-LOD-level (tile, Gaussian) capacity buckets in
    ``capacities``; a step that would overflow is redone with a larger bucket, so every
    step is exact), then the scheduler update of that keyframe. With ``visible``
    (level → ``Batch.max_visible``), each camera's visible Gaussians are compacted into
    that many slots before sorting and binning (`jaxrig.render.render_rig`), grown and
    redone the same way: the per-slot cost then follows what the keyframe sees, not the
    Gaussian capacity.

    The pair capacity sets the size of the binning sort and of the rasterizer's work
    lists, so a tight one roughly halves a full-resolution step against a worst-case
    static one; buckets only grow (each new bucket is one ~25 s compile on 2 cores).
    Buckets are powers of two, so after the first sizing every growth doubles the
    bucket whatever ``headroom`` is: a larger headroom saves at most the first growth
    and makes every step sort and walk up to that much more capacity (1.25: buckets
    1.25-2.5x the count; 2.0 gave 2-4x).
    """

    def __init__(self, update_sched: Callable, capacities: dict[int, int],
                 headroom: float = 1.25, visible: dict[int, int] | None = None,
                 prewarm: Prewarm | None = None, near_full: float = 0.7):
        self.optimize = opt.JitStep(opt.optimize_step)
        self.update_sched = update_sched
        self.capacities = capacities
        self.headroom = float(headroom)
        self.visible = visible
        self.prewarm = prewarm
        self.near_full = float(near_full)
        self.visible_headroom = 1.25  # capacity_step's visible rule, here and in _predict
        self.on_pair_growth: Callable | None = None  # (optim, level, next bucket) hook

    def _step(self, optim, batch):
        if self.prewarm is not None:
            self.prewarm.wait(("train", batch.level, batch.max_intersections,
                               batch.max_visible))
        return self.optimize(optim, batch)

    def __call__(self, optim, sched, slot, level: int, lr_scale=None):
        optim, m = opt.capacity_step(self._step, optim, slot, int(level),
                                     self.capacities, self.headroom, visible=self.visible,
                                     visible_headroom=self.visible_headroom,
                                     grow_together=self.near_full, lr_scale=lr_scale)
        sched = self.update_sched(sched, jnp.asarray(slot, jnp.int32), jnp.int32(level),
                                  m["render_x"])
        if self.prewarm is not None:
            self._predict(optim, int(level), m)
        return optim, sched, m

    def prewarm_level(self, optim, level: int, cap: int | None = None,
                      mv: int | None = None) -> None:
        """Queue the compile of the step at ``level`` with pair bucket ``cap`` and visible
        bucket ``mv`` (default: the current buckets; nothing when the level has none)."""
        if self.prewarm is None:
            return
        cap = self.capacities.get(level) if cap is None else cap
        if cap is None:
            return
        if mv is None and self.visible is not None:
            mv = self.visible.get(level)
            if mv is None:
                return
        batch = opt.Batch(jnp.asarray(0, jnp.int32), int(level), int(cap),
                          None if mv is None else int(mv))
        self.prewarm.submit(("train", int(level), int(cap), batch.max_visible),
                            lambda: self.optimize.lower(optim, batch).compile())

    def _predict(self, optim, level: int, m: dict) -> None:
        """Buckets used beyond ``near_full`` of their size: compile the (pair, visible)
        bucket pair a growth would pick (`capacity_step`'s rule, which with
        ``grow_together`` grows both when both are that full) before the step that
        overflows needs it."""
        from jaxrig.render import visible_bucket

        cap = self.capacities[level]
        mv = None if self.visible is None else self.visible[level]
        nxt_cap, nxt_mv = cap, mv
        if int(m["num_intersections"]) > self.near_full * cap:
            nxt_cap = opt.intersection_bucket(cap + 1, self.headroom)
        if mv is not None and int(m["num_visible"]) > self.near_full * mv:
            nxt_mv = visible_bucket(mv + 1, self.visible_headroom)
        if (nxt_cap, nxt_mv) != (cap, mv):
            self.prewarm_level(optim, level, nxt_cap, nxt_mv)
        if nxt_cap != cap and self.on_pair_growth is not None:
            self.on_pair_growth(optim, level, nxt_cap)

    def _cache_size(self) -> int:
        return int(self.optimize._cache_size())


class ExactKeyframeRender:
    """The current model's render of keyframe ``slot`` at full resolution, exact:
    ``(optim, slot) -> (rgb [K, H, W, 3] in [0, 1], alpha [K, H, W])`` (for insertion and
    the fill). Shares the full-resolution capacity bucket of `ExactTrain`."""

    def __init__(self, capacities: dict[int, int], level: int, headroom: float = 1.25,
                 prewarm: Prewarm | None = None):
        self.capacities = capacities
        self.level = int(level)
        self.headroom = float(headroom)
        self.prewarm = prewarm

        def render_kf(optim, slot, cap):
            rgb, res = opt.render_keyframe(optim.params, optim.alive, optim.keyframes, slot,
                                           self.level, optim.config, cap)
            return (jnp.clip(rgb, 0.0, 1.0), res.alpha, jnp.sum(res.overflow),
                    jnp.max(res.num_intersections))

        self._render = jax.jit(render_kf, static_argnums=2)

    def __call__(self, optim, slot):
        caps = self.capacities
        if self.level not in caps:
            caps[self.level] = opt.intersection_bucket(
                opt._count_jit(optim, jnp.asarray(slot, jnp.int32), self.level), self.headroom)
        while True:
            if self.prewarm is not None:
                self.prewarm.wait(("render_kf", caps[self.level]))
            rgb, alpha, over, need = self._render(optim, slot, caps[self.level])
            if int(over) == 0:
                return rgb, alpha
            caps[self.level] = opt.intersection_bucket(int(need), self.headroom)

    def prewarm_bucket(self, optim, level: int, cap: int) -> None:
        """Queue the compile of this render with pair bucket ``cap`` (a hook of
        `ExactTrain.on_pair_growth`: the two share the full-resolution bucket)."""
        if self.prewarm is None or int(level) != self.level:
            return
        slot = jnp.asarray(0, jnp.int32)
        self.prewarm.submit(("render_kf", int(cap)),
                            lambda: self._render.lower(optim, slot, int(cap)).compile())

    def _cache_size(self) -> int:
        return int(self._render._cache_size())


def initial_capacities(optim_config: opt.OptimConfig) -> dict[int, int]:
    """Per-LOD-level starting (tile, Gaussian) buckets from
    ``OptimConfig.max_intersections`` (full resolution, per camera): level with factor n
    starts at the power of two ``>= max_intersections / n`` — not ``/ n²``: Gaussians
    larger than a tile cover as many tiles at every level, so coarse levels keep
    relatively more pairs. Empty when ``max_intersections`` is None (then every level is
    sized from a first count)."""
    mi = optim_config.max_intersections
    if mi is None:
        return {}
    return {lvl: opt.intersection_bucket(max(int(mi) // int(n), 1), 1.0)
            for lvl, n in enumerate(optim_config.lod_factors)}


@dataclasses.dataclass
class Steps:
    """The step functions of one pipeline: jitted pure functions, and three host
    callables that manage exact (tile, Gaussian) capacity buckets around jitted
    renders (`ExactTrain`, `ExactKeyframeRender`, `ViewRenderer`). One compilation per
    shape bucket and LOD level, never one per keyframe."""

    depth: Callable
    insert: Callable
    fill: Callable
    render_kf: Callable
    train: Callable
    sample: Callable
    sched_update: Callable
    sched_add: Callable
    gt_x: Callable
    views: Callable
    prewarm: Prewarm | None = None
    """The background compiler shared by ``train`` and ``render_kf`` (None: off)."""
    cleared: dict = dataclasses.field(default_factory=dict)
    """Compiled variants per step dropped by `jax.clear_caches` (`jaxrig.jit_memory`)."""

    def compiles(self) -> dict:
        """Number of compiled (or cache-loaded) variants per step: ``_cache_size`` of each
        jit, plus those dropped earlier by a cache clear."""
        out = {}
        for f in dataclasses.fields(self):
            if f.name in ("prewarm", "cleared"):
                continue
            fn = getattr(self, f.name)
            size = getattr(fn, "_cache_size", None)
            out[f.name] = int(size()) + self.cleared.get(f.name, 0) if callable(size) else -1
        return out

    def before_cache_clear(self) -> None:
        """Stop the background compiler and count what the clear will drop."""
        if self.prewarm is not None:
            self.prewarm.reset()
        for name, n in self.compiles().items():
            if n >= 0:
                self.cleared[name] = n


def make_steps(config: PipelineConfig, width: int, height: int) -> Steps:
    """The step functions for images of ``width × height`` (see `Steps`)."""
    s = sch.frequency_scheduler(config.scheduler)
    ocfg = config.optim
    factors = tuple(ocfg.lod_factors)

    def sample(sched, key):
        key, sub = jax.random.split(key)
        slot = s.sample(sched, sub)
        return key, slot, sched.level[slot]

    caps = initial_capacities(ocfg)
    visible = None
    if config.max_visible > 0:  # level with factor n starts at max_visible / n (at coarse
        # levels Gaussians under a pixel are culled); grown per level on overflow
        from jaxrig.render import visible_bucket

        visible = {lvl: visible_bucket(max(config.max_visible // int(n), 1), 1.0)
                   for lvl, n in enumerate(factors)}
    sched_update = jax.jit(s.update)
    full = len(factors) - 1
    pre = Prewarm() if config.prewarm else None
    if pre is not None:
        _PREWARMS.add(pre)
    render_kf = ExactKeyframeRender(caps, full, prewarm=pre)
    train = ExactTrain(sched_update, caps, visible=visible, prewarm=pre)
    train.on_pair_growth = render_kf.prewarm_bucket
    return Steps(
        depth=jax.jit(functools.partial(keyframe_depth, settings=config.depth)),
        insert=jax.jit(functools.partial(sampling.insert_timestep, config=config.insert)),
        fill=jax.jit(functools.partial(fill_uncovered, settings=config.depth)),
        render_kf=render_kf,
        train=train,
        sample=jax.jit(sample),
        sched_update=sched_update,
        sched_add=jax.jit(s.add),
        gt_x=jax.jit(lambda imgs: sch.gt_spectral_pyramid(imgs, factors)),
        views=ViewRenderer(width, height, background=jnp.asarray(ocfg.background),
                           minimum=caps.get(full, 4096), antialiased=ocfg.antialiased),
        prewarm=pre,
    )


_PREWARMS: weakref.WeakSet = weakref.WeakSet()


@atexit.register
def _close_prewarms() -> None:  # never exit while XLA compiles in a daemon thread
    for p in list(_PREWARMS):
        p.close()


# ----------------------------------------------------------------------- host driver


@dataclasses.dataclass
class Rig:
    """The rig the mapping uses: names, central index, focal / intrinsics, relative
    transforms ``cam_from_central [K, 7]`` (initial; the optimised ones live in the
    state), and for ``"track"`` mode the bootstrap tree."""

    names: tuple[str, ...]
    central: int
    intrinsics: np.ndarray
    cam_from_central: np.ndarray
    tree: Any = None


@dataclasses.dataclass
class StepOutput:
    """What `Pipeline.step` did for one timestep (host values)."""

    timestep: int
    phase: str
    """``"bootstrap"`` (buffered), ``"keyframe"``, ``"frame"``, ``"test"``, ``"lost"``."""
    central_from_world: np.ndarray | None = None
    ms: dict = dataclasses.field(default_factory=dict)
    metrics: dict = dataclasses.field(default_factory=dict)


class Pipeline:
    """The host loop over a rig stream (see the module docstring).

    Args:
      config: `PipelineConfig`.
      names: K camera names; sizes: K ``(width, height)`` (all equal here).
      ground_truth: a `jaxrig.io.scene.SceneGroundTruth` — required for
        ``pose_source="gt"`` (poses and intrinsics); otherwise unused.
      tracker: the bootstrap and tracking callables of ``pose_source="track"``
        (`Tracker`; default: the method's own).

    Attributes (host bookkeeping, all JSON-able except ``track``): ``trajectory``
    ``{t: central_from_world [7]}`` for every timestep with a pose (tracked / GT;
    keyframes additionally have optimised poses in the state), ``timestamps``
    ``{t: [K]}``, ``test_timesteps`` (held-out t in order), ``log`` (one dict per
    keyframe), ``stage_ms`` (summed per stage over keyframes).
    """

    def __init__(self, config: PipelineConfig, names: Sequence[str],
                 sizes: Sequence[tuple[int, int]], ground_truth=None,
                 tracker: Tracker | None = None):
        if config.pose_source not in ("track", "gt"):
            raise PipelineError(f"pose_source must be 'track' or 'gt', got {config.pose_source!r}")
        if config.mode != "full":
            raise PipelineError(f"mode {config.mode!r} is not implemented (only 'full')")
        if len(set(map(tuple, sizes))) != 1:
            raise PipelineError(f"all cameras must share one image size here, got {list(sizes)}")
        self.config = config
        self.names = tuple(names)
        self.width, self.height = map(int, sizes[0])
        self.gt = ground_truth
        if config.pose_source == "gt" and ground_truth is None:
            raise PipelineError("pose_source='gt' needs the scene's ground truth (SCENE/gt)")
        self.steps = make_steps(config, self.width, self.height)
        self.state: ReconState | None = None
        self.rig: Rig | None = None
        self.tracker = Tracker() if tracker is None else tracker
        self.track = None
        self.track_config = None
        self.depth_range = (config.depth.min_depth, config.depth.max_depth)
        self.scene_scale = 1.0
        self.trajectory: dict[int, list[float]] = {}
        self.timestamps: dict[int, list[float]] = {}
        self.test_timesteps: list[int] = []
        self.test_images: dict[int, list[np.ndarray]] = {}
        self.log: list[dict] = []
        self.stage_ms = {s: 0.0 for s in STAGES}
        self.keyframe_ms: list[float] = []
        self._pending: list = []  # bootstrap frames
        self.bootstrap_ms = 0.0
        self.bootstrap_message = ""  # why the last bootstrap try asked for more frames
        self.frame_opt_ms = 0.0  # `iters_per_frame` steps on non-keyframe timesteps
        self.frame_opt_count = 0
        self._test_renders: tuple = (None, {})  # (state, renders) of `evaluate_test`
        self.jit_maps_peak = 0  # largest memory-mapping count seen (`jit_memory`)
        self.jit_maps_now: int | None = None  # at the current timestep's start (pre-clear)
        self.jit_cache_clears: list[dict] = []
        self._train_since_kf = 0
        self._seen = 0
        self._mapping_prewarmed = False  # `_prewarm_mapping` queued its compiles

    # ------------------------------------------------------------------ helpers

    def is_test(self, t: int) -> bool:
        c = self.config
        return c.test_every > 0 and t % c.test_every == c.test_offset % c.test_every

    @property
    def num_keyframes(self) -> int:
        return 0 if self.state is None else int(self.state.num_keyframes)

    @property
    def num_gaussians(self) -> int:
        return 0 if self.state is None else int(jnp.sum(self.state.optim.alive))

    @property
    def bootstrapped(self) -> bool:
        return self.state is not None

    def _gt_central(self, t: int) -> np.ndarray:
        traj = self.gt.trajectories[self.names[self.rig.central]]
        if t >= len(traj):
            raise PipelineError(f"timestep {t}: no ground-truth pose in {self.gt.root}")
        wfc = traj.matrices()[t]
        return np.asarray(jaxlie.SE3.from_matrix(jnp.asarray(np.linalg.inv(wfc),
                                                             jnp.float32)).wxyz_xyz)

    # ------------------------------------------------------------------ setup

    def _initial_optim(self, rig: Rig) -> opt.OptimState:
        c = self.config
        k = len(self.names)
        optim_cfg = dataclasses.replace(
            c.optim, scene_scale=float(self.scene_scale),
            prune_max_radius=c.prune_max_radius_frac * self.width)
        g = Gaussians.empty(c.gaussian_capacity, c.sh_degree)
        return opt.init_state(g, c.keyframe_capacity, (k, self.height, self.width),
                              jnp.asarray(rig.cam_from_central), jnp.asarray(rig.intrinsics),
                              rig.central, optim_cfg)

    def _placeholder_rig(self) -> Rig:
        """A rig of the right shapes (identity transforms, focal = width) for compiling
        ahead of the bootstrap."""
        k = len(self.names)
        intr = np.tile(np.float32([[self.width, self.width, self.width / 2,
                                    self.height / 2]]), (k, 1))
        rel = np.tile(np.float32([[1, 0, 0, 0, 0, 0, 0]]), (k, 1))
        return Rig(self.names, 0, intr, rel)

    def _init_state(self, rig: Rig) -> None:
        c = self.config
        if not c.align_cameras:  # the "w/o camera align" ablation (see PipelineConfig)
            ident = np.tile(np.float32([[1, 0, 0, 0, 0, 0, 0]]), (len(rig.names), 1))
            rig = dataclasses.replace(rig, cam_from_central=ident)
        optim = self._initial_optim(rig)
        s = sch.frequency_scheduler(c.scheduler)
        self.state = ReconState(
            optim=optim, sched=s.init(c.keyframe_capacity),
            key=jax.random.PRNGKey(c.seed),
            kf_timestep=jnp.full((c.keyframe_capacity,), -1, jnp.int32),
            num_keyframes=jnp.zeros((), jnp.int32), timestep=jnp.asarray(-1, jnp.int32),
            peak_gaussians=jnp.zeros((), jnp.int32))
        self.rig = rig
        # compile keyframe 0's mapping steps and every LOD level's training step in the
        # background while the first keyframes compute (a level is otherwise compiled
        # only when the scheduler first reaches it); in track mode they were queued
        # before the bootstrap and this does nothing (no second trace of the depth step)
        self._prewarm_mapping(self.state.optim)

    def close(self) -> None:
        """Stop compiling ahead (waits for a compile in flight); the pipeline stays usable."""
        if self.steps.prewarm is not None:
            self.steps.prewarm.close()

    def _setup_gt(self, first_frames: list) -> None:
        """Oracle rig from ground truth: intrinsics, cam_from_central at t0."""
        import json
        import os

        names = self.names
        central = 0
        rig_json = os.path.join(self.gt.root, "rig.json")
        if os.path.isfile(rig_json):
            with open(rig_json) as f:
                meta = json.load(f)
            cname = meta.get("central_camera")
            if cname in names:
                central = names.index(cname)
        intr = np.stack([np.asarray(self.gt.intrinsics[n], np.float32) for n in names])
        t0 = first_frames[0].index
        wfc = [self.gt.trajectories[n].matrices()[t0] for n in names]
        rel = []
        for k in range(len(names)):
            r = np.linalg.inv(wfc[k]) @ wfc[central]
            rel.append(np.asarray(jaxlie.SE3.from_matrix(jnp.asarray(r, jnp.float32)).wxyz_xyz))
        rel = np.stack(rel)
        rel[central] = [1, 0, 0, 0, 0, 0, 0]
        pos = self.gt.trajectories[names[central]].positions
        n0 = min(len(pos), t0 + self.config.bootstrap.n_init)
        steps = np.linalg.norm(np.diff(pos[t0:n0], axis=0), axis=1)
        self.scene_scale = float(max(steps.mean(), 1e-6) / 0.1) if steps.size else 1.0
        self._init_state(Rig(names, central, intr, rel))

    def _setup_track(self, frames: list, last_try: bool = False) -> bool:
        """Bootstrap on the buffered frames; False when it needs more frames (the reason
        in ``bootstrap_message``). With ``last_try`` the focal-length determinacy gate
        (``max_focal_std``) is ``last_try_focal_factor`` times looser, and a bootstrap
        that passes only with the looser gate warns."""
        from jaxrig import bootstrap as bs

        images = [[f.images[k] for f in frames] for k in range(len(self.names))]
        # the bootstrap reads its first n_init frames: here, the whole (grown) window
        cfg = dataclasses.replace(self.config.bootstrap, n_init=len(frames))
        gate = getattr(cfg, "max_focal_std", None)
        if last_try and gate is not None:
            f = self.config.last_try_focal_factor
            cfg = dataclasses.replace(cfg, max_focal_std=None if f is None else gate * f)
        res = self.tracker.bootstrap(images, cfg, self.names)
        if res.status == bs.Status.NEED_MORE_FRAMES:
            self.bootstrap_message = res.message
            return False
        if last_try and gate is not None:
            std = res.diagnostics.get("focal_std_rel", ())
            loose = [f"{self.names[k]} {100 * std[k]:.2f} %"
                     for k in bs.undetermined_cameras(res, self.names, gate)]
            if loose:
                warnings.warn(f"bootstrap after {len(frames)} timesteps with focal lengths "
                              f"less determined than max_focal_std = {100 * gate:.2f} % "
                              f"({', '.join(loose)}; too little rotation or overlap so far)",
                              stacklevel=2)
        st = res.state
        k = len(self.names)
        focal = np.asarray(st.rig.focal, np.float32)
        intr = np.stack([[focal[i], focal[i], self.width / 2, self.height / 2] for i in range(k)]
                        ).astype(np.float32)
        rel = np.asarray(st.rig.cam_from_central.wxyz_xyz, np.float32)
        central = int(st.rig.central)
        # depth range from the bootstrap points seen by each camera
        pts = np.asarray(st.points, np.float64)
        cfw = np.asarray(st.central_from_world.wxyz_xyz)
        zs = []
        for i in range(k):
            for row in cfw:
                m = np.asarray(_se3_mat(rel[i])) @ np.asarray(_se3_mat(row))
                z = pts @ m[:3, :3].T[:, 2] + m[2, 3]
                zs.append(z[np.asarray(st.point_cams[i])])
        try:
            lo, hi = depth_mod.depth_range_from_sparse(np.concatenate(zs),
                                                       widen=self.config.depth.widen)
            self.depth_range = (lo, hi)
        except ValueError:
            pass
        self.scene_scale = 1.0  # the bootstrap's gauge: mean step 0.1
        self._init_state(Rig(self.names, central, intr, rel, res.tree))
        from jaxrig import tracking

        tcfg = self.config.track if self.config.track is not None else tracking.TrackConfig()
        self.track_config = tcfg
        self.track = self.tracker.init_tracking(res, images, tcfg, self.names)
        for j, f in enumerate(frames):
            self.trajectory[f.index] = [float(x) for x in cfw[j]]
        self._boot_result = res
        return True

    # ------------------------------------------------------------------ stepping

    def step(self, frame) -> list[StepOutput]:
        """Consume one `RigFrame`; returns what happened to each timestep it released
        (several at once when the bootstrap completes)."""
        t = int(frame.index)
        self._test_renders = (None, {})  # the state moves on: release the held-out renders
        self._relieve_jit_memory(t)
        self._seen += 1
        self.timestamps[t] = [float(x) for x in frame.timestamps]
        if self.is_test(t):
            self.test_images[t] = [np.asarray(im) for im in frame.images]
        if not self.bootstrapped:
            if (self._seen == 1 and self.config.pose_source == "track"
                    and self.steps.prewarm is not None):
                self._prewarm_mapping(self._initial_optim(self._placeholder_rig()))
            self._pending.append(frame)
            need = self.config.bootstrap.n_init
            if self.config.pose_source == "gt":
                self._setup_gt(self._pending)
            else:
                # A growing window, as `jaxrig.bootstrap.bootstrap_growing`: try at
                # n_init frames, then every n_init/2 more while the bootstrap asks for
                # more (no parallax yet, focal length undetermined), at most 3 n_init
                # frames (older ones slide out).
                n, more = len(self._pending), max(need // 2, 1)
                if n < need or (n - need) % more != 0:
                    return [StepOutput(t, "bootstrap")]
                # At the largest window, accept a loosely determined focal length rather
                # than wait forever (a live rig may never move more than this).
                if not self._try_bootstrap(last_try=n >= 3 * need):
                    if n >= 3 * need:
                        self._pending = self._pending[-(3 * need - more):]
                    return [StepOutput(t, "bootstrap")]
            pending, self._pending = self._pending, []
            outs = []
            for f in pending:
                outs.append(self._map_timestep(f, bootstrap=self.config.pose_source == "track"))
            return outs
        return [self._map_timestep(frame)]

    def _relieve_jit_memory(self, t: int) -> None:
        """Between timesteps (no jitted call in flight): `jit_memory.relieve`, recorded
        in ``jit_cache_clears``; ``jit_maps_peak`` keeps the largest count seen."""
        count = self.jit_maps_now = jit_memory.map_count()  # 2.7 ms at 3k mappings
        if count is None:
            return
        self.jit_maps_peak = max(self.jit_maps_peak, count)
        info = jit_memory.relieve(self.config.jit_map_fraction, count=count,
                                  before_clear=self.steps.before_cache_clear)
        if info is not None:
            info["timestep"] = t
            self.jit_cache_clears.append(info)
            warnings.warn(
                f"timestep {t}: {info['maps_before']} memory mappings, over "
                f"{self.config.jit_map_fraction:g} of vm.max_map_count={info['limit']}: "
                f"dropped JAX's compiled executables ({info['maps_after']} mappings now); "
                "those still needed load again from the compilation cache",
                RuntimeWarning, stacklevel=2)

    def _pose(self, frame, bootstrap: bool):
        """``(pose [7] or None, is_keyframe, tracker ms, new tracking state)``; no side
        effects (the caller commits)."""
        t = int(frame.index)
        if self.config.pose_source == "gt":
            pose = self._gt_central(t)
            n = self._train_since_kf + (0 if self.is_test(t) else 1)
            is_kf = (n - 1) % max(self.config.keyframe_every, 1) == 0
            return pose, is_kf, {}, None
        if bootstrap:
            return np.asarray(self.trajectory[t], np.float32), True, {}, self.track
        # tracking updates its host state in place: work on a copy, committed at the end
        track, out = self.tracker.track(copy.deepcopy(self.track), frame.images, t,
                                        self.track_config)
        if out.lost:
            return None, False, dict(out.ms), track
        pose = np.asarray(jaxlie.SE3.from_matrix(jnp.asarray(out.central_from_world,
                                                             jnp.float32)).wxyz_xyz)
        return pose, bool(out.is_keyframe), dict(out.ms), track

    def _map_timestep(self, frame, bootstrap: bool = False) -> StepOutput:
        """Process one timestep; all host bookkeeping is committed at the end, so an
        interruption (Ctrl-C) leaves the pipeline at the previous timestep."""
        t = int(frame.index)
        t0 = time.perf_counter()
        pose, is_kf, track_ms, track = self._pose(frame, bootstrap)
        ms = {"features_tracking": 1e3 * (time.perf_counter() - t0)}
        state, phase, row = self.state, "frame", {}
        if pose is not None and not np.all(np.isfinite(pose)):
            pose = None  # never let a non-finite pose reach a jitted step
        if pose is None:
            phase = "lost"
        elif self.is_test(t):
            phase = "test"
        elif is_kf:
            phase = "keyframe"
            state, kf_ms, metrics = self._keyframe(self.state, frame, pose)
            ms.update(kf_ms)
            row = {"timestep": t, "keyframe": int(state.num_keyframes) - 1, **metrics,
                   "jit_maps": self.jit_maps_now, "ms": round(sum(ms.values()), 1),
                   **{f"ms_{k}": round(v, 1) for k, v in ms.items()}}
            if track_ms:
                row["track_ms"] = {k: round(float(v), 2) for k, v in track_ms.items()}
        elif self.config.iters_per_frame > 0 and int(state.num_keyframes) > 0:
            state, frame_ms = self._frame_optimize(state)
            ms["frame_optimization"] = frame_ms
        # ---- commit
        if self.config.pose_source == "track":
            self.track = track
        if self.config.pose_source == "gt" and not self.is_test(t):
            self._train_since_kf += 1
        if pose is not None:
            self.trajectory[t] = [float(x) for x in pose]
        if phase == "test":
            self.test_timesteps.append(t)
        if "frame_optimization" in ms:
            self.frame_opt_ms += ms["frame_optimization"]
            self.frame_opt_count += 1
        if phase == "keyframe":
            for s_ in STAGES:
                self.stage_ms[s_] += ms.get(s_, 0.0)
            self.keyframe_ms.append(sum(ms.values()))
            self.log.append(row)
        self.state = dataclasses.replace(state, timestep=jnp.asarray(t, jnp.int32))
        return StepOutput(t, phase, pose, ms, row)

    # ------------------------------------------------------------------ keyframe

    def _grow_keyframes(self, state: ReconState) -> ReconState:
        c_old = state.keyframe_capacity
        c = 2 * c_old

        def pad(x, fill=0):
            widths = ((0, c - c_old),) + ((0, 0),) * (x.ndim - 1)
            return jnp.pad(x, widths, constant_values=fill)

        o = state.optim
        kf = o.keyframes
        ident = jnp.tile(jnp.array([1.0, 0, 0, 0, 0, 0, 0], jnp.float32)[None], (c - c_old, 1))
        kf = dataclasses.replace(
            kf, images=pad(kf.images), valid=pad(kf.valid, False),
            central_from_world=jnp.concatenate([kf.central_from_world, ident]),
            depths=None if kf.depths is None else pad(kf.depths, jnp.inf))
        params = dict(o.params)
        params["central_delta"] = pad(params["central_delta"])
        ex = jnp.concatenate([jnp.eye(3), jnp.zeros((3, 1))], axis=1).astype(jnp.float32)
        params["exposure"] = jnp.concatenate(
            [params["exposure"], jnp.tile(ex[None, None], (c - c_old, kf.num_cameras, 1, 1))])
        adam, rest = o.opt_state[0], o.opt_state[1:]
        grow_keys = ("central_delta", "exposure")
        mu = {k: pad(v) if k in grow_keys else v for k, v in adam.mu.items()}
        nu = {k: pad(v) if k in grow_keys else v for k, v in adam.nu.items()}
        opt_state = (adam._replace(mu=mu, nu=nu), *rest)
        optim = dataclasses.replace(o, params=params, keyframes=kf, opt_state=opt_state,
                                    keyframe_steps=pad(o.keyframe_steps))
        sc = state.sched
        sched = sch.SchedulerState(
            gt_x=jnp.concatenate([sc.gt_x, jnp.ones((c - c_old,) + sc.gt_x.shape[1:])]),
            r=pad(sc.r), r_prime=pad(sc.r_prime), level=pad(sc.level), steps=pad(sc.steps),
            valid=pad(sc.valid, False))
        return dataclasses.replace(state, optim=optim, sched=sched,
                                   kf_timestep=pad(state.kf_timestep, -1))

    def _gt_depth(self, index: int) -> OracleDepth:
        """``depth.source="gt"``: every camera's ground-truth depth at frame ``index``
        (finite and positive: valid, confidence 1; sky: unmeasured)."""
        d = np.stack([self.gt.depth(n, index) for n in self.names]).astype(np.float32)
        valid = np.isfinite(d) & (d > 0)
        return OracleDepth(depth=jnp.asarray(np.where(valid, d, 0.0)),
                          confidence=jnp.asarray(valid.astype(np.float32)),
                          valid=jnp.asarray(valid))

    def _ensure_free(self, g: Gaussians, need: int) -> Gaussians:
        free = g.capacity - int(jnp.sum(g.alive))
        if free >= need:
            return g
        target = sampling.next_capacity(g.capacity - free + need, minimum=g.capacity)
        target = min(target, max(self.config.max_gaussians, g.capacity))
        return sampling.grow(g, target) if target > g.capacity else g

    def _keyframe(self, state: ReconState, frame, pose: np.ndarray):
        c = self.config
        st = self.steps
        ms = {}
        if int(state.num_keyframes) >= state.keyframe_capacity:
            state = self._grow_keyframes(state)
        slot = int(state.num_keyframes)
        images_u8 = np.stack([np.asarray(im) for im in frame.images])
        optim = opt.add_keyframe(state.optim, slot, images_u8, pose)

        # ---- depth (plane sweep against the previous keyframes and the other cameras)
        t0 = time.perf_counter()
        kf = optim.keyframes
        dargs = self._depth_args(optim, slot, images_u8)
        images, cams = dargs[0], dargs[2]
        hi = self.depth_range[1]
        if c.depth.source == "gt":
            dres = self._gt_depth(int(frame.index))
        else:
            self._await_compile(("depth",))
            dres = st.depth(*dargs)
        jax.block_until_ready(dres.depth)
        ms["depth"] = 1e3 * (time.perf_counter() - t0)
        _debug("depth", ms)

        # ---- insertion + merging against the current render, then the fill
        t0 = time.perf_counter()
        renders, alpha = st.render_kf(optim, jnp.asarray(slot, jnp.int32))
        g = optim.gaussians()
        k = images.shape[0]
        g = self._ensure_free(g, k * c.insert.max_samples)
        self._await_compile(("insert",))
        # The stochastic draw's key depends on the seed and the slot only, so that a
        # resumed run inserts what an uninterrupted one does.
        ikey = jax.random.fold_in(jax.random.PRNGKey(c.seed), slot)
        g, cnt = st.insert(g, images, cams, kf.intrinsics, renders, dres.depth,
                           dres.confidence, dres.valid, key=ikey)
        n_fill = 0
        if c.depth.fill_stride > 0 and slot > 0:  # keyframe 0 has no temporal stereo
            s_ = c.depth.fill_stride
            g = self._ensure_free(g, k * len(range(s_ // 2, self.height, s_))
                                  * len(range(s_ // 2, self.width, s_)))
            sky = jnp.float32(c.depth.sky_factor * hi)
            self._await_compile(("fill",))
            g, nf = st.fill(g, images, cams, kf.intrinsics, alpha, dres.depth, dres.valid, sky)
            n_fill = int(nf)
        optim = opt.set_gaussians(optim, g)
        inserted = int(jnp.sum(cnt.inserted))
        ms["insertion"] = 1e3 * (time.perf_counter() - t0)
        _debug("insertion", ms)

        # ---- scheduler registration and optimisation
        t0 = time.perf_counter()
        sched = st.sched_add(state.sched, slot, st.gt_x(images))
        jax.block_until_ready(sched.r)
        sched_ms = 1e3 * (time.perf_counter() - t0)
        t0 = time.perf_counter()
        optim, sched, key, m, levels = self._optimize(optim, sched, state.key,
                                                      c.iters_per_keyframe)
        ms["optimization"] = 1e3 * (time.perf_counter() - t0)
        gn_ms = None
        if c.pose_gn is not None and c.optim.optimize_poses:
            t0 = time.perf_counter()
            optim = self._refine_poses(optim, slot)
            gn_ms = 1e3 * (time.perf_counter() - t0)
            ms["optimization"] += gn_ms  # a part of the optimisation stage
        ms["scheduling"] = sched_ms
        alive = int(jnp.sum(optim.alive))
        state = dataclasses.replace(
            state, optim=optim, sched=sched, key=key,
            kf_timestep=state.kf_timestep.at[slot].set(int(frame.index)),
            num_keyframes=jnp.asarray(slot + 1, jnp.int32),
            peak_gaussians=jnp.maximum(state.peak_gaussians, alive).astype(jnp.int32))
        buckets = self._bucket_state()
        metrics = {"gaussians": alive, "inserted": inserted, "filled": n_fill,
                   "merged": int(jnp.sum(cnt.merged)),
                   "depth_valid": round(float(jnp.mean(dres.valid)), 4),
                   "psnr_last_step": round(float(m["psnr"]), 3) if m else None,
                   "overflow": int(m["overflow"]) if m else 0,
                   "capacity": int(optim.alive.shape[0]),
                   "level_last": levels[-1] if levels else None,
                   "pose_gn_ms": None if gn_ms is None else round(gn_ms, 1),
                   # (tile, Gaussian) buckets per LOD level after this keyframe: a change
                   # is one more compile of the training step
                   "pair_capacity": buckets["pairs"],
                   "visible_capacity": buckets["visible"]}
        return state, ms, metrics

    def _refine_poses(self, optim, slot: int):
        """`PipelineConfig.pose_gn` on keyframe ``slot`` and ``pose_gn_extra`` earlier ones
        (full resolution; the training step's pair buckets, grown in place)."""
        from jaxrig import pose_gn

        c = self.config
        slots = pose_gn.refinement_slots(slot, c.pose_gn_extra,
                                         np.random.default_rng([c.seed, slot]))
        gn = pose_gn.init_gn_state(optim.keyframes.num_cameras)  # unused with rel=False
        level = len(c.optim.lod_factors) - 1
        for s_ in slots:
            optim, gn, _ = pose_gn.refine_pose(optim, gn, s_, level, c.pose_gn,
                                               self.steps.train.capacities,
                                               self.steps.train.visible,
                                               self.steps.train.headroom)
        return optim

    def _await_compile(self, key) -> None:
        """Wait for a compile `_prewarm_mapping` queued under ``key`` (none: return)."""
        if self.steps.prewarm is not None:
            self.steps.prewarm.wait(key)

    def _depth_args(self, optim, slot: int, images_u8) -> tuple:
        """`Steps.depth`'s arguments for keyframe ``slot`` (already in ``optim``) whose
        images are ``images_u8 [K, H, W, 3]``: its camera poses, the previous
        ``prev_keyframes`` keyframes (padded with slot 0, marked invalid) and the sweep
        range."""
        kf = optim.keyframes
        cams = jax.vmap(_se3_mat)(opt.camera_poses(optim.params, kf, slot))
        p = self.config.depth.prev_keyframes
        prev_slots = [max(slot - 1 - j, 0) for j in range(p)]
        prev_valid = jnp.asarray([slot - 1 - j >= 0 for j in range(p)])
        prev_imgs = jnp.stack([kf.images[s_] for s_ in prev_slots]).astype(jnp.float32) / 255.0
        prev_cams = jnp.stack([jax.vmap(_se3_mat)(opt.camera_poses(optim.params, kf, s_))
                               for s_ in prev_slots])
        images = jnp.asarray(images_u8, jnp.float32) / 255.0
        lo, hi = self.depth_range
        return (images, kf.intrinsics, cams, prev_imgs, prev_cams, prev_valid,
                jnp.float32(lo), jnp.float32(hi))

    def _prewarm_mapping(self, optim: opt.OptimState) -> None:
        """Queue the compiles of keyframe 0's mapping steps (depth, keyframe render,
        insertion, fill, the training step at every LOD level) on the background
        compiler. Called with a placeholder state before the bootstrap (track mode):
        their shapes and static settings follow from the config and the image size
        alone (the central camera is a traced index, the bootstrap's gauge scale is 1),
        so they compile on the idle core while the bootstrap runs on this one. Values do
        not matter; the executables are the ones the stream then runs.

        Measured on the default run at cold caches, two runs in the same machine state
        (scene generation 22.4 / 22.6 s): 7:21 with this against 7:56 with only the
        training levels queued after the bootstrap (CPU 740 against 783 s); the
        bootstrap slows 39 -> 81 s, keyframe 0 goes 54 -> 3 s."""
        st = self.steps
        pre = st.prewarm
        if pre is None or self._mapping_prewarmed:
            return
        self._mapping_prewarmed = True
        for lvl in range(len(self.config.optim.lod_factors)):
            st.train.prewarm_level(optim, lvl)
        full = len(self.config.optim.lod_factors) - 1
        if full in st.render_kf.capacities:
            st.render_kf.prewarm_bucket(optim, full, st.render_kf.capacities[full])
        k = len(self.names)
        zeros = functools.partial(jax.tree.map, lambda a: jnp.zeros(a.shape, a.dtype))
        dargs = self._depth_args(optim, 0, np.zeros((k, self.height, self.width, 3), np.uint8))
        images, intr, cams = dargs[:3]
        dres = zeros(jax.eval_shape(st.depth, *dargs))
        g = optim.gaussians()
        rgb = jnp.zeros((k, self.height, self.width, 3), jnp.float32)
        alpha = jnp.zeros((k, self.height, self.width), jnp.float32)
        sky = jnp.float32(1.0)
        if self.config.depth.source != "gt":
            pre.submit(("depth",), lambda: st.depth.lower(*dargs).compile())
        pre.submit(("insert",), lambda: st.insert.lower(
            g, images, cams, intr, rgb, dres.depth, dres.confidence, dres.valid,
            key=jax.random.PRNGKey(0)).compile())
        pre.submit(("fill",), lambda: st.fill.lower(
            g, images, cams, intr, alpha, dres.depth, dres.valid, sky).compile())

    def _optimize(self, optim, sched, key, n: int):
        """``n`` scheduled training steps: ``(optim, sched, key, last metrics, levels)``."""
        st = self.steps
        m, levels = {}, []
        for _ in range(n):
            key, kslot, lvl = st.sample(sched, key)
            lvl = int(lvl)
            levels.append(lvl)
            optim, sched, m = st.train(optim, sched, kslot, lvl)
        if m:
            jax.block_until_ready(m["loss"])
        return optim, sched, key, m, levels

    def _frame_optimize(self, state: ReconState) -> tuple[ReconState, float]:
        """`PipelineConfig.iters_per_frame` steps on a training non-keyframe timestep."""
        t0 = time.perf_counter()
        optim, sched, key, _, _ = self._optimize(state.optim, state.sched, state.key,
                                                 self.config.iters_per_frame)
        state = dataclasses.replace(state, optim=optim, sched=sched, key=key)
        return state, 1e3 * (time.perf_counter() - t0)

    # ------------------------------------------------------------------ results

    def end_of_stream(self) -> list[StepOutput]:
        """Tell the pipeline the stream has ended: a bootstrap still waiting for more
        frames makes one last try on what it holds (focal gate loosened, see
        `_setup_track`) and maps those timesteps. Returns their outputs (``[]`` when
        there is nothing to do). Call before `finish_bootstrap_or_raise`."""
        need = self.config.bootstrap.n_init
        if (self.bootstrapped or self.config.pose_source != "track"
                or len(self._pending) < need or not self._try_bootstrap(last_try=True)):
            return []
        window, self._pending = self._pending, []
        return [self._map_timestep(f, bootstrap=True) for f in window]

    def _try_bootstrap(self, last_try: bool) -> bool:
        """Bootstrap on the newest ``3 n_init`` pending frames (timed into
        ``bootstrap_ms``); on success the pending frames are exactly that window."""
        window = self._pending[-3 * self.config.bootstrap.n_init:]
        t0 = time.perf_counter()
        ok = self._setup_track(window, last_try=last_try)
        self.bootstrap_ms += 1e3 * (time.perf_counter() - t0)
        if ok:
            self._pending = window
        return ok

    def finish_bootstrap_or_raise(self) -> None:
        """At the end of the stream: raise if no reconstruction could start."""
        if self._seen == 0:
            raise PipelineError("the stream is empty: no rig timestep was read")
        if not self.bootstrapped:
            need = self.config.bootstrap.n_init
            if self._seen >= need and self.bootstrap_message:
                raise StreamEndedDuringBootstrap(
                    f"the stream ended during the bootstrap after {self._seen} timestep(s): "
                    f"its last try could not calibrate the rig: {self.bootstrap_message}")
            raise StreamEndedDuringBootstrap(
                f"the stream ended during the bootstrap after {self._seen} timestep(s); "
                f"the bootstrap needs at least {need} (bootstrap.n_init) timesteps with "
                f"camera motion")
        if self.num_keyframes == 0:
            raise PipelineError(
                f"no keyframe after {self._seen} timestep(s) (all held out or lost)")

    def refine(self, num_steps: int) -> None:
        """Optional offline refinement over all keyframes (after the stream): keyframes
        drawn uniformly, full resolution, rates decaying to ``refine_lr_final`` of the
        configured ones (`jaxrig.optimize.refine_schedule`)."""
        if num_steps <= 0 or self.state is None:
            return
        st = self.steps
        key = jax.random.fold_in(self.state.key, 7)
        n = self.num_keyframes
        slots = np.asarray(jax.random.randint(key, (num_steps,), 0, n))
        optim, sched = self.state.optim, self.state.sched
        lvl = len(self.config.optim.lod_factors) - 1
        lr_schedule = opt.refine_schedule(num_steps, self.config.refine_lr_final)
        for i, s_ in enumerate(slots):
            optim, sched, _ = st.train(optim, sched, jnp.asarray(s_, jnp.int32), lvl,
                                       jnp.asarray(lr_schedule(i), jnp.float32))
        self.state = dataclasses.replace(self.state, optim=optim, sched=sched)

    def central_poses(self) -> dict[int, np.ndarray]:
        """``{t: central_from_world [7]}``: optimised for keyframes, tracked / GT otherwise."""
        out = {t: np.asarray(p, np.float32) for t, p in self.trajectory.items()}
        if self.state is not None:
            kp = np.asarray(keyframe_central_poses(self.state))
            ts = np.asarray(self.state.kf_timestep)
            for s_ in range(self.num_keyframes):
                out[int(ts[s_])] = kp[s_]
        return dict(sorted(out.items()))

    def camera_poses(self) -> dict[int, np.ndarray]:
        """``{t: cam_from_world [K, 7]}`` for every timestep with a pose."""
        rel = _current_rel(self.state.optim)
        return {t: np.asarray(_compose(rel, jnp.asarray(p))) for t, p in
                self.central_poses().items()}

    def render_timestep(self, t: int) -> np.ndarray:
        """Render the K cameras at timestep ``t``'s pose: ``[K, H, W, 3]`` float in [0, 1]."""
        if t not in self.trajectory:
            raise PipelineError(f"timestep {t} has no pose")
        poses = self.camera_poses_at(t)
        return np.asarray(self.steps.views(self.state.gaussians(), jnp.asarray(poses),
                                           self.state.optim.keyframes.intrinsics))

    def camera_poses_at(self, t: int) -> np.ndarray:
        """``cam_from_world [K, 7]`` of timestep ``t`` (optimised for keyframes)."""
        central = self.central_poses()[t]
        return np.asarray(_compose(_current_rel(self.state.optim), jnp.asarray(central)))

    def evaluate_test(self, pose_align_steps: int = 0) -> list[dict]:
        """`evaluate_views` on the held-out timesteps seen so far.

        ``pose_align_steps > 0``: each row also holds the metrics after the timestep's
        central pose is aligned to its own images (`jaxrig.heldout`), that many steps.
        """
        frames, ts = [], []
        for t in self.test_timesteps:
            if t in self.test_images and t in self.trajectory:
                frames.append((self.test_images[t], np.asarray(self.trajectory[t], np.float32)))
                ts.append(t)
        refiner = None
        if pose_align_steps > 0:
            from jaxrig.heldout import HeldOutPoseRefiner

            w, h = self.state.optim.keyframes.image_size
            refiner = HeldOutPoseRefiner(w, h, pose_align_steps,
                                         background=jnp.asarray(self.config.optim.background),
                                         antialiased=self.config.optim.antialiased)
        renders: list = []
        rows = evaluate_views(self.state, frames, lambda g, p, i: self.steps.views(g, p, i),
                              pose_refiner=refiner, renders=renders)
        for r in rows:
            r["timestep"] = ts[r["frame"]]
        self._test_renders = (self.state, dict(zip(ts, renders, strict=True)))
        return rows

    def test_renders(self) -> dict[int, np.ndarray]:
        """``{t: uint8 [K, H, W, 3]}``: the held-out renders of the last `evaluate_test`,
        if the state has not changed since (else empty)."""
        state, renders = self._test_renders
        return renders if state is self.state else {}

    # ------------------------------------------------------------------ host state

    def host_state(self) -> dict:
        """JSON-able bookkeeping (saved next to the state in a checkpoint)."""
        return {
            "trajectory": {str(t): v for t, v in self.trajectory.items()},
            "timestamps": {str(t): v for t, v in self.timestamps.items()},
            "test_timesteps": list(self.test_timesteps),
            "log": self.log,
            "stage_ms": self.stage_ms,
            "keyframe_ms": self.keyframe_ms,
            "depth_range": list(self.depth_range),
            "scene_scale": self.scene_scale,
            "train_since_kf": self._train_since_kf,
            "seen": self._seen,
            "bootstrap_ms": self.bootstrap_ms,
            "frame_opt_ms": self.frame_opt_ms,
            "frame_opt_count": self.frame_opt_count,
            "rig": None if self.rig is None else {
                "names": list(self.rig.names), "central": self.rig.central,
                "intrinsics": self.rig.intrinsics.tolist(),
                "cam_from_central": self.rig.cam_from_central.tolist(),
                "tree": tree_json(self.rig.tree)},
            "shapes": None if self.state is None else {
                "gaussians": self.state.gaussian_capacity,
                "keyframes": self.state.keyframe_capacity,
                "sh_degree": self.state.gaussians().sh_degree},
            "buckets": self._bucket_state(),
        }

    def _bucket_state(self) -> dict:
        """The training step's per-level (tile, Gaussian) pair and visible buckets."""
        tr = self.steps.train
        return {"pairs": {str(k): int(v) for k, v in sorted(tr.capacities.items())},
                "visible": None if tr.visible is None else {
                    str(k): int(v) for k, v in sorted(tr.visible.items())}}

    def _load_buckets(self, buckets: dict | None) -> None:
        """Grow the training buckets to those saved (they only ever grow): a resumed run
        then steps with the buckets the uninterrupted run had, rather than re-growing
        from the config's start (redone steps, compiles of buckets it has outgrown,
        and XLA reductions of a different length). The dicts are updated in place, as
        the keyframe render shares the pair buckets."""
        if not buckets:
            return
        tr = self.steps.train
        for saved, live in ((buckets.get("pairs"), tr.capacities),
                            (buckets.get("visible"), tr.visible)):
            if saved is None or live is None:
                continue
            for k, v in saved.items():
                live[int(k)] = max(live.get(int(k), 0), int(v))

    def load_host_state(self, host: dict) -> None:
        self.trajectory = {int(t): v for t, v in host["trajectory"].items()}
        self.timestamps = {int(t): v for t, v in host["timestamps"].items()}
        self.test_timesteps = list(host["test_timesteps"])
        self.log = list(host["log"])
        self.stage_ms = dict(host["stage_ms"])
        self.keyframe_ms = list(host["keyframe_ms"])
        self.depth_range = tuple(host["depth_range"])
        self.scene_scale = float(host["scene_scale"])
        self._train_since_kf = int(host["train_since_kf"])
        self._seen = int(host["seen"])
        self.bootstrap_ms = float(host.get("bootstrap_ms", 0.0))
        self.frame_opt_ms = float(host.get("frame_opt_ms", 0.0))
        self.frame_opt_count = int(host.get("frame_opt_count", 0))
        self._load_buckets(host.get("buckets"))
        r = host["rig"]
        self.rig = Rig(tuple(r["names"]), int(r["central"]), np.asarray(r["intrinsics"],
                       np.float32), np.asarray(r["cam_from_central"], np.float32), r["tree"])

    def template_state(self, host: dict) -> ReconState:
        """A `ReconState` with the shapes recorded in ``host`` (to restore into)."""
        self.load_host_state(host)
        c = self.config
        shapes = host["shapes"]
        cfg = dataclasses.replace(c, gaussian_capacity=int(shapes["gaussians"]),
                                  keyframe_capacity=int(shapes["keyframes"]))
        saved, self.config = self.config, cfg
        try:
            self._init_state(self.rig)
        finally:
            self.config = saved
        return self.state

    def skip(self, frame) -> None:
        """Re-read a frame already consumed before a resume (keeps held-out images)."""
        t = int(frame.index)
        if self.is_test(t) and t in self.trajectory:
            self.test_images[t] = [np.asarray(im) for im in frame.images]


def _debug(*args) -> None:
    import os
    import sys

    if os.environ.get("JAXRIG_DEBUG"):
        print("[pipeline]", *args, file=sys.stderr, flush=True)


def tree_json(tree) -> Any:
    """The bootstrap's camera tree as JSON-able data (``None``, a dict or a list pass
    through; a `jaxrig.rig.CameraTree` becomes a dict of its fields, tuples as lists)."""
    if tree is None or isinstance(tree, dict | list):
        return tree
    if dataclasses.is_dataclass(tree):
        return {k: (list(v) if isinstance(v, tuple) else v)
                for k, v in dataclasses.asdict(tree).items()}
    raise TypeError(f"camera tree of type {type(tree).__name__} is not JSON-able")


def _bootstrap(images, config, names):
    from jaxrig import bootstrap as bs

    return bs.bootstrap(images, config, names)


def _init_tracking(result, images, config, names):
    from jaxrig import tracking

    return tracking.init_tracking(result, images, config, names)


def _track_timestep(track_state, images, t, config):
    from jaxrig import tracking

    return tracking.track_timestep(track_state, list(images), t, config)


@dataclasses.dataclass(frozen=True)
class Tracker:
    """Where a ``pose_source="track"`` `Pipeline` gets its poses: three host callables,
    by default the real method's. Pass another to the `Pipeline` (``tracker=``) to wrap,
    record or replay them (`jaxrig.evaluation.pose_stream`) without patching modules.

    Attributes:
      bootstrap: ``(images [K][n] uint8 arrays, BootstrapConfig, names) ->
        BootstrapResult`` (`jaxrig.bootstrap.bootstrap`).
      init_tracking: ``(BootstrapResult, images, TrackConfig, names) -> state``
        (`jaxrig.tracking.init_tracking`).
      track: ``(state, images [K], t, TrackConfig) -> (state, TrackOutput)``
        (`jaxrig.tracking.track_timestep`; the pipeline passes a copy of its state and
        keeps the returned one only when the timestep is committed).
    """

    bootstrap: Callable = _bootstrap
    init_tracking: Callable = _init_tracking
    track: Callable = _track_timestep


def run_stream(pipeline: Pipeline, frames: Iterable, on_step: Callable | None = None) -> None:
    """Feed every frame to ``pipeline.step`` (``on_step(outputs)`` after each)."""
    for frame in frames:
        outs = pipeline.step(frame)
        if on_step is not None:
            on_step(outs)
    outs = pipeline.end_of_stream()
    if outs and on_step is not None:
        on_step(outs)
    pipeline.finish_bootstrap_or_raise()
