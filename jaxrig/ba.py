"""Bundle adjustment: reprojection residuals and Levenberg–Marquardt solvers.

Three solvers live here:

* `schur_lm` — a generic Levenberg–Marquardt loop for problems with a *few* camera-side
  parameters (a flat tangent vector ``[n]``, n ≲ a few hundred) and *many* 3D points. The
  points are eliminated by the Schur complement: each point's 3×3 block is inverted in
  batch and the reduced camera system ``[n, n]`` is solved densely. Jacobians come from
  forward-mode autodiff (``jax.jacfwd`` over the ``n`` camera directions and the 3 point
  directions, using that residual ``o`` depends on point ``pt_idx[o]`` only).
  `central_ba` (one focal, T poses, points) and `rig_ba` (K focals, K ``cam_from_central``,
  T central poses, points) are thin wrappers around it.
* `dense_lm_step` — the same damped step solved on the full dense normal equations; a
  reference for tests on small problems only.
* `mini_ba` — ``cam_from_central`` and focal of one camera against fixed 3D points over
  several timesteps, solved with optimistix's Levenberg–Marquardt (7 unknowns).

Robust loss: Huber (threshold ``huber`` px, as IRLS weights inside the LM step, and the
true Huber cost for step acceptance) plus hard rejection of observations whose residual
norm exceeds ``median + mad_k * MAD`` (floored at ``min_reject_px``), re-evaluated at the
start of each of ``rounds`` LM rounds. Observations with non-positive depth are dropped.

Gauge: callers pass a ``free`` mask over the camera-side tangent vector; fixed entries get
zero update (first pose identity / fixed, central ``cam_from_central`` identity). The
remaining scale gauge is held by LM damping during the solve and fixed afterwards by
`normalize_scale` (mean step between consecutive central camera centres = ``0.1``, as the
on-the-fly NVS peer does).

Conventions: OpenCV axes, ``a_from_b`` transforms, pixel centres at +0.5 (see
`jaxrig.camera`), principal point ``(cx, cy)`` fixed, square pixels, no distortion.
Nothing here is jitted; callers jit.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from typing import Any

import equinox as eqx
import jax
import jax.numpy as jnp
import jaxlie
import optimistix as optx
from jax import Array

__all__ = [
    "CentralCams",
    "LMConfig",
    "LMInfo",
    "RigCams",
    "central_ba",
    "central_residuals",
    "dense_lm_step",
    "huber_cost",
    "huber_weights",
    "se3_apply",
    "se3_apply_one",
    "se3_compose",
    "se3_exp",
    "se3_inverse",
    "se3_log",
    "so3_angle_deg",
    "mini_ba",
    "normalize_scale",
    "project_pinhole",
    "rig_ba",
    "rig_residuals",
    "schur_lm",
    "schur_lm_step",
]


@dataclasses.dataclass(frozen=True)
class LMConfig:
    """Static settings of the LM solvers (hashable: pass it as a static argument).

    Attributes:
      max_iters: LM iterations per round.
      rounds: robust rejection rounds (median + mad_k·MAD re-evaluated before each).
      huber: Huber threshold in pixels.
      mad_k: rejection at median + mad_k · MAD of the residual norms.
      min_reject_px: the rejection threshold never goes below this many pixels.
      lambda_init: initial Marquardt damping (relative to the diagonal).
      rtol: stop a round when an accepted step lowers the cost by less than this fraction.
    """

    max_iters: int = 50
    rounds: int = 3
    huber: float = 1.0
    mad_k: float = 4.0
    min_reject_px: float = 2.0
    lambda_init: float = 1e-3
    rtol: float = 1e-7


class LMInfo(eqx.Module):
    """Diagnostics of an LM solve.

    Attributes:
      cost: final robust (Huber) cost, ``[]``.
      rmse_px: RMS residual norm over the kept observations, pixels, ``[]``.
      num_inliers: kept observations, ``[]`` int32.
      iterations: total LM iterations over all rounds, ``[]`` int32.
      inlier: ``[O]`` bool, observations kept in the last round.
    """

    cost: Array
    rmse_px: Array
    num_inliers: Array
    iterations: Array
    inlier: Array


# ----------------------------------------------------------------------------- SE3 helpers
# jaxlie's batched ops broadcast a constant [4, 4] against a batch, which the project's
# ``jax_numpy_rank_promotion="raise"`` forbids. These wrappers vmap jaxlie's unbatched ops
# over the leading batch axes instead (same maths, no implicit rank promotion).


def _nvmap(fn, nbatch: int):
    for _ in range(nbatch):
        fn = jax.vmap(fn)
    return fn


def _nb(T: jaxlie.SE3) -> int:
    return T.wxyz_xyz.ndim - 1


def se3_exp(tangent: Array) -> jaxlie.SE3:
    """``SE3.exp`` of tangents ``[..., 6]`` (translation part first, jaxlie order)."""
    return _nvmap(jaxlie.SE3.exp, tangent.ndim - 1)(tangent)


def se3_log(T: jaxlie.SE3) -> Array:
    """Tangents ``[..., 6]`` of an SE3 batch ``[...]``."""
    return _nvmap(jaxlie.SE3.log, _nb(T))(T)


def se3_compose(a_from_b: jaxlie.SE3, b_from_c: jaxlie.SE3) -> jaxlie.SE3:
    """``a_from_b @ b_from_c`` for equal batch shapes ``[...]``."""
    return _nvmap(jaxlie.SE3.multiply, _nb(a_from_b))(a_from_b, b_from_c)


def se3_inverse(T: jaxlie.SE3) -> jaxlie.SE3:
    """Inverse of an SE3 batch ``[...]``."""
    return _nvmap(jaxlie.SE3.inverse, _nb(T))(T)


def se3_apply(a_from_b: jaxlie.SE3, points_b: Array) -> Array:
    """Points ``[..., 3]`` (same batch shape as the SE3) mapped from frame b to frame a."""
    return _nvmap(jaxlie.SE3.apply, _nb(a_from_b))(a_from_b, points_b)


def se3_apply_one(a_from_b: jaxlie.SE3, points_b: Array) -> Array:
    """One (unbatched) SE3 applied to many points ``[N, 3]``."""
    R = a_from_b.rotation().as_matrix()
    return jnp.einsum("ij,nj->ni", R, points_b) + a_from_b.translation()[None, :]


def so3_angle_deg(a: jaxlie.SO3, b: jaxlie.SO3) -> Array:
    """Geodesic angle in degrees between rotation batches ``[...]``."""
    nb = a.wxyz.ndim - 1
    rel = _nvmap(lambda x, y: (x.inverse() @ y).log(), nb)(a, b)
    return jnp.degrees(jnp.linalg.norm(rel, axis=-1))


# ----------------------------------------------------------------------------- residuals


def project_pinhole(points_cam: Array, focal: Array, principal: Array) -> Array:
    """``uv [O, 2]`` of camera-frame points ``[O, 3]``; ``focal`` ``[O]`` or ``[]``,
    ``principal`` ``[2]`` (pixel centres at +0.5). Depth is clamped away from 0."""
    z = points_cam[:, 2:3]
    z = jnp.where(jnp.abs(z) < 1e-6, 1e-6, z)
    f = jnp.reshape(focal, (-1, 1)) if jnp.ndim(focal) else focal
    return f * points_cam[:, :2] / z + principal[None, :]


def huber_weights(err: Array, delta: float) -> Array:
    """IRLS weights ``[O]`` of the Huber loss for residual norms ``err [O]``."""
    return jnp.where(err <= delta, 1.0, delta / jnp.maximum(err, 1e-12))


def huber_cost(err: Array, delta: float) -> Array:
    """Huber ρ per residual norm ``[O]``: ½e² inside ``delta``, δ(e − δ/2) beyond."""
    return jnp.where(err <= delta, 0.5 * err**2, delta * (err - 0.5 * delta))


def _take_se3(T: jaxlie.SE3, idx: Array) -> jaxlie.SE3:
    return jaxlie.SE3(T.wxyz_xyz[idx])


class CentralCams(eqx.Module):
    """Camera-side state of the central-camera BA.

    Attributes:
      log_focal: ``[]`` log of the shared focal length in pixels.
      cam_from_world: SE3 batch ``[T]``, central camera at each keyframe.
    """

    log_focal: Array
    cam_from_world: jaxlie.SE3

    @property
    def num_frames(self) -> int:
        return int(self.cam_from_world.wxyz_xyz.shape[0])

    def retract(self, delta: Array) -> CentralCams:
        """Apply a tangent update ``[1 + 6T]`` (log-focal, then left pose increments)."""
        T = self.num_frames
        dxi = delta[1:].reshape(T, 6)
        poses = se3_compose(se3_exp(dxi), self.cam_from_world)
        return CentralCams(self.log_focal + delta[0], poses)


def central_residuals(cams: CentralCams, delta: Array, pts_obs: Array, obs: dict) -> tuple:
    """Residuals of the central BA at ``cams.retract(delta)``.

    Args:
      cams: `CentralCams`.
      delta: ``[1 + 6T]`` tangent update.
      pts_obs: ``[O, 3]`` world point of each observation.
      obs: ``{"frame": [O] int32, "uv": [O, 2] float32 pixels, "principal": [2]}``.

    Returns:
      ``(residual [O, 2] pixels, depth [O])``.
    """
    c = cams.retract(delta)
    pose = _take_se3(c.cam_from_world, obs["frame"])
    pc = se3_apply(pose, pts_obs)
    uv = project_pinhole(pc, jnp.exp(c.log_focal), obs["principal"])
    return uv - obs["uv"], pc[:, 2]


class RigCams(eqx.Module):
    """Camera-side state of the rig BA.

    Attributes:
      log_focal: ``[K]`` log focal length per camera.
      cam_from_central: SE3 batch ``[K]``; the central camera's entry is identity.
      central_from_world: SE3 batch ``[T]``, central camera pose per timestep.
    """

    log_focal: Array
    cam_from_central: jaxlie.SE3
    central_from_world: jaxlie.SE3

    def retract(self, delta: Array) -> RigCams:
        """Tangent update ``[K + 6K + 6T]``: log-focals, rig increments, central increments."""
        K = self.log_focal.shape[0]
        T = self.central_from_world.wxyz_xyz.shape[0]
        d_rig = delta[K : 7 * K].reshape(K, 6)
        d_cen = delta[7 * K :].reshape(T, 6)
        return RigCams(
            self.log_focal + delta[:K],
            se3_compose(se3_exp(d_rig), self.cam_from_central),
            se3_compose(se3_exp(d_cen), self.central_from_world),
        )


def rig_residuals(cams: RigCams, delta: Array, pts_obs: Array, obs: dict) -> tuple:
    """Rig BA residuals, ``cam_k_from_world(t) = cam_from_central[k] @ central_from_world[t]``.

    Args:
      obs: ``{"cam": [O] int32, "frame": [O] int32, "uv": [O, 2], "principal": [2]}``.

    Returns:
      ``(residual [O, 2] pixels, depth [O])``.
    """
    c = cams.retract(delta)
    pose = se3_compose(_take_se3(c.cam_from_central, obs["cam"]),
                       _take_se3(c.central_from_world, obs["frame"]))
    pc = se3_apply(pose, pts_obs)
    uv = project_pinhole(pc, jnp.exp(c.log_focal)[obs["cam"]], obs["principal"])
    return uv - obs["uv"], pc[:, 2]


# ----------------------------------------------------------------------------- Schur LM

ResidualFn = Callable[[Any, Array, Array, Any], tuple[Array, Array]]


def _robust(r: Array, depth: Array, mask: Array, huber: float):
    err = jnp.sqrt(jnp.sum(r**2, axis=-1) + 1e-20)
    valid = mask & (depth > 1e-6)
    w = jnp.where(valid, huber_weights(err, huber), 0.0)
    cost = jnp.sum(jnp.where(valid, huber_cost(err, huber), 0.0))
    return err, valid, w, cost


def _normal_equations(residual_fn, cams, points, pt_idx, obs, mask, n, huber):
    """Gauss–Newton blocks of the IRLS-weighted problem.

    Returns ``(Hcc [n,n], gc [n], V [P,3,3], gp [P,3], W [P,n,3], cost)``.
    """
    P = points.shape[0]
    pts_obs = points[pt_idx]
    zc = jnp.zeros((n,), points.dtype)
    r, depth = residual_fn(cams, zc, pts_obs, obs)
    _, _, w, cost = _robust(r, depth, mask, huber)
    Jc = jax.jacfwd(lambda d: residual_fn(cams, d, pts_obs, obs)[0])(zc)  # [O,2,n]
    Jp = jax.jacfwd(lambda dp: residual_fn(cams, zc, pts_obs + dp[None, :], obs)[0])(
        jnp.zeros((3,), points.dtype)
    )  # [O,2,3]
    Hcc = jnp.einsum("oin,o,oim->nm", Jc, w, Jc)
    gc = jnp.einsum("oin,o,oi->n", Jc, w, r)
    V = jax.ops.segment_sum(jnp.einsum("oia,o,oib->oab", Jp, w, Jp), pt_idx, P)
    gp = jax.ops.segment_sum(jnp.einsum("oia,o,oi->oa", Jp, w, r), pt_idx, P)
    W = jax.ops.segment_sum(jnp.einsum("oin,o,oia->ona", Jc, w, Jp), pt_idx, P)
    return Hcc, gc, V, gp, W, cost


def _damp(H: Array, lam: Array) -> Array:
    d = jnp.diagonal(H, axis1=-2, axis2=-1)
    eye = jnp.eye(H.shape[-1], dtype=H.dtype).reshape((1,) * (H.ndim - 2) + H.shape[-2:])
    return H + (lam * d + 1e-9)[..., :, None] * eye


def schur_lm_step(residual_fn, cams, points, pt_idx, obs, mask, free, lam, huber):
    """One damped Gauss–Newton step with the points eliminated by Schur complement.

    Args:
      residual_fn: ``(cams, delta [n], pts_obs [O,3], obs) -> (residual [O,2], depth [O])``.
      cams: camera-side pytree with a ``retract(delta [n])`` method.
      points: ``[P, 3]`` world points.
      pt_idx: ``[O]`` int32 point index of each observation.
      obs: pytree of per-observation data passed to ``residual_fn``.
      mask: ``[O]`` bool, observations in use.
      free: ``[n]`` bool, camera-side parameters allowed to move.
      lam: Marquardt damping (``H + lam * diag(H)``), ``[]``.
      huber: Huber threshold (pixels).

    Returns:
      ``(delta_c [n], delta_p [P, 3], cost)``: the step and the cost at the current state.
    """
    n = free.shape[0]
    Hcc, gc, V, gp, W, cost = _normal_equations(residual_fn, cams, points, pt_idx, obs, mask, n,
                                                huber)
    fm = free.astype(Hcc.dtype)
    A = _damp(Hcc, lam) * (fm[:, None] * fm[None, :]) + jnp.diag(1.0 - fm)
    gc = gc * fm
    W = W * fm[None, :, None]
    Vinv = jnp.linalg.inv(_damp(V, lam))  # [P,3,3]
    S = A - jnp.einsum("pna,pab,pmb->nm", W, Vinv, W)
    rhs = -gc + jnp.einsum("pna,pab,pb->n", W, Vinv, gp)
    dc = jnp.linalg.solve(S, rhs)
    dp = -jnp.einsum("pab,pb->pa", Vinv, gp + jnp.einsum("pna,n->pa", W, dc))
    return dc, dp, cost


def dense_lm_step(residual_fn, cams, points, pt_idx, obs, mask, free, lam, huber):
    """Reference for `schur_lm_step`: the same step from the full dense normal equations.

    Only for small problems (builds an ``[n + 3P]²`` matrix); same arguments and returns.
    """
    n = free.shape[0]
    P = points.shape[0]

    def res_all(x):
        dc, dp = x[:n], x[n:].reshape(P, 3)
        return residual_fn(cams, dc, (points + dp)[pt_idx], obs)

    x0 = jnp.zeros((n + 3 * P,), points.dtype)
    r, depth = res_all(x0)
    _, _, w, cost = _robust(r, depth, mask, huber)
    J = jax.jacfwd(lambda x: res_all(x)[0])(x0)  # [O,2,N]
    H = jnp.einsum("oin,o,oim->nm", J, w, J)
    g = jnp.einsum("oin,o,oi->n", J, w, r)
    fm = jnp.concatenate([free.astype(H.dtype), jnp.ones((3 * P,), H.dtype)])
    # Marquardt damping per block, as in the Schur step (points' damping per 3x3 block diag).
    Hd = _damp(H, lam) * (fm[:, None] * fm[None, :]) + jnp.diag(1.0 - fm)
    x = jnp.linalg.solve(Hd, -g * fm)
    return x[:n], x[n:].reshape(P, 3), cost


def _reject_mask(residual_fn, cams, points, pt_idx, obs, base_mask, n, cfg: LMConfig):
    r, depth = residual_fn(cams, jnp.zeros((n,), points.dtype), points[pt_idx], obs)
    err = jnp.sqrt(jnp.sum(r**2, axis=-1))
    valid = base_mask & (depth > 1e-6) & jnp.isfinite(err)
    e = jnp.where(valid, err, jnp.nan)
    med = jnp.nanmedian(e)
    mad = jnp.nanmedian(jnp.abs(e - med))
    thr = jnp.maximum(med + cfg.mad_k * mad, cfg.min_reject_px)
    return valid & (err <= thr)


def _cost(residual_fn, cams, points, pt_idx, obs, mask, n, huber):
    r, depth = residual_fn(cams, jnp.zeros((n,), points.dtype), points[pt_idx], obs)
    cost = _robust(r, depth, mask, huber)[3]
    return jnp.where(jnp.isfinite(cost), cost, jnp.inf)


def schur_lm(
    residual_fn: ResidualFn,
    cams,
    points: Array,
    pt_idx: Array,
    obs,
    mask: Array,
    free: Array,
    config: LMConfig = LMConfig(),
):
    """Robust Levenberg–Marquardt with Schur elimination of the points.

    Args: as `schur_lm_step` (``mask`` ``[O]`` bool are the candidate observations).

    Returns:
      ``(cams, points [P, 3], LMInfo)``.
    """
    n = free.shape[0]
    cfg = config

    def lm_round(carry, _):
        cams, points, iters = carry
        mask_r = _reject_mask(residual_fn, cams, points, pt_idx, obs, mask, n, cfg)

        def cond(s):
            _, _, lam, _, it, done = s
            return (it < cfg.max_iters) & (~done) & (lam < 1e10)

        def body(s):
            cams, points, lam, cost, it, _ = s
            dc, dp, _ = schur_lm_step(residual_fn, cams, points, pt_idx, obs, mask_r, free, lam,
                                      cfg.huber)
            ok_step = jnp.all(jnp.isfinite(dc)) & jnp.all(jnp.isfinite(dp))
            dc = jnp.where(ok_step, dc, 0.0)
            dp = jnp.where(ok_step, dp, 0.0)
            cams_new = cams.retract(dc)
            points_new = points + dp
            cost_new = _cost(residual_fn, cams_new, points_new, pt_idx, obs, mask_r, n, cfg.huber)
            accept = ok_step & (cost_new < cost)
            done = accept & ((cost - cost_new) <= cfg.rtol * cost)
            cams = jax.tree.map(lambda a, b: jnp.where(accept, a, b), cams_new, cams)
            points = jnp.where(accept, points_new, points)
            lam = jnp.where(accept, jnp.maximum(lam / 3.0, 1e-9), lam * 4.0)
            cost = jnp.where(accept, cost_new, cost)
            return cams, points, lam, cost, it + 1, done

        cost0 = _cost(residual_fn, cams, points, pt_idx, obs, mask_r, n, cfg.huber)
        s0 = (cams, points, jnp.asarray(cfg.lambda_init, points.dtype), cost0, jnp.int32(0),
              jnp.bool_(False))
        cams, points, _, _, it, _ = jax.lax.while_loop(cond, body, s0)
        return (cams, points, iters + it), None

    (cams, points, iters), _ = jax.lax.scan(
        lm_round, (cams, points, jnp.int32(0)), None, length=cfg.rounds
    )
    inl = _reject_mask(residual_fn, cams, points, pt_idx, obs, mask, n, cfg)
    r, depth = residual_fn(cams, jnp.zeros((n,), points.dtype), points[pt_idx], obs)
    err2 = jnp.sum(r**2, axis=-1)
    cnt = jnp.sum(inl)
    rmse = jnp.sqrt(jnp.sum(jnp.where(inl, err2, 0.0)) / jnp.maximum(cnt, 1))
    cost = _robust(r, depth, inl, cfg.huber)[3]
    return cams, points, LMInfo(cost, rmse, cnt.astype(jnp.int32), iters, inl)


# ----------------------------------------------------------------------------- wrappers


def central_ba(
    cams: CentralCams,
    points: Array,
    pt_idx: Array,
    frame_idx: Array,
    uv: Array,
    mask: Array,
    principal: Array,
    fix_focal: bool = False,
    config: LMConfig = LMConfig(),
):
    """BA of one camera over T keyframes: shared focal, poses and points.

    Args:
      cams: `CentralCams` initial guess (``cam_from_world: SE3 [T]``).
      points: ``[P, 3]`` world points.
      pt_idx, frame_idx: ``[O]`` int32 observation → point, frame.
      uv: ``[O, 2]`` observed pixels (pixel centres at +0.5).
      mask: ``[O]`` bool, observations to use (padding False).
      principal: ``[2]`` principal point.
      fix_focal: keep the focal fixed.

    Gauge: pose 0 fixed; scale left to damping (apply `normalize_scale` afterwards).

    Returns:
      ``(CentralCams, points [P, 3], LMInfo)``.
    """
    T = cams.num_frames
    free = jnp.ones((1 + 6 * T,), bool).at[1:7].set(False)
    if fix_focal:
        free = free.at[0].set(False)
    obs = {"frame": frame_idx, "uv": uv, "principal": principal}
    return schur_lm(central_residuals, cams, points, pt_idx, obs, mask, free, config)


def rig_ba(
    cams: RigCams,
    points: Array,
    pt_idx: Array,
    cam_idx: Array,
    frame_idx: Array,
    uv: Array,
    mask: Array,
    principal: Array,
    central: int,
    config: LMConfig = LMConfig(),
):
    """Joint rig BA over K focals, ``cam_from_central [K]``, ``central_from_world [T]``, points.

    Observation ``o`` sees point ``pt_idx[o]`` in camera ``cam_idx[o]`` at timestep
    ``frame_idx[o]`` through ``cam_from_central[k] @ central_from_world[t]``.
    Gauge: ``cam_from_central[central]`` and ``central_from_world[0]`` fixed.

    Returns:
      ``(RigCams, points [P, 3], LMInfo)``.
    """
    K = cams.log_focal.shape[0]
    T = cams.central_from_world.wxyz_xyz.shape[0]
    free = jnp.ones((7 * K + 6 * T,), bool)
    free = free.at[K + 6 * central : K + 6 * central + 6].set(False)
    free = free.at[7 * K : 7 * K + 6].set(False)
    obs = {"cam": cam_idx, "frame": frame_idx, "uv": uv, "principal": principal}
    return schur_lm(rig_residuals, cams, points, pt_idx, obs, mask, free, config)


def normalize_scale(
    central_from_world: jaxlie.SE3, points: Array, target_step: float = 0.1
) -> tuple[jaxlie.SE3, Array, Array]:
    """Fix the scale gauge: mean step between consecutive central centres = ``target_step``.

    Args:
      central_from_world: SE3 batch ``[T]`` (T ≥ 2).
      points: ``[P, 3]`` world points.

    Returns:
      ``(central_from_world, points, scale)`` with translations and points multiplied by ``scale``.
      Relative rig translations (``cam_from_central``) must be scaled by the same factor.
    """
    centres = se3_inverse(central_from_world).translation()
    step = jnp.mean(jnp.linalg.norm(centres[1:] - centres[:-1], axis=-1))
    s = target_step / jnp.maximum(step, 1e-12)
    wxyz_xyz = central_from_world.wxyz_xyz
    out = jaxlie.SE3(jnp.concatenate([wxyz_xyz[..., :4], wxyz_xyz[..., 4:] * s], axis=-1))
    return out, points * s, s


# ----------------------------------------------------------------------------- mini BA


def mini_ba(
    cam_from_central: jaxlie.SE3,
    log_focal: Array,
    central_from_world: jaxlie.SE3,
    points_obs: Array,
    frame_idx: Array,
    uv: Array,
    mask: Array,
    principal: Array,
    huber: float = 1.0,
    rounds: int = 2,
    max_steps: int = 100,
    mad_k: float = 4.0,
    min_reject_px: float = 2.0,
):
    """Refine one camera's ``cam_from_central`` and focal against fixed points (optimistix LM).

    Args:
      cam_from_central: SE3 ``[]`` initial guess.
      log_focal: ``[]`` initial log focal.
      central_from_world: SE3 batch ``[T]`` fixed central poses.
      points_obs: ``[O, 3]`` fixed world points, one per observation.
      frame_idx: ``[O]`` int32 timestep of each observation.
      uv: ``[O, 2]`` observed pixels; mask: ``[O]`` bool.
      principal: ``[2]``.

    Each round recomputes Huber IRLS weights and a median + mad_k·MAD rejection at the
    current estimate, then runs ``optx.LevenbergMarquardt`` on the weighted residuals.

    Returns:
      ``(cam_from_central, log_focal, rmse_px [], inlier [O] bool)``.
    """
    poses_c = _take_se3(central_from_world, frame_idx)

    def residual(y, args):
        T0, lf0 = args
        T = jaxlie.SE3.exp(y[:6]) @ T0
        pc = se3_apply_one(T, se3_apply(poses_c, points_obs))
        return project_pinhole(pc, jnp.exp(lf0 + y[6]), principal) - uv, pc[:, 2]

    def err_of(T, lf):
        r, z = residual(jnp.zeros((7,), uv.dtype), (T, lf))
        return jnp.sqrt(jnp.sum(r**2, -1) + 1e-20), z

    T, lf = cam_from_central, log_focal
    # Dense QR (optimistix's default) is right here: 7 unknowns.
    solver = optx.LevenbergMarquardt(rtol=1e-6, atol=1e-6)
    inl = mask
    for _ in range(rounds):
        e, z = err_of(T, lf)
        valid = mask & (z > 1e-6)
        ev = jnp.where(valid, e, jnp.nan)
        med = jnp.nanmedian(ev)
        mad = jnp.nanmedian(jnp.abs(ev - med))
        inl = valid & (e <= jnp.maximum(med + mad_k * mad, min_reject_px))
        sw = jnp.sqrt(jnp.where(inl, huber_weights(e, huber), 0.0))

        def fn(y, args, sw=sw):
            r, _ = residual(y, args)
            return r * sw[:, None]

        sol = optx.least_squares(fn, solver, jnp.zeros((7,), uv.dtype), args=(T, lf),
                                 max_steps=max_steps, throw=False)
        y = jnp.where(jnp.all(jnp.isfinite(sol.value)), sol.value, 0.0)
        T, lf = jaxlie.SE3.exp(y[:6]) @ T, lf + y[6]
    e, z = err_of(T, lf)
    cnt = jnp.maximum(jnp.sum(inl), 1)
    rmse = jnp.sqrt(jnp.sum(jnp.where(inl, e**2, 0.0)) / cnt)
    return T, lf, rmse, inl
