"""Gauss–Newton refinement of a keyframe's rig pose on the photometric residual.

Adam takes steps of about its learning rate whatever the gradient says, so a weakly
observed pose parameter (a keyframe's translation: 5 cm is ~1 px of parallax at 10 m)
random-walks at the rate instead of converging to the minimum. Here the same
photometric residual is minimised by damped Gauss–Newton (Levenberg–Marquardt) over the
keyframe's camera parameters, with the Gaussians held fixed: the step is sized by the
curvature, so it stops where the residual does.

**Parameters** (SE(3) tangents, jaxlie order: translation first, as in
`jaxrig.optimize`): ``x = [δ_t (6), ρ_k (6) for every non-central camera k]`` when
``GNConfig.rel`` is on, else ``x = δ_t``. ``δ_t`` is ``central_delta[slot]`` and ``ρ_k``
``rel_delta[k]``; camera k of the keyframe is ``exp(ρ_k) · cam_from_central⁰_k ·
exp(δ_t) · central_from_world⁰_t`` (`jaxrig.optimize.camera_poses`).

**Residual**: ``r = render(x) − I`` per pixel and colour channel of the K cameras at one
LOD level (the level's box-downsampled ground truth, exposure applied to the render),
weighted by Huber's ``w = min(1, k σ / |r|)`` with ``σ = 1.4826 MAD(r)`` at the current
``x`` (Huber ``k = 1.345``): occlusions and unmodelled pixels lose weight.

**Jacobian**: forward differences of the render, ``J_i = (render(x + h_i e_i) −
render(x)) / h_i`` (the rasterizer has a custom VJP, so forward-mode autodiff does not
reach through it; reverse mode would need one pass per pixel). ``h`` is
``GNConfig.rot_step`` radians for rotations and ``trans_step × scene_scale`` for
translations: small enough that the image moves by a fraction of a pixel, large enough
for float32. All the perturbed views are rendered together in one pooled
`jaxrig.render.render_rig` call: K views for ``x``, 6 K for ``δ``, and for each ``ρ_k``
6 views of camera k only (the other cameras do not depend on it).

**Step**: ``(JᵀWJ + λ diag(JᵀWJ) + λ_p P) Δ = −JᵀW r``, where ``P`` is an optional prior
information on ``ρ`` (shared by all keyframes: `GNState.rel_information`, the summed
``JᵀWJ`` blocks of ``ρ`` from earlier keyframes, times ``GNConfig.rel_prior``), so one
keyframe cannot drag the rig's relative transforms away from what the others saw. A
step is kept only if the robust cost falls (else λ grows ×10 and it is retried): the
host loop is `refine_pose`.

Frames: OpenCV camera axes. Shapes are static per (keyframe capacity, Gaussian
capacity, LOD level, pair and visible buckets): one compile each.
"""

from __future__ import annotations

import dataclasses
import functools

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jax import Array

from jaxrig.optimize import (
    Batch,
    OptimState,
    _gt_at_level,
    camera_poses,
    capacity_step,
    render_views,
)

__all__ = ["GNConfig", "GNState", "init_gn_state", "normal_equations", "refine_pose",
           "refinement_slots"]


@dataclasses.dataclass(frozen=True)
class GNConfig:
    """Static settings of the Gauss–Newton pose refinement."""

    iters: int = 3
    """Accepted-or-rejected LM iterations per call of `refine_pose`."""
    rel: bool = False
    """Also refine the non-central cameras' ``cam_from_central`` (``rel_delta``) jointly
    with the keyframe's pose. Off by default: on street/front3 with every keyframe's
    Gaussians inserted from its own perturbed cameras (`experiments.bench_optimize`'s pose
    figure) it made ``cam_from_central`` worse (centre error 5.0 -> 6.8 cm, against 4.0 cm
    with Adam moving it), since each camera's newest Gaussians agree with its current
    ``ρ`` and pull ``ρ`` along with every correction of ``δ``."""
    rot_step: float = 1e-3
    """Forward-difference step of rotations, radians."""
    trans_step: float = 1e-3
    """Forward-difference step of translations, in units of ``OptimConfig.scene_scale``."""
    damping: float = 1e-3
    """Initial Marquardt λ (relative to the diagonal of ``JᵀWJ``)."""
    huber: float = 1.345
    """Huber threshold in robust standard deviations of the residual."""
    rel_prior: float = 1.0
    """Weight of the accumulated information of earlier keyframes on ``ρ``."""
    max_rot: float = 0.02
    """Largest rotation of one step, radians (a trust region on top of the damping)."""
    max_trans: float = 0.2
    """Largest translation of one step, in units of ``scene_scale``."""


class GNState(eqx.Module):
    """``rel_information [K, 6, 6]``: summed ``JᵀWJ`` of each camera's ``ρ_k`` over the
    keyframes refined so far (the prior of the next refinement)."""

    rel_information: Array


def init_gn_state(num_cameras: int) -> GNState:
    return GNState(jnp.zeros((num_cameras, 6, 6), jnp.float32))


def _steps(config: GNConfig, scene_scale: float) -> Array:
    t = config.trans_step * scene_scale
    r = config.rot_step
    return jnp.array([t, t, t, r, r, r], jnp.float32)


@functools.partial(jax.jit, static_argnames=("config",))
def normal_equations(state: OptimState, batch: Batch, config: GNConfig):
    """Robust cost, ``JᵀWJ`` and ``JᵀWr`` of keyframe ``batch.keyframe`` at LOD
    ``batch.level``, rendered with the batch's per-view pair and visible-Gaussian
    capacities (`jaxrig.optimize.Batch`; ``lr_scale`` is not used).

    Parameters ordered ``[δ (6), ρ_0 (6), …, ρ_{K−1} (6)]`` (``6 + 6K``; the central
    camera's ``ρ`` rows are zero, as are all ``ρ`` rows without ``config.rel``).
    Returns ``((cost [], H [P, P], g [P]), metrics)`` with the render's ``overflow``,
    ``visible_overflow``, ``num_intersections`` and ``num_visible`` (most of one view),
    the metrics `jaxrig.optimize.capacity_step` sizes and redoes a step by.
    """
    kf = state.keyframes
    k = kf.num_cameras
    slot, level = batch.keyframe, batch.level
    n = int(state.config.lod_factors[level])
    h = _steps(config, state.config.scene_scale)
    cd0 = state.params["central_delta"][slot]
    free = (jnp.arange(k) != kf.central)[:, None]
    rd0 = jnp.where(free, state.params["rel_delta"], 0.0)
    eye = jnp.eye(6, dtype=jnp.float32) * h[None, :]
    cams = jnp.arange(k)
    # views: K base, 6K central-perturbed (camera-major), with rel 6K rel-perturbed (each
    # camera's own rho)
    cd = [jnp.broadcast_to(cd0, (k, 6)),
          jnp.broadcast_to(cd0, (k, 6, 6)).reshape(-1, 6) + jnp.tile(eye, (k, 1))]
    rd = [jnp.broadcast_to(rd0, (k, k, 6)), jnp.broadcast_to(rd0, (6 * k, k, 6))]
    idx = [cams, jnp.repeat(cams, 6)]
    if config.rel:
        rel_pert = jnp.zeros((k, 6, k, 6), jnp.float32)
        rel_pert = rel_pert.at[cams, :, cams, :].set(jnp.broadcast_to(eye, (k, 6, 6)))
        cd.append(jnp.broadcast_to(cd0, (6 * k, 6)))
        rd.append(rd0[None] + rel_pert.reshape(6 * k, k, 6))
        idx.append(jnp.repeat(cams, 6))

    def pose_of(c, r, i):
        p = {**state.params, "central_delta": state.params["central_delta"].at[slot].set(c),
             "rel_delta": r}
        return camera_poses(p, kf, slot)[i]

    idx = jnp.concatenate(idx)
    poses = jax.vmap(pose_of)(jnp.concatenate(cd), jnp.concatenate(rd), idx)  # [V, 7]
    # colours baked once per camera at its current pose: the differences see geometry only
    rgb, res = render_views(state.params, state.alive, kf, slot, level, state.config, poses,
                            idx, camera_poses(state.params, kf, slot),
                            batch.max_intersections, batch.max_visible)
    gt = _gt_at_level(kf, slot, n)  # [K, h, w, 3]
    base = rgb[:k]
    r = base - gt
    hs = h[None, :, None, None, None]
    shape = (k, 6, *gt.shape[1:])
    jc = (rgb[k:7 * k].reshape(shape) - base[:, None]) / hs

    sigma = 1.4826 * jnp.median(jnp.abs(r)) + 1e-6
    thr = config.huber * sigma
    a = jnp.abs(r)
    wgt = jnp.where(a <= thr, 1.0, thr / jnp.maximum(a, 1e-12))
    cost = jnp.sum(jnp.where(a <= thr, 0.5 * r * r, thr * (a - 0.5 * thr)))

    def dot(x, y):  # sum over cameras' pixels: [K, 6, ...] x [K, 6, ...] -> [K, 6, 6]
        return jnp.einsum("kahwc,kbhwc->kab", x * wgt[:, None], y)

    p = 6 + 6 * k
    hmat = jnp.zeros((p, p), jnp.float32).at[:6, :6].set(jnp.sum(dot(jc, jc), axis=0))
    grad = jnp.zeros((p,), jnp.float32).at[:6].set(
        jnp.einsum("kahwc,khwc->a", jc, wgt * r))
    if config.rel:
        jr = (rgb[7 * k:].reshape(shape) - base[:, None]) / hs
        jr = jnp.where(free[:, :, None, None, None], jr, 0.0)
        hcr = dot(jc, jr)  # [K, 6, 6]
        hrr = dot(jr, jr)  # [K, 6, 6]
        for i in range(k):
            s = slice(6 + 6 * i, 12 + 6 * i)
            hmat = hmat.at[:6, s].set(hcr[i]).at[s, :6].set(hcr[i].T).at[s, s].set(hrr[i])
        grad = grad.at[6:].set(jnp.einsum("kahwc,khwc->ka", jr, wgt * r).reshape(-1))
    metrics = {"overflow": jnp.sum(res.overflow),
               "visible_overflow": jnp.sum(res.visible_overflow),
               "num_intersections": jnp.max(res.num_intersections),
               "num_visible": jnp.max(res.num_visible)}
    return (cost, hmat, grad), metrics


def _normal_equations_exact(state: OptimState, slot: int, level: int, config: GNConfig,
                            capacities: dict, visible: dict | None, headroom: float):
    """`normal_equations` through `jaxrig.optimize.capacity_step`: the per-level pair
    bucket in ``capacities`` and (with ``visible``) the visible-Gaussian bucket, sized
    and grown in place by the training step's rule (pass its dicts to share them), and
    an evaluation that overflows is redone, so every evaluation is exact."""
    (c, h, g), _ = capacity_step(functools.partial(normal_equations, config=config), state,
                                 slot, level, capacities, headroom, visible=visible)
    return float(c), np.asarray(h, np.float64), np.asarray(g, np.float64)


def refinement_slots(slot: int, extra: int, rng: np.random.Generator) -> list[int]:
    """The keyframes to refine after keyframe ``slot``'s steps: ``slot`` and ``extra``
    distinct earlier slots drawn by ``rng`` (fewer when there are fewer)."""
    if slot == 0 or extra <= 0:
        return [slot]
    return [slot] + [int(x) for x in rng.choice(slot, size=min(extra, slot), replace=False)]


def _solve(hmat: Array, grad: Array, damping: float, prior: np.ndarray, free: np.ndarray):
    """LM step on the host (tiny system): ``−(H + λ diag H + prior)⁻¹ g`` on the free
    parameters, zero elsewhere."""
    d = np.diag(hmat).copy()
    a = hmat + damping * np.diag(np.maximum(d, 1e-9 * max(d.max(), 1e-30))) + prior
    sel = np.flatnonzero(free)
    step = np.zeros_like(grad)
    step[sel] = -np.linalg.solve(a[np.ix_(sel, sel)], grad[sel])
    return step


def _clip(step: np.ndarray, config: GNConfig, scene_scale: float) -> np.ndarray:
    out = step.copy()
    for b in range(0, len(step), 6):
        t, r = out[b:b + 3], out[b + 3:b + 6]
        nt, nr = np.linalg.norm(t), np.linalg.norm(r)
        mt = config.max_trans * scene_scale
        if nt > mt:
            out[b:b + 3] *= mt / nt
        if nr > config.max_rot:
            out[b + 3:b + 6] *= config.max_rot / nr
    return out


def _with_step(state: OptimState, slot: int, x: np.ndarray) -> OptimState:
    p = dict(state.params)
    k = state.keyframes.num_cameras
    p["central_delta"] = p["central_delta"].at[slot].set(jnp.asarray(x[:6], jnp.float32))
    p["rel_delta"] = jnp.asarray(x[6:].reshape(k, 6), jnp.float32)
    return dataclasses.replace(state, params=p)


def refine_pose(state: OptimState, gn: GNState, slot: int, level: int, config: GNConfig,
                capacities: dict | None = None, visible: dict | None = None,
                headroom: float = 2.0):
    """Levenberg–Marquardt on keyframe ``slot``'s ``δ`` (and ``ρ`` with ``config.rel``),
    Gaussians fixed. Returns ``(state, gn, info)``: the state with the refined deltas
    (nothing else changes), the prior with this keyframe's ``ρ`` information added and a
    dict ``{cost_before, cost_after, accepted, damping}``. ``capacities``: level → pair
    bucket, as `jaxrig.optimize.capacity_step`'s (pass the training step's dict to share
    its buckets; grown in place on overflow); ``visible``: level → visible-Gaussian
    bucket the same way (None: every slot is projected and sorted in every view);
    ``headroom``: `capacity_step`'s pair headroom (the training step's, when sharing its
    buckets)."""
    capacities = {} if capacities is None else capacities
    k = state.keyframes.num_cameras
    central = int(state.keyframes.central)
    scale = float(state.config.scene_scale)
    free = np.ones(6 + 6 * k, bool)
    for i in range(k):
        if i == central or not config.rel:
            free[6 + 6 * i: 12 + 6 * i] = False
    info_prior = np.asarray(gn.rel_information, np.float64)
    x0 = np.concatenate([np.asarray(state.params["central_delta"][slot], np.float64),
                         np.asarray(state.params["rel_delta"], np.float64).reshape(-1)])
    x0[6 + 6 * central: 12 + 6 * central] = 0.0  # the central camera has no rho
    rel_start = x0[6:].copy()
    prior = np.zeros((6 + 6 * k, 6 + 6 * k))
    for i in range(k):
        s = slice(6 + 6 * i, 12 + 6 * i)
        prior[s, s] = config.rel_prior * info_prior[i]

    def evaluate(x):
        c, hm, g = _normal_equations_exact(_with_step(state, slot, x), slot, level, config,
                                           capacities, visible, headroom)
        # the prior's pull back to where the other keyframes left rho
        dr = x[6:] - rel_start
        g[6:] += prior[6:, 6:] @ dr
        return c + 0.5 * float(dr @ prior[6:, 6:] @ dr), hm, g

    x = x0
    cost, hm, g = evaluate(x)
    cost0 = cost
    lam = config.damping
    accepted = 0
    h_last = hm
    for _ in range(config.iters):
        step = _clip(_solve(hm, g, lam, prior, free), config, scale)
        xn = x + step
        cn, hn, gn_ = evaluate(xn)
        if cn < cost:
            x, cost, hm, g, h_last = xn, cn, hn, gn_, hn
            lam = max(lam / 10.0, 1e-7)
            accepted += 1
        else:
            lam *= 10.0
    new_info = info_prior.copy()
    if config.rel:
        for i in range(k):
            if free[6 + 6 * i]:
                s = slice(6 + 6 * i, 12 + 6 * i)
                new_info[i] += h_last[s, s]
    out = _with_step(state, slot, x)
    return out, GNState(jnp.asarray(new_info, jnp.float32)), {
        "cost_before": cost0, "cost_after": cost, "accepted": accepted, "damping": lam}

