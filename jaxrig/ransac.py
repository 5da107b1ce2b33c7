"""Batched PnP RANSAC with unknown focal length, in JAX.

Minimal solver: the direct linear transform (DLT) from 6 correspondences (12 equations
for the 11 degrees of freedom of a 3×4 projection matrix, solved as the right singular
vector of the smallest singular value after Hartley normalisation of both point sets).
With the principal point known (pixels are centred on it first) and square pixels, the
projection matrix is ``P = λ diag(f, f, 1) [R | t]``, so

    f = (|m1| + |m2|) / (2 |m3|),   λ = sign(det M) |m3|,   R = orth(diag(1/f, 1/f, 1) M / λ)

with ``m_i`` the rows of ``M = P[:, :3]`` (``orth`` projects onto SO(3) via SVD). The
DLT needs non-coplanar points; degenerate samples simply score badly.

Planar-safe solver (``focal_grid`` given): a 4-point sample, calibrated P3P (`p3p`:
Grunert's distance ratios, one quartic solved in closed form) on three of the points at
every focal of a log-spaced grid, and the (focal, solution) that reprojects the fourth
point best is the hypothesis (`p4p_focal_grid`). Four points determine pose and focal
whether or not they are coplanar (a plane's homography has 8 degrees of freedom, pose +
focal 7), so road and facade overlaps register; the grid only has to bracket the focal,
the local optimisation below makes it exact. Real rigs' overlaps are often planar.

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

__all__ = [
    "PnPResult",
    "dlt_pose_focal",
    "p3p",
    "p4p_focal_grid",
    "pnp_ransac",
    "pnp_ransac_batched",
    "quartic_real_roots",
    "refine_pose_focal",
]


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


# ----------------------------------------------------------------------------- P3P


def _cubic_max_root(a2: Array, a1: Array, a0: Array) -> Array:
    """Largest real root of ``m³ + a2 m² + a1 m + a0`` (Cardano / trigonometric, + Newton)."""
    P = a1 - a2**2 / 3.0
    Q = 2.0 * a2**3 / 27.0 - a2 * a1 / 3.0 + a0
    disc = Q**2 / 4.0 + P**3 / 27.0
    sd = jnp.sqrt(jnp.maximum(disc, 0.0))
    z1 = jnp.cbrt(-Q / 2.0 + sd) + jnp.cbrt(-Q / 2.0 - sd)
    Pn = jnp.minimum(P, -1e-30)
    arg = jnp.clip(1.5 * Q / Pn * jnp.sqrt(-3.0 / Pn), -1.0, 1.0)
    z3 = 2.0 * jnp.sqrt(-Pn / 3.0) * jnp.cos(jnp.arccos(arg) / 3.0)
    m = jnp.where(disc > 0, z1, z3) - a2 / 3.0
    for _ in range(2):
        fm = ((m + a2) * m + a1) * m + a0
        dm = (3.0 * m + 2.0 * a2) * m + a1
        m = jnp.where(jnp.abs(dm) > 1e-20, m - fm / jnp.where(jnp.abs(dm) > 1e-20, dm, 1.0), m)
    return m


def quartic_real_roots(coef: Array) -> tuple[Array, Array]:
    """Real roots of ``c0 x⁴ + c1 x³ + c2 x² + c3 x + c4`` (Ferrari, + 2 Newton steps).

    Args:
      coef: ``[5]`` real coefficients, highest degree first.

    Returns:
      ``(roots [4], real [4] bool)``: non-real (or degenerate, ``c0 ≈ 0``) roots are flagged.
    """
    c0 = coef[0]
    ok0 = jnp.abs(c0) > 1e-12 * jnp.max(jnp.abs(coef))
    c0s = jnp.where(ok0, c0, 1.0)
    a, b, c, d = coef[1] / c0s, coef[2] / c0s, coef[3] / c0s, coef[4] / c0s
    p = b - 3.0 * a**2 / 8.0
    q = c - a * b / 2.0 + a**3 / 8.0
    r = d - a * c / 4.0 + a**2 * b / 16.0 - 3.0 * a**4 / 256.0
    m = _cubic_max_root(p, p**2 / 4.0 - r, -(q**2) / 8.0)
    m = jnp.maximum(m, 1e-12)
    s = jnp.sqrt(2.0 * m)
    h = q / (2.0 * s)
    d1 = s**2 - 4.0 * (p / 2.0 + m + h)   # y² - s y + (p/2 + m + h)
    d2 = s**2 - 4.0 * (p / 2.0 + m - h)   # y² + s y + (p/2 + m - h)
    # A slightly negative discriminant is a float32 double root: keep it (extra roots are
    # harmless, the RANSAC scores them out; a lost root is a lost solution).
    scale = 1e-4 * (1.0 + s**2 + jnp.abs(p) + jnp.abs(m))
    r1, r2 = jnp.sqrt(jnp.maximum(d1, 0.0)), jnp.sqrt(jnp.maximum(d2, 0.0))
    y = jnp.stack([(s + r1) / 2.0, (s - r1) / 2.0, (-s + r2) / 2.0, (-s - r2) / 2.0])
    real = jnp.stack([d1 > -scale, d1 > -scale, d2 > -scale, d2 > -scale]) & ok0
    x = y - a / 4.0
    for _ in range(2):
        fx = (((x + a) * x + b) * x + c) * x + d
        dx = ((4.0 * x + 3.0 * a) * x + 2.0 * b) * x + c
        safe = jnp.abs(dx) > 1e-20
        x = jnp.where(safe, x - fx / jnp.where(safe, dx, 1.0), x)
    return x, real & jnp.all(jnp.isfinite(x))


def _frame(p: Array) -> Array:
    """Orthonormal frame ``[3, 3]`` (columns) of a triangle ``p [3, 3]`` (rows = points)."""
    e1 = p[1] - p[0]
    e1 = e1 / jnp.maximum(jnp.linalg.norm(e1), 1e-20)
    n = jnp.cross(p[1] - p[0], p[2] - p[0])
    e3 = n / jnp.maximum(jnp.linalg.norm(n), 1e-20)
    return jnp.stack([e1, jnp.cross(e3, e1), e3], -1)


def p3p(X: Array, y: Array) -> tuple[Array, Array, Array]:
    """Calibrated P3P (Grunert's distance ratios, a quartic solved by Ferrari).

    Unknown distances ``s_i`` along the unit bearings ``y_i`` satisfy the three laws of
    cosines ``s_i² + s_j² - 2 s_i s_j (y_i·y_j) = |X_i - X_j|²``. With ``u = s2/s1``,
    ``v = s3/s1`` the two ratios of these equations are quadratics in ``u``; their
    difference is linear in ``u`` (``u = N(v) / D(v)``), and substituting back gives a
    quartic in ``v``. The pose is then the rigid motion between the triangle ``X`` and the
    triangle ``s_i y_i`` (exact for 3 points: aligned orthonormal frames).

    Args:
      X: ``[3, 3]`` world points (rows).
      y: ``[3, 3]`` unit bearing vectors in the camera frame (rows).

    Returns:
      ``(R [4, 3, 3], t [4, 3], valid [4])``: up to four ``cam_from_world`` solutions.
    """
    c12, c13, c23 = y[0] @ y[1], y[0] @ y[2], y[1] @ y[2]
    a12 = jnp.sum((X[0] - X[1]) ** 2)
    a13 = jnp.maximum(jnp.sum((X[0] - X[2]) ** 2), 1e-30)
    a23 = jnp.sum((X[1] - X[2]) ** 2)
    A, B = a12 / a13, a23 / a13
    qv = jnp.stack([jnp.ones_like(c13), -2.0 * c13, jnp.ones_like(c13)])      # v² - 2 c13 v + 1
    Nv = jnp.stack([-1.0 - (A - B), 2.0 * c13 * (A - B), 1.0 - (A - B)])     # 1 - v² - (A-B) q
    Dv = jnp.stack([-2.0 * c23, 2.0 * c12])                                   # 2 c12 - 2 c23 v
    D2 = jnp.convolve(Dv, Dv)
    quart = (jnp.convolve(Nv, Nv) + jnp.concatenate([jnp.zeros(2, D2.dtype), D2])
             - 2.0 * c12 * jnp.concatenate([jnp.zeros(1, D2.dtype), jnp.convolve(Nv, Dv)])
             - A * jnp.convolve(qv, D2))
    v, real = quartic_real_roots(quart)
    qval = (v - 2.0 * c13) * v + 1.0
    Dval = 2.0 * c12 - 2.0 * c23 * v
    Nval = 1.0 - v**2 - (A - B) * qval
    u = Nval / jnp.where(jnp.abs(Dval) > 1e-12, Dval, 1e-12)
    s1 = jnp.sqrt(a13 / jnp.maximum(qval, 1e-30))
    valid = real & (qval > 1e-12) & (jnp.abs(Dval) > 1e-12) & (u > 0) & (v > 0)
    Mw = _frame(X)
    a = jnp.stack([a12, a13, a23])
    cc = jnp.stack([c12, c13, c23])
    ii, jj = jnp.array([0, 0, 1]), jnp.array([1, 2, 2])

    def polish(s):
        # Newton on the three laws of cosines (float32 quartic roots are ~1e-3 accurate).
        for _ in range(2):
            si, sj = s[ii], s[jj]
            F = si**2 + sj**2 - 2.0 * si * sj * cc - a
            J = jnp.zeros((3, 3), s.dtype)
            J = J.at[jnp.arange(3), ii].add(2.0 * si - 2.0 * sj * cc)
            J = J.at[jnp.arange(3), jj].add(2.0 * sj - 2.0 * si * cc)
            ds = jnp.linalg.solve(J + 1e-12 * jnp.eye(3, dtype=s.dtype), F)
            s = jnp.where(jnp.all(jnp.isfinite(ds)), s - ds, s)
        return s

    def pose(s1_, u_, v_):
        s = polish(jnp.stack([s1_, s1_ * u_, s1_ * v_]))
        Pc = s[:, None] * y
        R = _frame(Pc) @ Mw.T
        t = jnp.mean(Pc, 0) - R @ jnp.mean(X, 0)
        return R, t

    R, t = jax.vmap(pose)(s1, u, v)
    valid = valid & jnp.all(jnp.isfinite(R), axis=(-1, -2)) & jnp.all(jnp.isfinite(t), -1)
    return R, t, valid


def p4p_focal_grid(X: Array, uvc: Array, focals: Array) -> tuple[Array, Array, Array, Array]:
    """Pose and focal from 4 points: P3P on the first three at every focal of a grid, the
    (focal, solution) whose reprojection of the fourth point is closest wins.

    Works for coplanar points (unlike the DLT). The focal is only as fine as the grid; the
    RANSAC refines the winner on its inliers.

    Args:
      X: ``[4, 3]`` world points; uvc: ``[4, 2]`` pixels relative to the principal point;
      focals: ``[G]`` candidate focal lengths (pixels).

    Returns:
      ``(R [3,3], t [3], f [], err4 [])`` with ``err4`` the fourth point's error (pixels;
      ``inf`` when no focal gave a valid solution).
    """

    def at(f):
        b = jnp.concatenate([uvc / f, jnp.ones_like(uvc[:, :1])], -1)
        b = b / jnp.linalg.norm(b, axis=-1, keepdims=True)
        R, t, valid = p3p(X[:3], b[:3])
        pc = jnp.einsum("sij,j->si", R, X[3]) + t
        z = pc[:, 2]
        uv4 = f * pc[:, :2] / jnp.where(jnp.abs(z) > 1e-12, z, 1e-12)[:, None]
        # The three sample points must also lie in front of the camera.
        zs = jnp.einsum("sij,nj->sni", R, X[:3])[..., 2] + t[:, None, 2]
        ok = valid & (z > 0) & jnp.all(zs > 0, -1)
        e = jnp.where(ok, jnp.linalg.norm(uv4 - uvc[3][None, :], axis=-1), jnp.inf)
        return R, t, e

    R, t, e = jax.vmap(at)(focals)              # [G,4,3,3], [G,4,3], [G,4]
    i = jnp.argmin(e.ravel())
    g, s = i // 4, i % 4
    return R[g, s], t[g, s], focals[g], e[g, s]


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
    focal_grid: Array | None = None,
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
      focal_grid: ``[G]`` candidate focals (pixels). Given, each hypothesis is a 4-point
        sample solved by `p4p_focal_grid` (P3P at every grid focal; planar-safe); ``None``:
        the 6-point DLT (needs non-coplanar points).

    Returns:
      `PnPResult` with empty batch shape.
    """
    N = points.shape[0]
    uvc = uv - principal[None, :]
    nv = jnp.sum(valid)
    order = jnp.argsort(~valid, stable=True)
    ns = 6 if focal_grid is None else 4
    u = jax.random.uniform(key, (num_hypotheses, ns))
    sidx = order[jnp.clip(jnp.floor(u * nv).astype(jnp.int32), 0, N - 1)]  # [H,ns]
    ss = jnp.sort(sidx, axis=-1)
    distinct = jnp.all(ss[:, 1:] != ss[:, :-1], axis=-1)
    th2 = threshold_px**2
    vf = valid.astype(points.dtype)

    def hyp(idx):
        if focal_grid is None:
            R, t, f = dlt_pose_focal(points[idx], uvc[idx], jnp.ones((6,), points.dtype))
        else:
            R, t, f, _ = p4p_focal_grid(points[idx], uvc[idx], focal_grid)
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

    def lo_round(_, carry):  # local optimisation: refine on the inliers, re-select them
        pose, f, inl, _, _ = carry
        T = jaxlie.SE3(pose)
        T, f = refine_pose_focal(T.rotation().as_matrix(), T.translation(), f, points, uvc,
                                 inl.astype(points.dtype), iters=refine_iters)
        e, z = _project(T.rotation().as_matrix(), T.translation(), f, points, uvc)
        return T.wxyz_xyz, f, valid & (z > 0) & (e < threshold_px), e, z

    # One loop body, not lo_rounds unrolled copies of the refinement: it dominates the
    # compile of the whole RANSAC (jacfwd + LM solve per round).
    pose, f, inl, e, z = jax.lax.fori_loop(0, lo_rounds, lo_round, (T.wxyz_xyz, f, inl, e, z))
    T = jaxlie.SE3(pose)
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
    focal_grid: Array | None = None,
    **kwargs,
) -> PnPResult:
    """`pnp_ransac` vmapped over independent problems.

    Args:
      key: one PRNG key (split per problem).
      points: ``[B, N, 3]``; uv: ``[B, N, 2]``; valid: ``[B, N]``; principal: ``[2]``.
      focal_grid: ``None``, ``[G]`` shared by every problem, or ``[B, G]`` one grid per
        problem (e.g. ``[B, 1]``: each camera at its known focal).
      kwargs: static settings of `pnp_ransac`.

    Returns:
      `PnPResult` with batch ``[B]``.
    """
    keys = jax.random.split(key, points.shape[0])
    if focal_grid is not None and jnp.ndim(focal_grid) == 2:
        fn = lambda k, p, q, v, f: pnp_ransac(k, p, q, v, principal, focal_grid=f, **kwargs)
        return jax.vmap(fn)(keys, points, uv, valid, focal_grid)
    fn = lambda k, p, q, v: pnp_ransac(k, p, q, v, principal, focal_grid=focal_grid, **kwargs)
    return jax.vmap(fn)(keys, points, uv, valid)
