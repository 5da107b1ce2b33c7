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
