"""Batched JAX PnP RANSAC (unknown focal) against analytic cases and cv2.solvePnPRansac."""

import functools

import cv2
import jax
import jax.numpy as jnp
import jaxlie
import numpy as np
import pytest

from jaxrig import ransac
from jaxrig.ba import so3_angle_deg

W, H = 320, 240
PP = np.array([W / 2, H / 2], np.float32)


def make_case(seed, n=200, outlier_frac=0.3, noise=0.5, focal=280.0):
    rng = np.random.default_rng(seed)
    rvec = rng.normal(size=3) * 0.3
    R = cv2.Rodrigues(rvec)[0]
    t = rng.normal(size=3) * 0.5
    pc = np.stack([rng.uniform(-3, 3, n), rng.uniform(-2, 2, n), rng.uniform(4, 12, n)], -1)
    X = (pc - t) @ R  # world points: R^T (pc - t)
    uv = focal * pc[:, :2] / pc[:, 2:] + PP
    uv = uv + rng.normal(size=uv.shape) * noise
    n_out = int(outlier_frac * n)
    out = rng.choice(n, n_out, replace=False)
    uv[out] = rng.uniform([0, 0], [W, H], (n_out, 2))
    return X.astype(np.float32), uv.astype(np.float32), R, t, focal


def test_dlt_exact_on_noise_free_points():
    X, uv, R, t, f = make_case(0, n=6, outlier_frac=0.0, noise=0.0)
    R_e, t_e, f_e = jax.jit(ransac.dlt_pose_focal)(X, uv - PP, jnp.ones(6))
    np.testing.assert_allclose(f_e, f, rtol=1e-3)
    np.testing.assert_allclose(R_e, R, atol=2e-3)
    np.testing.assert_allclose(t_e, t, atol=5e-3)


def _cv2_pnp(X, uv, f, thr):
    K = np.array([[f, 0, PP[0] - 0.5], [0, f, PP[1] - 0.5], [0, 0, 1]], np.float64)
    # OpenCV pixel centres are at integer coordinates: subtract 0.5 at the boundary.
    ok, rvec, tvec, inl = cv2.solvePnPRansac(
        X.astype(np.float64), (uv - 0.5).astype(np.float64), K, None,
        reprojectionError=thr, iterationsCount=2000, confidence=0.9999)
    assert ok
    mask = np.zeros(len(X), bool)
    mask[inl.ravel()] = True
    return cv2.Rodrigues(rvec)[0], tvec.ravel(), mask


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_matches_opencv_solvepnpransac(seed):
    X, uv, R, t, f = make_case(seed)
    thr = 3.0
    solve = jax.jit(functools.partial(ransac.pnp_ransac, num_hypotheses=512, threshold_px=thr))
    res = solve(jax.random.PRNGKey(seed), jnp.asarray(X), jnp.asarray(uv),
                jnp.ones(len(X), bool), jnp.asarray(PP))
    assert bool(res.ok)
    R_cv, t_cv, inl_cv = _cv2_pnp(X, uv, f, thr)  # OpenCV gets the true focal
    R_j = np.asarray(res.cam_from_world.rotation().as_matrix())
    ang = np.degrees(np.arccos(np.clip((np.trace(R_j.T @ R_cv) - 1) / 2, -1, 1)))
    assert ang < 0.1
    inl_j = np.asarray(res.inlier)
    assert np.sum(inl_j != inl_cv) <= 0.02 * max(inl_cv.sum(), 1)
    assert abs(float(res.focal) - f) / f < 0.01


def test_batched_over_problems_and_padding():
    cases = [make_case(s, n=150 - 20 * s) for s in range(3)]
    N = 150
    Xb = np.zeros((3, N, 3), np.float32)
    uvb = np.zeros((3, N, 2), np.float32)
    vb = np.zeros((3, N), bool)
    for i, (X, uv, *_) in enumerate(cases):
        Xb[i, : len(X)], uvb[i, : len(X)], vb[i, : len(X)] = X, uv, True
        Xb[i, len(X):] = 1e3  # junk in the padding must not matter
    solve = jax.jit(functools.partial(ransac.pnp_ransac_batched, threshold_px=3.0))
    res = solve(jax.random.PRNGKey(0), jnp.asarray(Xb), jnp.asarray(uvb), jnp.asarray(vb),
                jnp.asarray(PP))
    assert res.focal.shape == (3,)
    for i, (_, _, R, _, f) in enumerate(cases):
        assert bool(res.ok[i])
        ang = so3_angle_deg(jaxlie.SO3(res.cam_from_world.wxyz_xyz[i, :4]),
                            jaxlie.SO3.from_matrix(jnp.asarray(R, jnp.float32)))
        assert float(ang) < 0.2
        assert abs(float(res.focal[i]) - f) / f < 0.01
        assert not np.asarray(res.inlier[i, int(vb[i].sum()):]).any()


def test_too_few_points_is_not_ok():
    X, uv, *_ = make_case(0, n=30, outlier_frac=0.0)
    valid = np.zeros(30, bool)
    valid[:5] = True
    res = jax.jit(ransac.pnp_ransac)(jax.random.PRNGKey(0), jnp.asarray(X), jnp.asarray(uv),
                                     jnp.asarray(valid), jnp.asarray(PP))
    assert not bool(res.ok)


# ----------------------------------------------------------------------------- planar-safe


def test_quartic_real_roots_match_numpy():
    rng = np.random.default_rng(0)
    solve = jax.jit(ransac.quartic_real_roots)
    for _ in range(50):
        roots = rng.uniform(-3, 3, 4)
        n_real = rng.integers(0, 3) * 2  # 0, 2 or 4 real roots
        if n_real < 4:
            roots[n_real:] = np.nan
        c = np.poly(roots[:n_real]) if n_real else np.ones(1)
        # complex pairs for the rest
        for _ in range((4 - n_real) // 2):
            re, im = rng.uniform(-2, 2), rng.uniform(0.3, 2)
            c = np.polymul(c, [1.0, -2 * re, re**2 + im**2])
        c = c * rng.uniform(0.5, 2.0)
        x, real = solve(jnp.asarray(c, jnp.float32))
        x, real = np.asarray(x), np.asarray(real)
        ref = np.roots(c)
        ref = np.sort(ref[np.abs(ref.imag) < 1e-6].real)
        got = np.sort(x[real])
        assert len(got) == len(ref), (c, got, ref)
        np.testing.assert_allclose(got, ref, atol=2e-3)


def _random_p3p_case(rng, planar=False):
    R = cv2.Rodrigues(rng.normal(size=3) * 0.5)[0]
    t = rng.normal(size=3) * 0.5
    pc = np.stack([rng.uniform(-3, 3, 3), rng.uniform(-2, 2, 3), rng.uniform(4, 12, 3)], -1)
    X = (pc - t) @ R
    return X, pc, R, t


def test_p3p_contains_the_true_pose_and_agrees_with_opencv():
    rng = np.random.default_rng(1)
    solve = jax.jit(ransac.p3p)
    Kc = np.array([[300.0, 0, 160], [0, 300.0, 120], [0, 0, 1]])
    best = []
    for _ in range(20):
        X, pc, R, t = _random_p3p_case(rng)
        y = pc / np.linalg.norm(pc, axis=1, keepdims=True)
        Rs, ts, valid = solve(jnp.asarray(X, jnp.float32), jnp.asarray(y, jnp.float32))
        Rs, ts = np.asarray(Rs)[np.asarray(valid)], np.asarray(ts)[np.asarray(valid)]
        err = [np.linalg.norm(Ri - R) + np.linalg.norm(ti - t)
               for Ri, ti in zip(Rs, ts, strict=True)]
        best.append(min(err))
        # OpenCV's P3P (independent implementation): every solution of it is one of ours.
        uv = pc[:, :2] / pc[:, 2:] * 300.0 + [160, 120]
        n, rv, tv = cv2.solveP3P(X.astype(np.float64), uv.astype(np.float64), Kc, None,
                                 flags=cv2.SOLVEPNP_P3P)
        for r_cv, t_cv in zip(rv, tv, strict=True):
            Rcv = cv2.Rodrigues(r_cv)[0]
            d = [np.linalg.norm(Ri - Rcv) + np.linalg.norm(ti - t_cv.ravel())
                 for Ri, ti in zip(Rs, ts, strict=True)]
            assert min(d) < 0.2, d
    # float32: near a double root (a configuration close to the P3P danger cylinder) the
    # solution degrades smoothly, as OpenCV's does in float64 less so; most are exact.
    best = np.asarray(best)
    assert np.all(best < 0.2) and np.mean(best < 2e-3) >= 0.85, best


def make_planar_case(seed, n=200, outlier_frac=0.3, noise=0.5, focal=150.0):
    """Points on one plane (a road seen by an oblique camera): the DLT is degenerate."""
    rng = np.random.default_rng(seed)
    R = cv2.Rodrigues(rng.normal(size=3) * 0.3)[0]
    t = rng.normal(size=3) * 0.5
    # plane y = 1.5 in the world, in front of the camera
    Xw = np.stack([rng.uniform(-6, 6, n), np.full(n, 1.5), rng.uniform(3, 20, n)], -1)
    pc = Xw @ R.T + t
    keep = pc[:, 2] > 1.0
    Xw, pc = Xw[keep], pc[keep]
    uv = focal * pc[:, :2] / pc[:, 2:] + PP
    inside = np.all((uv > 0) & (uv < [W, H]), 1)
    Xw, uv = Xw[inside], uv[inside]
    uv = uv + rng.normal(size=uv.shape) * noise
    n = len(Xw)
    out = rng.choice(n, int(outlier_frac * n), replace=False)
    uv[out] = rng.uniform([0, 0], [W, H], (len(out), 2))
    clean = np.ones(n, bool)
    clean[out] = False
    return Xw.astype(np.float32), uv.astype(np.float32), R, t, focal, clean


def _cv2_planar_reference(X, uv, f, clean, thr):
    """OpenCV's planar solver (IPPE + LM refinement) on the outlier-free points, and its
    inlier set.

    cv2.solvePnPRansac is no reference on planar points: without a cheirality test it
    returns the mirrored solution behind the camera (all points at negative depth
    reproject to the same pixels) in about half of the trials here.
    """
    K = np.array([[f, 0, PP[0] - 0.5], [0, f, PP[1] - 0.5], [0, 0, 1]], np.float64)
    ok, rvec, tvec = cv2.solvePnP(X[clean].astype(np.float64),
                                  (uv[clean] - 0.5).astype(np.float64), K, None,
                                  flags=cv2.SOLVEPNP_IPPE)
    assert ok
    rvec, tvec = cv2.solvePnPRefineLM(X[clean].astype(np.float64),
                                      (uv[clean] - 0.5).astype(np.float64), K, None, rvec, tvec)
    R = cv2.Rodrigues(rvec)[0]
    pc = X.astype(np.float64) @ R.T + tvec.ravel()
    q = pc[:, :2] / pc[:, 2:] * f + (PP - 0.5)
    inl = (pc[:, 2] > 0) & (np.linalg.norm(q - (uv - 0.5), axis=1) < thr)
    return R, inl


def _grid():
    return jnp.asarray(W * np.geomspace(0.15, 3.0, 40), jnp.float32)


@pytest.mark.parametrize("seed", [0, 1])
def test_p4p_focal_grid_on_noise_free_planar_points(seed):
    X, uv, R, t, f, _ = make_planar_case(seed, n=60, outlier_frac=0.0, noise=0.0)
    idx = [0, 10, 20, 30]
    R_e, t_e, f_e, e4 = jax.jit(ransac.p4p_focal_grid)(jnp.asarray(X[idx]),
                                                      jnp.asarray(uv[idx] - PP), _grid())
    step = np.geomspace(0.15, 3.0, 40)[1] / np.geomspace(0.15, 3.0, 40)[0]
    assert abs(np.log(float(f_e) / f)) <= np.log(step)  # the nearest grid focal (or next)
    assert np.isfinite(float(e4))


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_planar_grid_ransac_matches_opencv(seed):
    X, uv, R, t, f, clean = make_planar_case(seed)
    thr = 3.0
    solve = jax.jit(functools.partial(ransac.pnp_ransac, num_hypotheses=512, threshold_px=thr))
    res = solve(jax.random.PRNGKey(seed), jnp.asarray(X), jnp.asarray(uv),
                jnp.ones(len(X), bool), jnp.asarray(PP), focal_grid=_grid())
    assert bool(res.ok)
    R_cv, inl_cv = _cv2_planar_reference(X, uv, f, clean, thr)  # OpenCV gets the true focal
    R_j = np.asarray(res.cam_from_world.rotation().as_matrix())
    ang = np.degrees(np.arccos(np.clip((np.trace(R_j.T @ R_cv) - 1) / 2, -1, 1)))
    assert ang < 0.1, ang
    assert abs(float(res.focal) - f) / f < 0.01
    inl_j = np.asarray(res.inlier)
    assert np.sum(inl_j != inl_cv) <= 0.02 * max(inl_cv.sum(), 1)
    # The DLT cannot do this (coplanar points): it is the reason for the grid solver.


def test_grid_ransac_on_general_points_matches_opencv():
    X, uv, R, t, f = make_case(3)
    res = jax.jit(functools.partial(ransac.pnp_ransac, threshold_px=3.0))(
        jax.random.PRNGKey(0), jnp.asarray(X), jnp.asarray(uv), jnp.ones(len(X), bool),
        jnp.asarray(PP), focal_grid=_grid())
    R_cv, _, inl_cv = _cv2_pnp(X, uv, f, 3.0)
    R_j = np.asarray(res.cam_from_world.rotation().as_matrix())
    ang = np.degrees(np.arccos(np.clip((np.trace(R_j.T @ R_cv) - 1) / 2, -1, 1)))
    assert ang < 0.1 and abs(float(res.focal) - f) / f < 0.01
    assert np.sum(np.asarray(res.inlier) != inl_cv) <= 0.02 * max(inl_cv.sum(), 1)
