"""Joint photometric optimisation of Gaussians and rig cameras (paper Sec. 3.3).

One pure step, ``optimize_step(state, batch) -> (state, metrics)``, jitted by the caller
(``jax.jit(optimize_step)``, or `JitStep`, which keeps the unchanged keyframe buffer out
of the compiled outputs instead of copying it every step; everything static lives in
pytree *static fields*, so a plain ``jax.jit`` recompiles only when a static size
changes: Gaussian capacity, keyframe capacity, LOD level, SH degree).

**What one step does.** It renders the K cameras of one keyframe (``batch.keyframe``)
at the LOD level ``batch.level`` (the ground truth box-downsampled by
``config.lod_factors[level]``, intrinsics scaled by ``1 / n``), evaluates
``(1 − λ)·L1 + λ·D-SSIM`` (λ = 0.2, D-SSIM = ``1 − mean(ssim_map)``, the map of
`jaxrig.metrics.ssim_map` over the whole image) plus an optional depth term, takes one
Adam step with per-group learning rates on every live Gaussian and on the camera
parameters, and prunes at a configured cadence.

**Camera parameters** (all SE(3) tangents, jaxlie order: translation first):

* ``central_delta [C, 6]``: per keyframe slot, left delta on the central camera's
  pose: ``central_from_world = exp(δ_t) · central_from_world⁰_t``.
* ``rel_delta [K, 6]``: per camera, shared over all timesteps, left delta on the
  relative transform: ``cam_from_central_k = exp(ρ_k) · cam_from_central⁰_k``.
  The central camera's row is held at zero (its gradient is masked).
* Camera k of keyframe t is ``cam_from_world = cam_from_central_k · central_from_world_t``.
  Non-central cameras have **no** per-timestep pose parameter at all.

**SH detached for the camera update** (the stop-gradient split, one loss evaluation).
View-dependent colour depends on the camera centre through the view direction. Before
rendering, each camera's colours are *baked*: ``c_i = max(eval_sh(sh_i, d_i) + 0.5, 0)``
with ``d_i = normalise(μ_i − stop_gradient(camera centre))``, written as degree-0 SH
(``(c_i − 0.5) / C0``), and rendered with the (differentiable) camera pose. So

* the Gaussians' gradients (SH included) are exactly those of the plain loss (the
  forward image is the same; the view direction does not depend on any Gaussian
  parameter except ``μ``, which keeps its path through ``d_i``);
* the camera gradients flow only through geometry (projection of means and
  covariances), never through SH evaluation — the same as evaluating the loss twice,
  once for the Gaussians and once with the SH term frozen for the cameras, at the
  cost of one render. With SH degree 0 nothing is view-dependent and no baking is done.

**Exposure** (``config.exposure``): an affine colour transform per keyframe camera,
``rgb' = A rgb + b`` (``exposure [C, K, 3, 4] = [A | b]``, identity at start).

**Optimiser**: Adam (``eps = 1e-15``) followed by a per-leaf learning rate (the same
as ``optax.multi_transform`` over groups, in one Adam state so slots can be reset).
Groups: means, log-scales, quaternions, opacity logits, SH DC, SH rest, central pose
translation / rotation, relative translation / rotation, exposure.

**Pruning**: every ``prune_every`` steps a Gaussian dies when its opacity is below
``prune_min_opacity`` or its screen radius in this step's cameras (in full-resolution
pixels) exceeds ``prune_max_radius``.

**Rendering cost**: the K cameras are rendered as one pool of work
(`jaxrig.render.render_rig`); the per-camera (tile, Gaussian) capacity sets the size
of the binning sort, so callers should pass a tight ``Batch.max_intersections``
per LOD level — `capacity_step` manages that on the host (power-of-two buckets, a
step that overflows is redone with a larger one, so every step is exact).

**Buffers**: keyframe images are stored at full resolution as uint8 in a
fixed-capacity `KeyframeBuffer` ``[C, K, H, W, 3]`` with a ``valid`` mask; Gaussians
are the capacity-padded `Gaussians` (power-of-two buckets from `jaxrig.sampling`).

Frames: OpenCV camera axes; poses stored as jaxlie ``wxyz_xyz`` ``[7]`` arrays.
Nothing is jitted here.
"""

from __future__ import annotations

import dataclasses
import functools
from collections.abc import Callable

import equinox as eqx
import jax
import jax.numpy as jnp
import jaxlie
import numpy as np
import optax
from jax import Array

from jaxrig.gaussians import Gaussians, eval_sh
from jaxrig.metrics import gaussian_kernel_1d
from jaxrig.render import count_intersections, project_gaussians, render_rig, visible_bucket
from jaxrig.scheduler import downsample, spectral_mass

__all__ = [
    "Batch",
    "JitStep",
    "KeyframeBuffer",
    "OptimConfig",
    "OptimState",
    "add_keyframe",
    "camera_poses",
    "capacity_step",
    "dssim",
    "init_state",
    "intersection_bucket",
    "keyframe_intersections",
    "keyframe_visible",
    "make_optimizer",
    "optimize_step",
    "photometric_loss",
    "refine",
    "refine_schedule",
    "render_keyframe",
    "render_views",
    "set_gaussians",
]

_C0 = 0.28209479177387814
GAUSSIAN_KEYS = ("means", "log_scales", "quats", "opacity_logits", "sh_dc", "sh_rest")


@dataclasses.dataclass(frozen=True)
class OptimConfig:
    """Static optimisation settings (hashable; stored as a static field of the state).

    Learning rates default to the peer's (NOTES.md): position 5e-5, DC 5e-3, SH rest
    2.5e-4, opacity 0.1, scale 0.01, rotation 2e-3, pose 1e-4, exposure 5e-4. Lengths
    are in scene units: ``lr_means`` and the pose translation lrs are multiplied by
    ``scene_scale`` (the peer normalises its scenes so the mean keyframe step is 0.1).
    """

    lambda_dssim: float = 0.2
    depth_weight: float = 0.0
    """Weight of the depth term ``mean |z − z_gt| / z_gt`` (needs buffer depths)."""
    lod_factors: tuple[int, ...] = (4, 2, 1)
    """Downsampling factor per LOD level, coarsest first, the last must be 1."""
    scene_scale: float = 1.0
    lr_means: float = 5e-5
    lr_log_scales: float = 0.01
    lr_quats: float = 2e-3
    lr_opacity: float = 0.1
    lr_sh_dc: float = 5e-3
    lr_sh_rest: float = 2.5e-4
    lr_pose_trans: float = 1e-4
    lr_pose_rot: float = 1e-4
    lr_rel_trans: float = 1e-4
    lr_rel_rot: float = 1e-4
    lr_exposure: float = 5e-4
    pose_lr_tau: float = 0.0
    """> 0: keyframe slot ``s``'s central-pose rates are multiplied by ``1 / (1 + n_s /
    tau)``, ``n_s`` the steps it has had (`OptimState.keyframe_steps`), so each pose
    settles instead of random-walking under Adam's unit-size steps (0: constant)."""
    rel_lr_tau: float = 0.0
    """> 0: the ``cam_from_central`` rates are multiplied by ``1 / (1 + step / tau)``
    (``OptimState.step``; every step trains them). 0: constant."""
    optimize_poses: bool = True
    """False: central poses and relative transforms are fixed (known-pose fit)."""
    exposure: bool = False
    """Optimise the per-keyframe-camera affine exposure."""
    prune_every: int = 0
    """Prune every this many steps (0 = never)."""
    prune_min_opacity: float = 0.005
    prune_max_radius: float = 0.0
    """Screen radius in full-res pixels above which a Gaussian is pruned (0 = off)."""
    background: tuple[float, float, float] = (0.0, 0.0, 0.0)
    antialiased: bool = False
    tile_size: int = 8
    """Rasterizer tile side (8: fewer wasted pixel evaluations than 16 on CPU)."""
    max_intersections: int | None = None
    """Static (tile, Gaussian) capacity per camera at full resolution (None: render's
    default); coarser levels use it divided by n²."""


class KeyframeBuffer(eqx.Module):
    """Capacity-padded keyframes of a K-camera rig (capacity C, image size H×W).

    ``images [C, K, H, W, 3] uint8`` full-resolution ground truth;
    ``central_from_world [C, 7]`` initial central poses (jaxlie wxyz_xyz, OpenCV axes);
    ``cam_from_central [K, 7]`` initial relative transforms (identity for the central
    camera); ``intrinsics [K, 4]`` full-resolution ``(fx, fy, cx, cy)``;
    ``depths [C, K, H, W] float32`` optional depth targets (camera z, inf/NaN = none);
    ``valid [C] bool``; ``central [] int32`` the central camera index (traced, not
    static: the compiled step does not depend on which camera the bootstrap picks, so
    it can be compiled before the bootstrap has finished).
    """

    images: Array
    central_from_world: Array
    cam_from_central: Array
    intrinsics: Array
    depths: Array | None
    valid: Array
    central: Array

    @property
    def capacity(self) -> int:
        return int(self.images.shape[0])

    @property
    def num_cameras(self) -> int:
        return int(self.images.shape[1])

    @property
    def image_size(self) -> tuple[int, int]:
        """``(width, height)`` at full resolution."""
        return int(self.images.shape[3]), int(self.images.shape[2])


class OptimState(eqx.Module):
    """Everything the step reads and writes.

    ``params``: dict of trainable arrays — Gaussian fields ``means [N, 3]``,
    ``log_scales [N, 3]``, ``quats [N, 4]``, ``opacity_logits [N]``, ``sh_dc [N, 1, 3]``,
    ``sh_rest [N, (d+1)²−1, 3]`` (world frame) and camera fields ``central_delta [C, 6]``,
    ``rel_delta [K, 6]``, ``exposure [C, K, 3, 4]``; ``alive [N] bool``; ``opt_state``
    (optax); ``keyframes`` (`KeyframeBuffer`); ``step [] int32``; ``keyframe_steps [C]
    int32`` the steps each keyframe slot has had since `add_keyframe` wrote it (for
    `OptimConfig.pose_lr_tau`); ``config`` (static).
    """

    params: dict
    alive: Array
    opt_state: optax.OptState
    keyframes: KeyframeBuffer
    step: Array
    keyframe_steps: Array
    config: OptimConfig = eqx.field(static=True)

    def gaussians(self) -> Gaussians:
        """The current `Gaussians` (capacity N)."""
        return _gaussians(self.params, self.alive)


class Batch(eqx.Module):
    """One step's work: keyframe slot ``keyframe [] int32`` at LOD ``level`` (static).

    ``max_intersections`` (static, optional): the per-camera (tile, Gaussian) capacity
    of this step's renders at this level. It sets the size of the binning sort, so a
    tight value matters for speed; pick it with `intersection_bucket` from the
    ``num_intersections`` metric of an earlier step at the same level (a
    power-of-two bucket keeps recompiles to a handful). ``None``: the config's
    ``max_intersections / n²``, else `jaxrig.render`'s default (``16 N``, slow for
    large capacities). Overflow is never silent: see the ``overflow`` metric.
    """

    keyframe: Array
    level: int = eqx.field(static=True)
    max_intersections: int | None = eqx.field(static=True, default=None)
    max_visible: int | None = eqx.field(static=True, default=None)
    """Static per-camera capacity of visible Gaussians (`jaxrig.render.render_rig`'s
    ``max_visible``; None: all N slots). Pick it with `jaxrig.render.visible_bucket` from
    the ``num_visible`` metric; overflow is the ``visible_overflow`` metric."""
    lr_scale: Array | None = None
    """Optional ``[] float32`` multiplier of every learning rate for this step (traced:
    a schedule over steps does not recompile; `refine` decays it). None: 1."""


def intersection_bucket(num_intersections, headroom: float = 1.25, minimum: int = 4096) -> int:
    """Power-of-two (tile, Gaussian) capacity ``>= headroom × num_intersections``.

    ``num_intersections``: a count (e.g. the ``num_intersections`` metric of
    `optimize_step`, or `jaxrig.render.count_intersections`), host int or array.
    """
    need = max(int(np.ceil(float(np.max(np.asarray(num_intersections))) * headroom)), minimum)
    return 1 << (need - 1).bit_length()


def _gaussians(params: dict, alive: Array) -> Gaussians:
    return Gaussians(
        means=params["means"],
        log_scales=params["log_scales"],
        quats=params["quats"],
        opacity_logits=params["opacity_logits"],
        sh=jnp.concatenate([params["sh_dc"], params["sh_rest"]], axis=1),
        alive=alive,
    )


_B1, _B2, _EPS = 0.9, 0.999, 1e-15  # make_optimizer's scale_by_adam


def _learning_rates(config: OptimConfig, params: dict) -> dict:
    s = config.scene_scale
    move = 1.0 if config.optimize_poses else 0.0

    def tr(lr_t, lr_r):
        return move * jnp.array([lr_t * s] * 3 + [lr_r] * 3, jnp.float32)

    return {
        "means": config.lr_means * s,
        "log_scales": config.lr_log_scales,
        "quats": config.lr_quats,
        "opacity_logits": config.lr_opacity,
        "sh_dc": config.lr_sh_dc,
        "sh_rest": config.lr_sh_rest,
        "central_delta": tr(config.lr_pose_trans, config.lr_pose_rot),
        "rel_delta": tr(config.lr_rel_trans, config.lr_rel_rot),
        "exposure": config.lr_exposure if config.exposure else 0.0,
    }


def make_optimizer(config: OptimConfig) -> optax.GradientTransformation:
    """Adam + per-leaf learning rates (see the module docstring).

    The per-group rates are applied by an optax transformation after
    ``optax.scale_by_adam``; a rate can be an array broadcast on the last axis (the
    pose tangents use ``[6]``: translation, rotation).
    """

    def init_fn(params):
        del params
        return optax.EmptyState()

    def update_fn(updates, state, params=None):
        lrs = _learning_rates(config, updates)
        out = {}
        for k, u in updates.items():
            lr = jnp.asarray(lrs[k], jnp.float32)
            lr = lr.reshape((1,) * (u.ndim - lr.ndim) + lr.shape) if u.ndim else lr
            out[k] = -lr * u
        return out, state

    return optax.chain(
        optax.scale_by_adam(b1=_B1, b2=_B2, eps=_EPS),
        optax.GradientTransformation(init_fn, update_fn),
    )


def _identity7(n: int) -> Array:
    return jnp.tile(jnp.array([1.0, 0, 0, 0, 0, 0, 0], jnp.float32)[None, :], (n, 1))


def init_state(
    gaussians: Gaussians,
    keyframe_capacity: int,
    images_shape: tuple[int, int, int],
    cam_from_central: Array,
    intrinsics: Array,
    central: int,
    config: OptimConfig = OptimConfig(),
    with_depths: bool = False,
) -> OptimState:
    """A fresh state with an empty keyframe buffer.

    Args:
      gaussians: initial capacity-padded Gaussians.
      keyframe_capacity: C keyframe slots.
      images_shape: ``(K, H, W)`` rig size and full image size.
      cam_from_central: ``[K, 7]`` (jaxlie wxyz_xyz) or ``[K, 4, 4]`` initial relative
        transforms; the central camera's must be the identity.
      intrinsics: ``[K, 4]`` full-resolution intrinsics.
      central: central camera index.
      with_depths: allocate ``depths [C, K, H, W]`` for the depth term.
    """
    k, h, w = images_shape
    if config.lod_factors[-1] != 1:
        raise ValueError(f"OptimConfig.lod_factors must end with 1, got {config.lod_factors}")
    c = int(keyframe_capacity)
    rel = jnp.asarray(cam_from_central, jnp.float32)
    if rel.shape == (k, 4, 4):
        rel = jax.vmap(lambda m: jaxlie.SE3.from_matrix(m).wxyz_xyz)(rel)
    if rel.shape != (k, 7):
        raise ValueError(f"cam_from_central must be [K, 7] or [K, 4, 4], got {rel.shape}")
    kf = KeyframeBuffer(
        images=jnp.zeros((c, k, h, w, 3), jnp.uint8),
        central_from_world=_identity7(c),
        cam_from_central=rel,
        intrinsics=jnp.asarray(intrinsics, jnp.float32),
        depths=jnp.full((c, k, h, w), jnp.inf, jnp.float32) if with_depths else None,
        valid=jnp.zeros((c,), bool),
        central=jnp.asarray(int(central), jnp.int32),
    )
    g = gaussians
    ex = jnp.concatenate([jnp.eye(3), jnp.zeros((3, 1))], axis=1).astype(jnp.float32)
    params = {
        "means": g.means,
        "log_scales": g.log_scales,
        "quats": g.quats,
        "opacity_logits": g.opacity_logits,
        "sh_dc": g.sh[:, :1],
        "sh_rest": g.sh[:, 1:],
        "central_delta": jnp.zeros((c, 6), jnp.float32),
        "rel_delta": jnp.zeros((k, 6), jnp.float32),
        "exposure": jnp.tile(ex[None, None], (c, k, 1, 1)),
    }
    opt_state = make_optimizer(config).init(params)
    return OptimState(params, g.alive, opt_state, kf, jnp.zeros((), jnp.int32),
                      jnp.zeros((c,), jnp.int32), config)


def add_keyframe(
    state: OptimState,
    slot,
    images: Array,
    central_from_world: Array,
    depths: Array | None = None,
) -> OptimState:
    """Write keyframe ``slot``: ``images [K, H, W, 3]`` (uint8, or float in [0, 1]),
    ``central_from_world [7]`` (wxyz_xyz) or ``[4, 4]``, optional ``depths [K, H, W]``.

    Its pose delta, exposure and their Adam moments are reset.
    """
    kf = state.keyframes
    img = jnp.asarray(images)
    if img.dtype != jnp.uint8:
        img = jnp.clip(jnp.round(img * 255.0), 0, 255).astype(jnp.uint8)
    pose = jnp.asarray(central_from_world, jnp.float32)
    if pose.shape == (4, 4):
        pose = jaxlie.SE3.from_matrix(pose).wxyz_xyz
    dep = kf.depths
    if dep is not None and depths is not None:
        dep = dep.at[slot].set(jnp.asarray(depths, jnp.float32))
    kf = dataclasses.replace(
        kf,
        images=kf.images.at[slot].set(img),
        central_from_world=kf.central_from_world.at[slot].set(pose),
        depths=dep,
        valid=kf.valid.at[slot].set(True),
    )
    p = dict(state.params)
    p["central_delta"] = p["central_delta"].at[slot].set(0.0)
    ex = jnp.concatenate([jnp.eye(3), jnp.zeros((3, 1))], axis=1).astype(jnp.float32)
    p["exposure"] = p["exposure"].at[slot].set(jnp.broadcast_to(ex, p["exposure"].shape[1:]))
    opt_state = _reset_moments(state.opt_state, {"central_delta": slot, "exposure": slot})
    return dataclasses.replace(state, params=p, keyframes=kf, opt_state=opt_state,
                               keyframe_steps=state.keyframe_steps.at[slot].set(0))


def _map_adam(opt_state, fn):
    """Apply ``fn(key, leaf)`` to the Adam moments (``mu``, ``nu``) of each param key."""
    adam, rest = opt_state[0], opt_state[1:]
    mu = {k: fn(k, v) for k, v in adam.mu.items()}
    nu = {k: fn(k, v) for k, v in adam.nu.items()}
    return (adam._replace(mu=mu, nu=nu), *rest)


def _reset_moments(opt_state, where: dict):
    """Zero the Adam moments of ``params[key][index]`` for ``key, index in where``."""

    def fn(k, v):
        if k not in where:
            return v
        idx = where[k]
        if isinstance(idx, Array) and idx.dtype == jnp.bool_:
            m = idx.reshape(idx.shape + (1,) * (v.ndim - idx.ndim))
            return jnp.where(m, 0.0, v)
        return v.at[idx].set(0.0)

    return _map_adam(opt_state, fn)


def set_gaussians(state: OptimState, gaussians: Gaussians, reset: Array | None = None):
    """Replace the Gaussians (e.g. after insertion), possibly with a larger capacity.

    Adam moments of slots in ``reset [N] bool`` (default: slots whose alive flag or
    mean changed) are zeroed; on growth, old moments are kept and new slots start at 0.
    """
    n_old = state.alive.shape[0]
    g = gaussians
    n = g.capacity
    if n < n_old:
        raise ValueError(f"set_gaussians: capacity cannot shrink ({n_old} -> {n})")
    if reset is None:
        old_means = jnp.pad(state.params["means"], ((0, n - n_old), (0, 0)))
        old_alive = jnp.pad(state.alive, (0, n - n_old))
        reset = (old_alive != g.alive) | jnp.any(old_means != g.means, axis=-1)
    p = dict(state.params)
    p.update(
        means=g.means, log_scales=g.log_scales, quats=g.quats,
        opacity_logits=g.opacity_logits, sh_dc=g.sh[:, :1], sh_rest=g.sh[:, 1:],
    )

    def grow(k, v):
        if k in GAUSSIAN_KEYS and v.shape[0] != n:
            return jnp.pad(v, ((0, n - v.shape[0]),) + ((0, 0),) * (v.ndim - 1))
        return v

    opt_state = _map_adam(state.opt_state, grow)
    opt_state = _reset_moments(opt_state, {k: reset for k in GAUSSIAN_KEYS})
    return dataclasses.replace(state, params=p, alive=g.alive, opt_state=opt_state)


# ---------------------------------------------------------------------------- cameras


def camera_poses(params: dict, keyframes: KeyframeBuffer, slot) -> Array:
    """``cam_from_world [K, 7]`` (wxyz_xyz) of keyframe ``slot`` with the current deltas.

    ``cam_k = exp(ρ_k) · cam_from_central⁰_k · exp(δ_t) · central_from_world⁰_t``.
    """
    central = jaxlie.SE3.exp(params["central_delta"][slot]) @ jaxlie.SE3(
        keyframes.central_from_world[slot]
    )
    rel = params["rel_delta"]
    k = rel.shape[0]
    is_central = (jnp.arange(k) == keyframes.central)[:, None]
    rel = jnp.where(is_central, 0.0, rel)  # the central camera has no relative delta

    def one(c7, d):
        return (jaxlie.SE3.exp(d) @ jaxlie.SE3(c7) @ central).wxyz_xyz

    return jax.vmap(one)(keyframes.cam_from_central, rel)


def _camera_centre(pose7: Array) -> Array:
    t = jaxlie.SE3(pose7)
    return t.inverse().translation()


def _bake_sh(g: Gaussians, pose7: Array) -> Array:
    """Degree-0 SH ``[N, 1, 3]`` reproducing this camera's view-dependent colours, with
    the camera centre behind a stop_gradient (see the module docstring)."""
    campos = jax.lax.stop_gradient(_camera_centre(pose7))
    alive = g.alive[:, None]
    means = jnp.where(alive, g.means, 0.0)
    sh = jnp.where(g.alive[:, None, None], g.sh, 0.0)
    d = means - campos[None, :]
    n2 = jnp.sum(d * d, axis=-1, keepdims=True)
    d = d / jnp.sqrt(jnp.where(n2 > 0, n2, 1.0))
    rgb = jnp.maximum(eval_sh(sh, d) + 0.5, 0.0)
    return ((rgb - 0.5) / _C0)[:, None, :]


def render_keyframe(
    params: dict,
    alive: Array,
    keyframes: KeyframeBuffer,
    slot,
    level: int,
    config: OptimConfig,
    max_intersections: int | None = None,
    max_visible: int | None = None,
):
    """Render keyframe ``slot``'s K cameras at LOD ``level`` (camera grads SH-detached).

    All K cameras are composited together (`jaxrig.render.render_rig`, one pool of
    work). ``max_intersections``: per-camera capacity at this level (see `Batch`).

    Returns ``(rgb [K, h, w, 3] with exposure applied, RenderResult with leading [K])``,
    ``h, w = H // n, W // n`` for ``n = config.lod_factors[level]``.
    """
    poses = camera_poses(params, keyframes, slot)
    return render_views(params, alive, keyframes, slot, level, config, poses, None, poses,
                        max_intersections, max_visible)


def render_views(
    params: dict,
    alive: Array,
    keyframes: KeyframeBuffer,
    slot,
    level: int,
    config: OptimConfig,
    cam_from_world: Array,
    cam_index: Array | None,
    bake_poses: Array,
    max_intersections: int | None = None,
    max_visible: int | None = None,
):
    """Render ``V`` views of keyframe ``slot`` at LOD ``level`` in one pooled `render_rig`
    call: view ``v`` is camera ``cam_index[v]`` (its intrinsics and exposure) at pose
    ``cam_from_world[v] [7]``; ``cam_index=None``: the K cameras in order (no gathers).
    View-dependent colours are baked per camera at ``bake_poses [K, 7]`` (centres behind
    a stop_gradient, see the module docstring).
    `render_keyframe` is the K views at their current poses; `jaxrig.pose_gn` renders
    perturbed copies of them. Returns ``(rgb [V, h, w, 3], RenderResult [V])``.
    """
    n = int(config.lod_factors[level])
    w_full, h_full = keyframes.image_size
    w, h = w_full // n, h_full // n
    g = _gaussians(params, alive)

    def per_view(x):  # per-camera array -> per view
        return x if cam_index is None else x[cam_index]

    intr = per_view(keyframes.intrinsics) / n
    bg = jnp.asarray(config.background, jnp.float32)
    sizes = {"tile_size": config.tile_size}
    if max_intersections is not None:
        sizes["max_intersections"] = int(max_intersections)
    elif config.max_intersections is not None:
        sizes["max_intersections"] = max(int(config.max_intersections) // (n * n), 1024)
    if max_visible is not None:
        sizes["max_visible"] = int(max_visible)
    sh = None
    if g.sh_degree > 0:
        # Per camera in a Python loop (K is static): see `render_rig` on vmap.
        sh = per_view(jnp.stack([_bake_sh(g, bake_poses[k])
                                 for k in range(bake_poses.shape[0])]))  # [V, N, 1, 3]
        g = eqx.tree_at(lambda x: x.sh, g, g.sh[:, :1])
    res = render_rig(g, jaxlie.SE3(cam_from_world), intr, w, h, bg,
                     antialiased=config.antialiased, sh=sh, **sizes)
    rgb = res.rgb
    if config.exposure:
        ex = per_view(params["exposure"][slot])  # [V, 3, 4]
        rgb = jnp.einsum("vij,vyxj->vyxi", ex[:, :, :3], rgb) + ex[:, None, None, :, 3]
    return rgb, res


# ------------------------------------------------------------------------------- loss


_SSIM_TAPS = gaussian_kernel_1d(1.5)  # 11 taps, as scikit-image's SSIM


def _shifted_sum(xp: Array, taps, axis: int, n: int) -> Array:
    """``Σ_i taps[i] · xp[i : i + n]`` along ``axis`` (one fused loop)."""
    out = None
    for i, w in enumerate(taps):
        sl = [slice(None)] * xp.ndim
        sl[axis] = slice(i, i + n)
        term = jnp.asarray(w, xp.dtype) * xp[tuple(sl)]
        out = term if out is None else out + term
    return out


_SSIM_RADIUS = (len(_SSIM_TAPS) - 1) // 2


@functools.partial(jax.custom_vjp, nondiff_argnums=(1,))
def _blur_valid(xp: Array, axis: int) -> Array:
    """Correlation with the SSIM Gaussian along ``axis``, valid part only: ``xp`` is
    already padded by the window radius r on both sides, the result is 2r shorter.

    Hand-written VJP: autodiff of the 11 shifted slices gives 11 full-size pad-and-add
    fusions that XLA:CPU runs an order of magnitude slower than the forward. The taps
    are symmetric, so the adjoint is the same shifted sum over the cotangent
    zero-padded by 2r.
    """
    n = xp.shape[axis] - 2 * _SSIM_RADIUS
    return _shifted_sum(xp, _SSIM_TAPS, axis, n)


def _blur_valid_fwd(xp, axis):
    return _blur_valid(xp, axis), None


def _blur_valid_bwd(axis, _, ct):
    r = _SSIM_RADIUS
    pad = [(0, 0)] * ct.ndim
    pad[axis] = (2 * r, 2 * r)
    return (_shifted_sum(jnp.pad(ct, pad), _SSIM_TAPS, axis, ct.shape[axis] + 2 * r),)


_blur_valid.defvjp(_blur_valid_fwd, _blur_valid_bwd)


def _mean_hwc(x: Array) -> Array:
    """Mean over the last three axes (as one flat reduction)."""
    return jnp.mean(x.reshape(x.shape[:-3] + (-1,)), axis=-1)


def dssim(img_a: Array, img_b: Array) -> Array:
    """D-SSIM ``1 − mean(ssim_map)`` over ``[..., H, W, C]`` (whole map, no border crop).

    ``ssim_map`` is `jaxrig.metrics.ssim_map` (scikit-image's Gaussian-weighted SSIM,
    half-sample symmetric borders), computed with a hand-written VJP for the blur (see
    `_blur_valid`); ``H, W > 5`` (the window radius).
    """
    x = jnp.asarray(img_a, jnp.float32)
    y = jnp.asarray(img_b, jnp.float32)
    if x.shape != y.shape or x.ndim < 3:
        raise ValueError(f"dssim: need equal [..., H, W, C] shapes, got {x.shape}, {y.shape}")
    # Channels first, so that both blurs run along contiguous rows (with C = 3 as the
    # minor axis XLA:CPU's shifted sums do not vectorise). The two images are padded
    # once (reflection commutes with the pointwise moments), not the five moments
    # twice. The moments of ``x`` and ``y`` are blurred apart: when only ``x`` is
    # differentiated (a render against its ground truth) the backward blurs 3 moments.
    r = _SSIM_RADIUS
    pad = [(0, 0)] * (x.ndim - 3) + [(0, 0), (r, r), (r, r)]
    xp = jnp.pad(jnp.moveaxis(x, -1, -3), pad, mode="symmetric")  # [..., C, H + 2r, W + 2r]
    yp = jnp.pad(jnp.moveaxis(y, -1, -3), pad, mode="symmetric")

    def blur(m):
        return _blur_valid(_blur_valid(m, m.ndim - 1), m.ndim - 2)

    mx = blur(jnp.stack([xp, xp * xp, xp * yp]))  # [3, ..., C, H, W]
    my = blur(jnp.stack([yp, yp * yp]))
    ux, uy = mx[0], my[0]
    vx = mx[1] - ux * ux
    vy = my[1] - uy * uy
    vxy = mx[2] - ux * uy
    c1, c2 = 0.01**2, 0.03**2
    num = (2.0 * ux * uy + c1) * (2.0 * vxy + c2)
    den = (ux * ux + uy * uy + c1) * (vx + vy + c2)
    return 1.0 - _mean_hwc(num / den)


def photometric_loss(
    render_rgb: Array,
    gt: Array,
    lambda_dssim: float = 0.2,
) -> Array:
    """``(1 − λ)·L1 + λ·D-SSIM`` per image ``[..., H, W, 3] -> [...]``."""
    l1 = _mean_hwc(jnp.abs(render_rgb - gt))
    return (1.0 - lambda_dssim) * l1 + lambda_dssim * dssim(render_rgb, gt)


def _gt_at_level(keyframes: KeyframeBuffer, slot, n: int) -> Array:
    img = keyframes.images[slot].astype(jnp.float32) / 255.0
    return downsample(img, n)


def _loss(params, alive, keyframes, slot, level, config, max_intersections=None,
          max_visible=None):
    n = int(config.lod_factors[level])
    rgb, res = render_keyframe(params, alive, keyframes, slot, level, config, max_intersections,
                               max_visible)
    gt = _gt_at_level(keyframes, slot, n)
    per_cam = photometric_loss(rgb, gt, config.lambda_dssim)
    loss = jnp.mean(per_cam)
    if config.depth_weight > 0 and keyframes.depths is not None:
        dgt = keyframes.depths[slot][:, n // 2 :: n, n // 2 :: n][:, : rgb.shape[1], : rgb.shape[2]]
        ok = jnp.isfinite(dgt) & (dgt > 0) & (res.alpha > 0.5)
        dsafe = jnp.where(ok, dgt, 1.0)
        err = jnp.where(ok, jnp.abs(res.depth - dsafe) / dsafe, 0.0)
        loss = loss + config.depth_weight * jnp.sum(err) / jnp.maximum(jnp.sum(ok), 1)
    return loss, (rgb, gt, res)


def optimize_step(state: OptimState, batch: Batch) -> tuple[OptimState, dict]:
    """One joint Adam step on keyframe ``batch.keyframe`` at LOD ``batch.level``.

    Returns ``(state, metrics)`` with metrics ``loss``, ``psnr`` (mean over cameras, at
    this level), ``render_x [K]`` (spectral mass of the renders, for the scheduler),
    ``num_alive``, ``pruned``, ``overflow``, ``truncated_pixels`` (summed over cameras)
    and ``num_intersections`` (the most (tile, Gaussian) pairs of one camera: feed it
    to `intersection_bucket` for the next ``Batch.max_intersections`` at this level).
    """
    config = state.config
    kf = state.keyframes
    slot = batch.keyframe
    (loss, (rgb, gt, res)), grads = jax.value_and_grad(_loss, has_aux=True)(
        state.params, state.alive, kf, slot, batch.level, config, batch.max_intersections,
        batch.max_visible,
    )
    k = kf.num_cameras
    is_central = (jnp.arange(k) == kf.central)[:, None]
    grads = dict(grads)
    grads["rel_delta"] = jnp.where(is_central, 0.0, grads["rel_delta"])
    grads = jax.tree.map(lambda x: jnp.where(jnp.isfinite(x), x, 0.0), grads)
    opt = make_optimizer(config)
    updates, opt_state = opt.update(grads, state.opt_state, state.params)
    if batch.lr_scale is not None:  # the rates act after Adam: scaling them is this
        scale = jnp.asarray(batch.lr_scale, jnp.float32)
        updates = jax.tree.map(lambda u: scale * u, updates)
    if config.pose_lr_tau > 0:  # each keyframe's pose rate decays with its own steps
        seen = state.keyframe_steps.astype(jnp.float32)
        updates["central_delta"] = updates["central_delta"] * (
            1.0 / (1.0 + seen / config.pose_lr_tau))[:, None]
    if config.rel_lr_tau > 0:  # cam_from_central is trained by every step
        updates["rel_delta"] = updates["rel_delta"] / (
            1.0 + state.step.astype(jnp.float32) / config.rel_lr_tau)
    params = optax.apply_updates(state.params, updates)

    alive = state.alive
    pruned = jnp.zeros((), jnp.int32)
    if config.prune_every > 0:
        n = int(config.lod_factors[batch.level])
        do = (state.step + 1) % config.prune_every == 0
        bad = jax.nn.sigmoid(params["opacity_logits"]) < config.prune_min_opacity
        if config.prune_max_radius > 0:
            bad |= jnp.max(res.radius, axis=0) * n > config.prune_max_radius
        kill = do & alive & bad
        alive = alive & ~kill
        pruned = jnp.sum(kill).astype(jnp.int32)

    mse = _mean_hwc((jnp.clip(rgb, 0, 1) - gt) ** 2)
    metrics = {
        "loss": loss,
        "psnr": jnp.mean(-10.0 * jnp.log10(jnp.maximum(mse, 1e-12))),
        "render_x": spectral_mass(jax.lax.stop_gradient(rgb)),
        "num_alive": jnp.sum(alive).astype(jnp.int32),
        "pruned": pruned,
        "overflow": jnp.sum(res.overflow),
        "truncated_pixels": jnp.sum(res.truncated_pixels),
        "num_intersections": jnp.max(res.num_intersections),
        "num_visible": jnp.max(res.num_visible),
        "visible_overflow": jnp.sum(res.visible_overflow),
    }
    new = dataclasses.replace(
        state, params=params, alive=alive, opt_state=opt_state, step=state.step + 1,
        keyframe_steps=state.keyframe_steps.at[slot].add(1),
    )
    return new, metrics


class JitStep:
    """``jax.jit`` of a step ``(state, batch) -> (state, metrics)`` that leaves the
    state's `KeyframeBuffer` out of the compiled outputs.

    The step never changes the keyframes, but a jitted function that returns an input
    unchanged (not donated) still copies it into a fresh output buffer: the default
    run's ``images [64, 3, 240, 320, 3]`` uint8, 44 MB, on every step. Here the compiled
    function returns the state without its keyframes and the call puts the caller's
    buffer back (the same arrays: nothing is copied). Donating the state instead would
    invalidate the input that `capacity_step` redoes an overflowing step from.

    ``lower(state, batch)`` and ``_cache_size()`` are the jitted function's.
    """

    def __init__(self, step: Callable | None = None):
        self.step = optimize_step if step is None else step

        def without_keyframes(state, batch):
            new, metrics = self.step(state, batch)
            return dataclasses.replace(new, keyframes=None), metrics

        self._jit = jax.jit(without_keyframes)

    def __call__(self, state: OptimState, batch: Batch) -> tuple[OptimState, dict]:
        new, metrics = self._jit(state, batch)
        return dataclasses.replace(new, keyframes=state.keyframes), metrics

    def lower(self, state: OptimState, batch: Batch):
        return self._jit.lower(state, batch)

    def _cache_size(self) -> int:
        return int(self._jit._cache_size())


def _keyframe_views(state: OptimState, slot, level: int):
    """Gaussians, ``cam_from_world [K]`` (`jaxlie.SE3` list), intrinsics ``[K, 4]`` and
    image size of keyframe ``slot`` at LOD ``level``."""
    kf = state.keyframes
    n = int(state.config.lod_factors[level])
    w_full, h_full = kf.image_size
    poses = camera_poses(state.params, kf, slot)
    cams = [jaxlie.SE3(poses[k]) for k in range(kf.num_cameras)]
    return state.gaussians(), cams, kf.intrinsics / n, w_full // n, h_full // n


def keyframe_intersections(state: OptimState, slot, level: int) -> Array:
    """``[]`` int32: the most (tile, Gaussian) pairs one camera of keyframe ``slot`` needs
    at LOD ``level`` (projection only, no sort: cheap). Jit with ``level`` static."""
    config = state.config
    g, cams, intr, w, h = _keyframe_views(state, slot, level)
    counts = [count_intersections(g, cam, intr[k], w, h, antialiased=config.antialiased,
                                  tile_size=config.tile_size)
              for k, cam in enumerate(cams)]
    return jnp.max(jnp.stack(counts))


_count_jit = jax.jit(keyframe_intersections, static_argnums=2)


def keyframe_visible(state: OptimState, slot, level: int) -> Array:
    """``[]`` int32: the most visible Gaussians one camera of keyframe ``slot`` has at LOD
    ``level`` (projection only: the ``Batch.max_visible`` an exact step needs)."""
    g, cams, intr, w, h = _keyframe_views(state, slot, level)
    counts = [jnp.sum(project_gaussians(g, cam, intr[k], w, h, state.config.antialiased)[2])
              for k, cam in enumerate(cams)]
    return jnp.max(jnp.stack(counts)).astype(jnp.int32)


_visible_jit = jax.jit(keyframe_visible, static_argnums=2)


def capacity_step(
    step_fn, state: OptimState, keyframe, level: int, capacities: dict, headroom: float = 2.0,
    visible: dict | None = None, visible_headroom: float = 1.25,
    grow_together: float | None = None, lr_scale=None,
):
    """One exact step with a per-level (tile, Gaussian) capacity chosen on the host.

    ``capacities`` maps LOD level → ``Batch.max_intersections`` (a power-of-two bucket)
    and is updated in place. A level without an entry is sized by
    `keyframe_intersections`; when a step overflows its capacity, the bucket grows
    (`intersection_bucket` with ``headroom``) and the step is redone from the same
    input state, so every returned step rendered exactly. A generous headroom means
    fewer buckets, hence fewer compiles of ``step_fn`` (the caller's jitted
    `optimize_step`), at the price of a larger sort. Returns ``(state, metrics)``.

    ``visible`` (optional dict, level → ``Batch.max_visible``, updated in place) turns
    on the visible-Gaussian compaction of `jaxrig.render.render_rig` the same way: a
    level without an entry is sized by `keyframe_visible` (`jaxrig.render.visible_bucket`
    with ``visible_headroom``), and a step whose ``visible_overflow`` is non-zero is
    redone with a larger bucket. None: no compaction (every step sorts all N slots).

    ``grow_together`` (optional fraction, with ``visible``): when one of the two buckets
    grows, the other grows too if the step used more than this fraction of it, so that
    two growths due at about the same time make one new (pair, visible) bucket pair, one
    compile, rather than two in a row (a caller that compiles buckets ahead, as
    `jaxrig.pipeline.ExactTrain`, then has the pair it predicted). Results are unchanged:
    every step is exact whatever its buckets.

    ``lr_scale``: the step's `Batch.lr_scale` (None: the configured rates).
    """
    kf = jnp.asarray(keyframe, jnp.int32)
    if level not in capacities:
        capacities[level] = intersection_bucket(_count_jit(state, kf, level), headroom)
    if visible is not None and level not in visible:
        visible[level] = visible_bucket(_visible_jit(state, kf, level), visible_headroom)
    while True:
        cap = capacities[level]
        mv = None if visible is None else visible[level]
        new, metrics = step_fn(state, Batch(kf, level, cap, mv, lr_scale))
        need = int(metrics["num_intersections"])
        over = int(metrics["overflow"])
        v_over = 0
        if visible is not None:
            v_over = int(metrics["visible_overflow"])
            if v_over:  # the pair count is of the kept Gaussians only: size pairs again
                visible[level] = visible_bucket(int(metrics["num_visible"]), visible_headroom)
                if grow_together is not None and need > grow_together * cap:
                    capacities[level] = intersection_bucket(cap + 1, headroom)
                continue
        if over or need * headroom > 2 * cap:  # overflowed or close to it: grow
            capacities[level] = intersection_bucket(need, headroom)
            if (grow_together is not None and mv is not None
                    and int(metrics["num_visible"]) > grow_together * mv):
                visible[level] = visible_bucket(mv + 1, visible_headroom)
        if over == 0:
            return new, metrics


def refine_schedule(num_steps: int, final: float) -> Callable:
    """The learning-rate multiplier of an offline refinement of ``num_steps`` steps:
    ``final ** (i / num_steps)`` at step ``i`` (`optax.exponential_decay` from 1), so
    the rates end at ``final`` × the configured ones (1.0: constant rates)."""
    if not 0.0 < final <= 1.0:
        raise ValueError(f"refine_schedule: final must be in (0, 1], got {final}")
    return optax.exponential_decay(1.0, max(int(num_steps), 1), float(final))


def refine(
    step_fn,
    state: OptimState,
    num_steps: int,
    key: Array,
    level: int | None = None,
    capacities: dict | None = None,
    lr_schedule: Callable | None = None,
    start: int = 0,
):
    """Offline refinement after the stream: ``num_steps`` steps over all valid keyframes.

    Host loop; keyframes are drawn uniformly at LOD ``level`` (default: full resolution).
    ``step_fn`` is the caller's jitted `optimize_step`. With ``capacities`` (a dict,
    see `capacity_step`), intersection capacities are managed per level; without it
    every step uses the state's config. ``lr_schedule`` (an optax schedule, e.g.
    `refine_schedule`): step ``i`` of this call trains with its rates multiplied by
    ``lr_schedule(start + i)`` (``start`` lets a refinement run in several calls);
    None: constant rates. Returns ``(state, last metrics)``.
    """
    if level is None:
        level = len(state.config.lod_factors) - 1
    valid = np.flatnonzero(np.asarray(state.keyframes.valid))
    if valid.size == 0:
        raise ValueError("refine: the keyframe buffer is empty")
    slots = np.asarray(jax.random.choice(key, jnp.asarray(valid), (num_steps,)))
    metrics = {}
    for i, s in enumerate(slots):
        scale = None if lr_schedule is None else jnp.asarray(lr_schedule(start + i),
                                                             jnp.float32)
        if capacities is None:
            state, metrics = step_fn(state, Batch(jnp.asarray(s, jnp.int32), level,
                                                  lr_scale=scale))
        else:
            state, metrics = capacity_step(step_fn, state, s, level, capacities,
                                           lr_scale=scale)
    return state, metrics
