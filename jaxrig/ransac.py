"""Batched PnP RANSAC with unknown focal length, in JAX.

Minimal solver: the direct linear transform (DLT) from 6 correspondences (12 equations
for the 11 degrees of freedom of a 3×4 projection matrix, solved as the right singular
vector of the smallest singular value after Hartley normalisation of both point sets).
With the principal point known (pixels are centred on it first) and square pixels, the
projection matrix is ``P = λ diag(f, f, 1) [R | t]``, so

    f = (|m1| + |m2|) / (2 |m3|),   λ = sign(det M) |m3|,   R = orth(diag(1/f, 1/f, 1) M / λ)

with ``m_i`` the rows of ``M = P[:, :3]`` (``orth`` projects onto SO(3) via SVD). The
DLT needs non-coplanar points; degenerate samples simply score badly.

Hypotheses are vmapped, scored by MSAC (truncated squared reprojection error; points
behind the camera count as outliers), the best one is refined on its inliers by
Gauss–Newton over the pose and log-focal (local optimisation, ``lo_rounds`` rounds), and
the inlier set is recomputed. `pnp_ransac_batched` vmaps the whole estimator over a
batch of independent problems (cameras × timesteps), padded to a common size with a
``valid`` mask.

Coordinates: OpenCV camera axes, pixel centres at +0.5 (`jaxrig.camera`); the
``principal`` point is in the same pixel coordinates. Nothing here is jitted.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import jaxlie
from jax import Array

from jaxrig.ba import se3_apply_one

__all__ = ["PnPResult", "dlt_pose_focal", "pnp_ransac", "pnp_ransac_batched", "refine_pose_focal"]


class PnPResult(eqx.Module):
    """Result of (batched) PnP RANSAC. Leading batch ``[...]`` is empty for one problem.

    Attributes:
      cam_from_world: SE3 batch ``[...]``.
      focal: ``[...]`` focal length in pixels.
      inlier: ``[..., N]`` bool, correspondences within the threshold of the final model.
      num_inliers: ``[...]`` int32.
      rmse_px: ``[...]`` RMS reprojection error over the inliers (pixels).
      ok: ``[...]`` bool, a model with at least ``min_inliers`` inliers was found.
    """

    cam_from_world: jaxlie.SE3
    focal: Array
    inlier: Array
    num_inliers: Array
    rmse_px: Array
    ok: Array


def _project(R, t, f, X, uvc):
    """Errors ``[N]`` and depths ``[N]`` of points ``X [N,3]`` against centred pixels."""
    pc = jnp.einsum("ij,nj->ni", R, X) + t[None, :]
    z = pc[:, 2]
    zs = jnp.where(jnp.abs(z) < 1e-9, 1e-9, z)
    uv = f * pc[:, :2] / zs[:, None]
    return jnp.linalg.norm(uv - uvc, axis=-1), z


def dlt_pose_focal(X: Array, uvc: Array, w: Array) -> tuple[Array, Array, Array]:
    """Weighted DLT pose and focal from ``n ≥ 6`` correspondences.

    Args:
      X: ``[n, 3]`` world points.
      uvc: ``[n, 2]`` pixels relative to the principal point.
      w: ``[n]`` non-negative weights (0 drops a correspondence).

    Returns:
      ``(R [3,3], t [3], f [])``: ``cam_from_world`` rotation, translation and focal (pixels).
    """
    ws = jnp.maximum(jnp.sum(w), 1e-12)
    c3 = jnp.sum(w[:, None] * X, 0) / ws
    s3 = jnp.sqrt(jnp.sum(w * jnp.sum((X - c3[None, :]) ** 2, -1)) / ws / 3.0) + 1e-12
    s2 = jnp.sqrt(jnp.sum(w * jnp.sum(uvc**2, -1)) / ws / 2.0) + 1e-12
    Xn = (X - c3[None, :]) / s3
    un = uvc / s2
    Xh = jnp.concatenate([Xn, jnp.ones_like(Xn[:, :1])], -1)  # [n,4]
    zero = jnp.zeros_like(Xh)
    r1 = jnp.concatenate([Xh, zero, -un[:, :1] * Xh], -1)
    r2 = jnp.concatenate([zero, Xh, -un[:, 1:2] * Xh], -1)
    sw = jnp.sqrt(w)[:, None]
    A = jnp.concatenate([r1 * sw, r2 * sw], 0)  # [2n,12]
    _, _, vt = jnp.linalg.svd(A.T @ A)
    Pn = vt[-1].reshape(3, 4)
    # Undo the normalisation: u = s2 * Pn [ (X - c3)/s3 ; 1 ].
    Mn = Pn[:, :3] / s3
    p4 = Pn[:, 3] - Mn @ c3
    Sdiag = jnp.array([1.0, 1.0, 0.0], X.dtype) * s2 + jnp.array([0.0, 0.0, 1.0], X.dtype)
    M = Sdiag[:, None] * Mn
    p4 = Sdiag * p4
    n1, n2, n3 = (jnp.linalg.norm(M[i]) for i in range(3))
    f = 0.5 * (n1 + n2) / jnp.maximum(n3, 1e-12)
    lam = jnp.where(jnp.linalg.det(M) < 0, -1.0, 1.0) * n3
    Kinv = jnp.array([1.0, 1.0, 0.0], X.dtype) / f + jnp.array([0.0, 0.0, 1.0], X.dtype)
    R0 = Kinv[:, None] * M / lam
    U, _, Vt = jnp.linalg.svd(R0)
    d = jnp.sign(jnp.linalg.det(U @ Vt))
    R = U @ jnp.diag(jnp.stack([jnp.ones_like(d), jnp.ones_like(d), d])) @ Vt
    t = Kinv * p4 / lam
    return R, t, f


def refine_pose_focal(
    R: Array, t: Array, f: Array, X: Array, uvc: Array, w: Array, iters: int = 10,
    fix_focal: bool = False,
):
    """Damped Gauss–Newton on ``(pose tangent [6], log f)`` minimising weighted reprojection.

    Args: as `dlt_pose_focal`, plus the starting ``R [3,3], t [3], f []``.

    Returns:
      ``(cam_from_world: SE3 [], f [])``.
    """
    T0 = jaxlie.SE3.from_rotation_and_translation(jaxlie.SO3.from_matrix(R), t)

    def resid(y, T, lf):
        Tn = jaxlie.SE3.exp(y[:6]) @ T
        fn = jnp.exp(lf + jnp.where(fix_focal, 0.0, y[6]))
        pc = se3_apply_one(Tn, X)
        z = jnp.where(jnp.abs(pc[:, 2]) < 1e-9, 1e-9, pc[:, 2])
        return ((fn * pc[:, :2] / z[:, None] - uvc) * jnp.sqrt(w)[:, None]).ravel()

    def body(_, s):
        T, lf, lam = s
        y0 = jnp.zeros((7,), X.dtype)
        r = resid(y0, T, lf)
        J = jax.jacfwd(resid)(y0, T, lf)
        Hm = J.T @ J
        Hm = Hm + lam * jnp.diag(jnp.diagonal(Hm)) + 1e-9 * jnp.eye(7, dtype=X.dtype)
        dy = jnp.linalg.solve(Hm, -J.T @ r)
        dy = jnp.where(jnp.all(jnp.isfinite(dy)), dy, 0.0)
        r_new = resid(dy, T, lf)
        better = jnp.sum(r_new**2) < jnp.sum(r**2)
        Tn = jaxlie.SE3.exp(dy[:6]) @ T
        T = jax.tree.map(lambda a, b: jnp.where(better, a, b), Tn, T)
        lf = jnp.where(better & (not fix_focal), lf + dy[6], lf)
        lam = jnp.where(better, lam * 0.3, lam * 10.0)
        return T, lf, lam

    T, lf, _ = jax.lax.fori_loop(0, iters, body, (T0, jnp.log(f), jnp.asarray(1e-4, X.dtype)))
    return T, jnp.exp(lf)


def pnp_ransac(
    key: Array,
    points: Array,
    uv: Array,
    valid: Array,
    principal: Array,
    num_hypotheses: int = 512,
    threshold_px: float = 2.0,
    focal_bounds: tuple[float, float] = (50.0, 5000.0),
    lo_rounds: int = 2,
    refine_iters: int = 10,
    min_inliers: int = 12,
) -> PnPResult:
    """PnP RANSAC with unknown focal for one problem.

    Args:
      key: PRNG key.
      points: ``[N, 3]`` world points (world frame).
      uv: ``[N, 2]`` observed pixels (pixel centres at +0.5).
      valid: ``[N]`` bool, padding False.
      principal: ``[2]`` principal point in pixels.
      num_hypotheses: minimal samples drawn (vmapped).
      threshold_px: inlier threshold on the reprojection error norm.
      focal_bounds: hypotheses with a focal outside are discarded.

    Returns:
      `PnPResult` with empty batch shape.
    """
    N = points.shape[0]
    uvc = uv - principal[None, :]
    nv = jnp.sum(valid)
    order = jnp.argsort(~valid, stable=True)
    u = jax.random.uniform(key, (num_hypotheses, 6))
    sidx = order[jnp.clip(jnp.floor(u * nv).astype(jnp.int32), 0, N - 1)]  # [H,6]
    ss = jnp.sort(sidx, axis=-1)
    distinct = jnp.all(ss[:, 1:] != ss[:, :-1], axis=-1)
    th2 = threshold_px**2
    vf = valid.astype(points.dtype)

    def hyp(idx):
        R, t, f = dlt_pose_focal(points[idx], uvc[idx], jnp.ones((6,), points.dtype))
        e, z = _project(R, t, f, points, uvc)
        inl = valid & (z > 0) & (e < threshold_px)
        cost = jnp.sum(vf * jnp.where(inl, e**2, th2))
        return cost, R, t, f

    cost, Rs, ts, fs = jax.vmap(hyp)(sidx)
    good = distinct & jnp.isfinite(cost) & (fs > focal_bounds[0]) & (fs < focal_bounds[1])
    good = good & jnp.all(jnp.isfinite(Rs), axis=(-1, -2)) & jnp.all(jnp.isfinite(ts), -1)
    cost = jnp.where(good, cost, jnp.inf)
    b = jnp.argmin(cost)
    R, t, f = Rs[b], ts[b], fs[b]
    e, z = _project(R, t, f, points, uvc)
    inl = valid & (z > 0) & (e < threshold_px)
    T = jaxlie.SE3.from_rotation_and_translation(jaxlie.SO3.from_matrix(R), t)
    for _ in range(lo_rounds):
        T, f = refine_pose_focal(T.rotation().as_matrix(), T.translation(), f, points, uvc,
                                 inl.astype(points.dtype), iters=refine_iters)
        e, z = _project(T.rotation().as_matrix(), T.translation(), f, points, uvc)
        inl = valid & (z > 0) & (e < threshold_px)
    cnt = jnp.sum(inl)
    rmse = jnp.sqrt(jnp.sum(jnp.where(inl, e**2, 0.0)) / jnp.maximum(cnt, 1))
    ok = (cnt >= min_inliers) & jnp.isfinite(cost[b]) & jnp.isfinite(f)
    return PnPResult(T, f, inl, cnt.astype(jnp.int32), rmse, ok)


def pnp_ransac_batched(
    key: Array,
    points: Array,
    uv: Array,
    valid: Array,
    principal: Array,
    **kwargs,
) -> PnPResult:
    """`pnp_ransac` vmapped over independent problems.

    Args:
      key: one PRNG key (split per problem).
      points: ``[B, N, 3]``; uv: ``[B, N, 2]``; valid: ``[B, N]``; principal: ``[2]``.
      kwargs: static settings of `pnp_ransac`.

    Returns:
      `PnPResult` with batch ``[B]``.
    """
    keys = jax.random.split(key, points.shape[0])
    fn = lambda k, p, q, v: pnp_ransac(k, p, q, v, principal, **kwargs)
    return jax.vmap(fn)(keys, points, uv, valid)
