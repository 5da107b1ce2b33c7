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
zero update (first pose identity / fixed, central ``cam_from_central`` identity, and the
dominant translation increment of the last pose, which removes the scale direction to
first order). The scale is then set by `normalize_scale` (mean step between consecutive
central camera centres = ``0.1``, as the on-the-fly NVS peer does).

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
    "central_cols",
    "central_jacobians",
    "camera_std",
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
    "pad_frames",
    "project_pinhole",
    "rig_ba",
    "rig_cols",
    "rig_jacobians",
    "rig_focal_std",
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


def pad_frames(poses: jaxlie.SE3, capacity: int) -> jaxlie.SE3:
    """SE3 batch ``[T]`` padded with identities to ``[capacity]``: the frame-axis capacity
    padding that `central_ba` / `rig_ba` / `rig_focal_std` hold fixed when given
    ``num_frames = T``."""
    q = poses.wxyz_xyz
    t = q.shape[0]
    if t == capacity:
        return poses
    if t > capacity:
        raise ValueError(f"pad_frames: {t} poses do not fit a capacity of {capacity}")
    eye = jnp.broadcast_to(jaxlie.SE3.identity().wxyz_xyz.astype(q.dtype), (capacity - t, 7))
    return jaxlie.SE3(jnp.concatenate([q, eye], 0))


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


def central_cols(frame_idx: Array) -> Array:
    """``[O, 7]`` columns of the tangent vector each observation depends on."""
    return jnp.concatenate(
        [jnp.zeros_like(frame_idx)[:, None],
         1 + 6 * frame_idx[:, None] + jnp.arange(6, dtype=frame_idx.dtype)[None, :]], axis=1)


def central_residuals(cams: CentralCams, dloc: Array, pts_obs: Array, obs: dict) -> tuple:
    """Residuals of the central BA at ``cams.retract(delta)`` with ``dloc = delta[obs["cols"]]``.

    Args:
      cams: `CentralCams`.
      dloc: ``[O, 7]`` per-observation slice of the tangent update (log-focal, then the
        left increment of the observation's pose); see `central_cols`.
      pts_obs: ``[O, 3]`` world point of each observation.
      obs: ``{"frame": [O] int32, "uv": [O, 2] float32 pixels, "principal": [2],
        "cols": [O, 7]}``.

    Returns:
      ``(residual [O, 2] pixels, depth [O])``.
    """
    pose = se3_compose(se3_exp(dloc[:, 1:7]), _take_se3(cams.cam_from_world, obs["frame"]))
    pc = se3_apply(pose, pts_obs)
    uv = project_pinhole(pc, jnp.exp(cams.log_focal + dloc[:, 0]), obs["principal"])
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


def rig_cols(cam_idx: Array, frame_idx: Array, num_cams: int) -> Array:
    """``[O, 13]`` columns (focal_k, rig_k, central_t) of each observation."""
    ar = jnp.arange(6, dtype=cam_idx.dtype)[None, :]
    return jnp.concatenate(
        [cam_idx[:, None], num_cams + 6 * cam_idx[:, None] + ar,
         7 * num_cams + 6 * frame_idx[:, None] + ar], axis=1)


def rig_residuals(cams: RigCams, dloc: Array, pts_obs: Array, obs: dict) -> tuple:
    """Rig BA residuals, ``cam_k_from_world(t) = cam_from_central[k] @ central_from_world[t]``.

    Args:
      dloc: ``[O, 13]`` per-observation tangent slice (log-focal of camera k, left increment
        of ``cam_from_central[k]``, left increment of ``central_from_world[t]``); `rig_cols`.
      obs: ``{"cam": [O] int32, "frame": [O] int32, "uv": [O, 2], "principal": [2],
        "cols": [O, 13]}``.

    Returns:
      ``(residual [O, 2] pixels, depth [O])``.
    """
    rig = se3_compose(se3_exp(dloc[:, 1:7]), _take_se3(cams.cam_from_central, obs["cam"]))
    cen = se3_compose(se3_exp(dloc[:, 7:13]), _take_se3(cams.central_from_world, obs["frame"]))
    pc = se3_apply(se3_compose(rig, cen), pts_obs)
    uv = project_pinhole(pc, jnp.exp(cams.log_focal[obs["cam"]] + dloc[:, 0]), obs["principal"])
    return uv - obs["uv"], pc[:, 2]


def _skew(p: Array) -> Array:
    """``[O, 3, 3]`` cross-product matrices ``[p]x`` of ``p [O, 3]``."""
    z = jnp.zeros_like(p[:, 0])
    return jnp.stack([
        jnp.stack([z, -p[:, 2], p[:, 1]], -1),
        jnp.stack([p[:, 2], z, -p[:, 0]], -1),
        jnp.stack([-p[:, 1], p[:, 0], z], -1),
    ], -2)


def _proj_jac(pc: Array, f: Array) -> tuple[Array, Array]:
    """``d uv / d pc`` ``[O, 2, 3]`` and ``d uv / d log f`` ``[O, 2]``."""
    z = jnp.where(jnp.abs(pc[:, 2]) < 1e-6, 1e-6, pc[:, 2])
    x, y = pc[:, 0] / z, pc[:, 1] / z
    fz = f / z
    zero = jnp.zeros_like(z)
    J = jnp.stack([jnp.stack([fz, zero, -fz * x], -1), jnp.stack([zero, fz, -fz * y], -1)], -2)
    return J, jnp.stack([f * x, f * y], -1)


def _left_jac(pc: Array) -> Array:
    """``d (exp(δ) p) / d δ`` at δ = 0, ``[O, 3, 6]`` (jaxlie order: translation, rotation)."""
    eye = jnp.broadcast_to(jnp.eye(3, dtype=pc.dtype)[None], (pc.shape[0], 3, 3))
    return jnp.concatenate([eye, -_skew(pc)], -1)


def central_jacobians(cams: CentralCams, pts_obs: Array, obs: dict) -> tuple:
    """Analytic `central_residuals` and its Jacobians at ``dloc = 0``.

    Returns:
      ``(residual [O,2], depth [O], J_cam [O,2,7], J_point [O,2,3])``.
    """
    pose = _take_se3(cams.cam_from_world, obs["frame"])
    pc = se3_apply(pose, pts_obs)
    f = jnp.exp(cams.log_focal)
    uv = project_pinhole(pc, f, obs["principal"])
    Jproj, Jf = _proj_jac(pc, jnp.broadcast_to(f, pc[:, 0].shape))
    Jpose = jnp.einsum("oij,ojk->oik", Jproj, _left_jac(pc))
    R = _nvmap(lambda q: q.rotation().as_matrix(), 1)(pose)
    Jp = jnp.einsum("oij,ojk->oik", Jproj, R)
    return uv - obs["uv"], pc[:, 2], jnp.concatenate([Jf[:, :, None], Jpose], -1), Jp


def rig_jacobians(cams: RigCams, pts_obs: Array, obs: dict) -> tuple:
    """Analytic `rig_residuals` and its Jacobians at ``dloc = 0``.

    Returns:
      ``(residual [O,2], depth [O], J_cam [O,2,13], J_point [O,2,3])``.
    """
    rig = _take_se3(cams.cam_from_central, obs["cam"])
    cen = _take_se3(cams.central_from_world, obs["frame"])
    q = se3_apply(cen, pts_obs)
    pc = se3_apply(rig, q)
    f = jnp.exp(cams.log_focal[obs["cam"]])
    uv = project_pinhole(pc, f, obs["principal"])
    Jproj, Jf = _proj_jac(pc, f)
    rot = _nvmap(lambda a: a.rotation().as_matrix(), 1)
    Rk, Rt = rot(rig), rot(cen)
    J_rig = jnp.einsum("oij,ojk->oik", Jproj, _left_jac(pc))
    J_cen = jnp.einsum("oij,ojk,okl->oil", Jproj, Rk, _left_jac(q))
    Jp = jnp.einsum("oij,ojk,okl->oil", Jproj, Rk, Rt)
    return uv - obs["uv"], pc[:, 2], jnp.concatenate([Jf[:, :, None], J_rig, J_cen], -1), Jp


# ----------------------------------------------------------------------------- Schur LM

ResidualFn = Callable[[Any, Array, Array, Any], tuple[Array, Array]]


def _robust(r: Array, depth: Array, mask: Array, huber: float):
    err = jnp.sqrt(jnp.sum(r**2, axis=-1) + 1e-20)
    valid = mask & (depth > 1e-6)
    w = jnp.where(valid, huber_weights(err, huber), 0.0)
    cost = jnp.sum(jnp.where(valid, huber_cost(err, huber), 0.0))
    return err, valid, w, cost


def _zeros_local(obs, dtype):
    return jnp.zeros(obs["cols"].shape, dtype)


def _normal_equations(residual_fn, cams, points, pt_idx, obs, mask, n, huber,
                      jacobian_fn=None):
    """Gauss–Newton blocks of the IRLS-weighted problem.

    Per-observation Jacobians ``[O, 2, k]`` (k = ``obs["cols"].shape[1]``) and ``[O, 2, 3]``
    come from ``jacfwd`` with one tangent shared by all observations (residual o depends on
    its own slice only); the blocks are scattered into the camera columns.

    Returns ``(Hcc [n,n], gc [n], V [P,3,3], gp [P,3], W [P,n,3], cost)``.
    """
    P = points.shape[0]
    cols = obs["cols"]
    n_obs, k = cols.shape
    pts_obs = points[pt_idx]
    zl = _zeros_local(obs, points.dtype)
    if jacobian_fn is not None:
        r, depth, Jc, Jp = jacobian_fn(cams, pts_obs, obs)
    else:
        r, depth = residual_fn(cams, zl, pts_obs, obs)
        Jc = jax.jacfwd(
            lambda d: residual_fn(cams, jnp.broadcast_to(d[None, :], (n_obs, k)), pts_obs,
                                  obs)[0]
        )(jnp.zeros((k,), points.dtype))  # [O,2,k]
        Jp = jax.jacfwd(lambda dp: residual_fn(cams, zl, pts_obs + dp[None, :], obs)[0])(
            jnp.zeros((3,), points.dtype)
        )  # [O,2,3]
    _, _, w, cost = _robust(r, depth, mask, huber)
    Hloc = jnp.einsum("oia,o,oib->oab", Jc, w, Jc)
    Hcc = jnp.zeros((n, n), points.dtype).at[cols[:, :, None], cols[:, None, :]].add(Hloc)
    gc = jnp.zeros((n,), points.dtype).at[cols].add(jnp.einsum("oia,o,oi->oa", Jc, w, r))
    V = jax.ops.segment_sum(jnp.einsum("oia,o,oib->oab", Jp, w, Jp), pt_idx, P)
    gp = jax.ops.segment_sum(jnp.einsum("oia,o,oi->oa", Jp, w, r), pt_idx, P)
    Wloc = jnp.einsum("oia,o,oib->oab", Jc, w, Jp)  # [O,k,3]
    W = jnp.zeros((P, n, 3), points.dtype).at[pt_idx[:, None], cols].add(Wloc)
    return Hcc, gc, V, gp, W, cost


def _damp(H: Array, lam: Array) -> Array:
    d = jnp.diagonal(H, axis1=-2, axis2=-1)
    eye = jnp.eye(H.shape[-1], dtype=H.dtype).reshape((1,) * (H.ndim - 2) + H.shape[-2:])
    return H + (lam * d + 1e-9)[..., :, None] * eye


def schur_lm_step(residual_fn, cams, points, pt_idx, obs, mask, free, lam, huber,
                  jacobian_fn=None):
    """One damped Gauss–Newton step with the points eliminated by Schur complement.

    Args:
      residual_fn: ``(cams, dloc [O,k], pts_obs [O,3], obs) -> (residual [O,2], depth [O])``
        where ``dloc = delta[obs["cols"]]`` is each observation's slice of the tangent
        update ``delta [n]`` (so residual o depends on its own ``k`` columns only).
      cams: camera-side pytree with a ``retract(delta [n])`` method.
      points: ``[P, 3]`` world points.
      pt_idx: ``[O]`` int32 point index of each observation.
      obs: dict of per-observation data passed to ``residual_fn``; must hold
        ``"cols": [O, k]`` int32, the tangent columns of each observation.
      mask: ``[O]`` bool, observations in use.
      free: ``[n]`` bool, camera-side parameters allowed to move.
      lam: Marquardt damping (``H + lam * diag(H)``), ``[]``.
      huber: Huber threshold (pixels).
      jacobian_fn: optional ``(cams, pts_obs, obs) -> (residual, depth, J_cam [O,2,k],
        J_point [O,2,3])`` analytic replacement for the autodiff Jacobians.

    Returns:
      ``(delta_c [n], delta_p [P, 3], cost)``: the step and the cost at the current state.
    """
    n = free.shape[0]
    Hcc, gc, V, gp, W, cost = _normal_equations(residual_fn, cams, points, pt_idx, obs, mask, n,
                                                huber, jacobian_fn)
    fm = free.astype(Hcc.dtype)
    A = _damp(Hcc, lam) * (fm[:, None] * fm[None, :]) + jnp.diag(1.0 - fm)
    gc = gc * fm
    W = W * fm[None, :, None]
    Vinv = jnp.linalg.inv(_damp(V, lam))  # [P,3,3]
    Y = jnp.einsum("pna,pab->pnb", W, Vinv)
    P = W.shape[0]
    # One GEMM over the flattened (point, 3) axis: much faster on CPU than a batched einsum.
    Yf = jnp.transpose(Y, (1, 0, 2)).reshape(n, 3 * P)
    Wf = jnp.transpose(W, (1, 0, 2)).reshape(n, 3 * P)
    S = A - Yf @ Wf.T
    rhs = -gc + jnp.einsum("pna,pab,pb->n", W, Vinv, gp)
    dc = jnp.linalg.solve(S, rhs)
    dp = -jnp.einsum("pab,pb->pa", Vinv, gp + jnp.einsum("pna,n->pa", W, dc))
    return dc, dp, cost


def camera_std(residual_fn, cams, points, pt_idx, obs, mask, free, huber, jacobian_fn=None):
    """Standard deviations of the free camera-side parameters at a solution (Gauss–Newton).

    The marginal covariance of the camera block is the inverse of the Schur complement
    ``S = Hcc - W V⁻¹ Wᵀ`` (points eliminated, so their uncertainty is accounted for),
    scaled by the residual variance per coordinate (``cost``-free: the IRLS-weighted sum of
    squares over ``2 · inliers - n_free - 3 P``). Fixed (gauge) entries get 0.

    Returns:
      ``[n]`` standard deviations, in the units of the tangent (log-focal: relative focal).
    """
    n = free.shape[0]
    P = points.shape[0]
    r, depth = residual_fn(cams, _zeros_local(obs, points.dtype), points[pt_idx], obs)
    # Points seen by fewer than two kept observations have no depth: leave them out.
    valid0 = mask & (depth > 1e-6) & jnp.all(jnp.isfinite(r), -1)
    cnt = jnp.zeros((P,), jnp.int32).at[pt_idx].add(valid0.astype(jnp.int32))
    mask = valid0 & (cnt[pt_idx] >= 2)
    Hcc, _, V, _, W, _ = _normal_equations(residual_fn, cams, points, pt_idx, obs, mask, n,
                                           huber, jacobian_fn)
    _, _, w, _ = _robust(r, depth, mask, huber)
    r = jnp.where(mask[:, None], r, 0.0)
    fm = free.astype(Hcc.dtype)
    A = Hcc * (fm[:, None] * fm[None, :]) + jnp.diag(1.0 - fm)
    W = W * fm[None, :, None]
    # Pseudo-inverse of each point block: a point whose rays coincide (depth unobserved)
    # contributes nothing along that direction instead of an infinite inverse.
    ev, evec = jnp.linalg.eigh(V)
    keep = ev > 1e-6 * jnp.max(ev, axis=-1, keepdims=True) + 1e-20
    inv_ev = jnp.where(keep, 1.0 / jnp.where(keep, ev, 1.0), 0.0)
    Vinv = jnp.einsum("pij,pj,pkj->pik", evec, inv_ev, evec)
    Y = jnp.einsum("pna,pab->pnb", W, Vinv)
    Yf = jnp.transpose(Y, (1, 0, 2)).reshape(n, 3 * P)
    Wf = jnp.transpose(W, (1, 0, 2)).reshape(n, 3 * P)
    S = A - Yf @ Wf.T
    seen = jnp.zeros((P,), jnp.int32).at[pt_idx].add((w > 0).astype(jnp.int32)) > 0
    dof = jnp.maximum(2.0 * jnp.sum(w > 0) - jnp.sum(fm) - 3.0 * jnp.sum(seen), 1.0)
    sigma2 = jnp.sum(w[:, None] * r**2) / dof
    cov = jnp.linalg.inv(S)
    return jnp.sqrt(jnp.maximum(jnp.diagonal(cov), 0.0) * sigma2) * fm


def dense_lm_step(residual_fn, cams, points, pt_idx, obs, mask, free, lam, huber):
    """Reference for `schur_lm_step`: the same step from the full dense normal equations.

    Only for small problems (builds an ``[n + 3P]²`` matrix); same arguments and returns.
    """
    n = free.shape[0]
    P = points.shape[0]

    def res_all(x):
        dc, dp = x[:n], x[n:].reshape(P, 3)
        return residual_fn(cams, dc[obs["cols"]], (points + dp)[pt_idx], obs)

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
    r, depth = residual_fn(cams, _zeros_local(obs, points.dtype), points[pt_idx], obs)
    err = jnp.sqrt(jnp.sum(r**2, axis=-1))
    valid = base_mask & (depth > 1e-6) & jnp.isfinite(err)
    e = jnp.where(valid, err, jnp.nan)
    med = jnp.nanmedian(e)
    mad = jnp.nanmedian(jnp.abs(e - med))
    thr = jnp.maximum(med + cfg.mad_k * mad, cfg.min_reject_px)
    return valid & (err <= thr)


def _cost(residual_fn, cams, points, pt_idx, obs, mask, n, huber):
    r, depth = residual_fn(cams, _zeros_local(obs, points.dtype), points[pt_idx], obs)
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
    jacobian_fn=None,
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
                                      cfg.huber, jacobian_fn)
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
            lam = jnp.where(accept, jnp.maximum(lam / 3.0, 1e-7), lam * 4.0)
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
    r, depth = residual_fn(cams, _zeros_local(obs, points.dtype), points[pt_idx], obs)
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
    num_frames: Array | int | None = None,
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
      num_frames: the first ``num_frames`` poses are real (default: all T); the others are
        capacity padding (no observations) and held fixed, so one compiled solve serves
        every window up to T frames. May be traced.

    Gauge: pose 0 fixed, and the dominant component of the last (real) pose's translation
    increment (removes the scale direction to first order); apply `normalize_scale` after.

    Returns:
      ``(CentralCams, points [P, 3], LMInfo)``.
    """
    T = cams.num_frames
    free = jnp.ones((1 + 6 * T,), bool).at[1:7].set(False)
    nf = T if num_frames is None else num_frames
    if num_frames is not None:
        free = free.at[1:].set(free[1:] & jnp.repeat(jnp.arange(T) < num_frames, 6))
    # Scale gauge: fix the dominant translation component of the last pose (first order).
    i_s = jnp.argmax(jnp.abs(cams.cam_from_world.wxyz_xyz[nf - 1, 4:]))
    free = free.at[1 + 6 * (nf - 1) + i_s].set(nf < 2)
    if fix_focal:
        free = free.at[0].set(False)
    obs = {"frame": frame_idx, "uv": uv, "principal": principal,
           "cols": central_cols(frame_idx)}
    return schur_lm(central_residuals, cams, points, pt_idx, obs, mask, free, config,
                    central_jacobians)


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
    num_frames: Array | int | None = None,
):
    """Joint rig BA over K focals, ``cam_from_central [K]``, ``central_from_world [T]``, points.

    Observation ``o`` sees point ``pt_idx[o]`` in camera ``cam_idx[o]`` at timestep
    ``frame_idx[o]`` through ``cam_from_central[k] @ central_from_world[t]``.
    Gauge: ``cam_from_central[central]`` and ``central_from_world[0]`` fixed, and the dominant
    translation increment of ``central_from_world[T-1]`` (scale). ``num_frames``: as in
    `central_ba` (central poses from ``num_frames`` on are padding, held fixed; the scale
    gauge is on the last real one).

    Returns:
      ``(RigCams, points [P, 3], LMInfo)``.
    """
    free, obs = _rig_problem(cams, cam_idx, frame_idx, uv, principal, central, num_frames)
    return schur_lm(rig_residuals, cams, points, pt_idx, obs, mask, free, config,
                    rig_jacobians)


def _rig_problem(cams: RigCams, cam_idx, frame_idx, uv, principal, central: int,
                 num_frames=None):
    """Gauge mask ``free`` and observation dict of the joint rig BA."""
    K = cams.log_focal.shape[0]
    T = cams.central_from_world.wxyz_xyz.shape[0]
    free = jnp.ones((7 * K + 6 * T,), bool)
    free = free.at[K + 6 * central : K + 6 * central + 6].set(False)
    free = free.at[7 * K : 7 * K + 6].set(False)
    nf = T if num_frames is None else num_frames
    if num_frames is not None:
        # Padding central poses (no observations): held fixed (identity normal block).
        free = free.at[7 * K :].set(free[7 * K :] & jnp.repeat(jnp.arange(T) < num_frames, 6))
    # Scale gauge: fix the dominant translation component of the last central pose.
    i_s = jnp.argmax(jnp.abs(cams.central_from_world.wxyz_xyz[nf - 1, 4:]))
    free = free.at[7 * K + 6 * (nf - 1) + i_s].set(nf < 2)
    obs = {"cam": cam_idx, "frame": frame_idx, "uv": uv, "principal": principal,
           "cols": rig_cols(cam_idx, frame_idx, K)}
    return free, obs


def rig_refit_points(cams: RigCams, points, pt_idx, cam_idx, frame_idx, uv, mask,
                     principal, central: int, config: LMConfig = LMConfig(),
                     num_frames=None) -> Array:
    """``[P, 3]`` points re-fitted to observations ``uv`` with the cameras held fixed (a
    Huber LM over the points alone; every camera column is frozen). Arguments as
    `rig_ba`; ``mask`` the observations to use (e.g. the BA's final inliers), as given:
    one round, no median/MAD rejection."""
    free, obs = _rig_problem(cams, cam_idx, frame_idx, uv, principal, central, num_frames)
    cfg = dataclasses.replace(config, rounds=1, min_reject_px=float("inf"))
    _, out, _ = schur_lm(rig_residuals, cams, points, pt_idx, obs, mask,
                         jnp.zeros_like(free), cfg, rig_jacobians)
    return out


def rig_inliers(cams: RigCams, points, pt_idx, cam_idx, frame_idx, uv, mask, principal,
                central: int, config: LMConfig = LMConfig(), num_frames=None) -> Array:
    """``[O]`` bool: the observations (``mask``) the joint rig BA's rejection rule keeps at
    this solution (within ``max(median + mad_k MAD, min_reject_px)``; arguments as
    `rig_ba`)."""
    free, obs = _rig_problem(cams, cam_idx, frame_idx, uv, principal, central, num_frames)
    return _reject_mask(rig_residuals, cams, points, pt_idx, obs, mask, free.shape[0], config)


def rig_focal_std(cams: RigCams, points, pt_idx, cam_idx, frame_idx, uv, mask, principal,
                  central: int, huber: float = 1.0, num_frames=None) -> Array:
    """``[K]`` standard deviation of each camera's log-focal (≈ relative focal error) at a
    joint rig BA solution (`camera_std`; ``mask`` = the BA's final inliers; ``num_frames``
    as in `rig_ba`)."""
    free, obs = _rig_problem(cams, cam_idx, frame_idx, uv, principal, central, num_frames)
    K = cams.log_focal.shape[0]
    return camera_std(rig_residuals, cams, points, pt_idx, obs, mask, free, huber,
                      rig_jacobians)[:K]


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
