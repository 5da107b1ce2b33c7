"""Benchmark: the bootstrap's batched unknown-focal PnP RANSAC against OpenCV (issue 4).

Prints one JSON line. ``problems`` synthetic 2D-3D sets (``valid`` correspondences each,
30 % outliers, 0.5 px noise, focal 200-260 px at 320x240), padded to the bootstrap's 2048
bucket, solved at once by `jaxrig.bootstrap._pnp` (warm, min and median of 5) with the
bootstrap's settings (512 hypotheses, 40-focal log grid); and by ``cv2.solvePnPRansac``
(512 iterations, same 3 px threshold) once per problem at the true focal (an easier
problem: the focal is given) and once per problem and grid focal (the same hypothesis
space as the JAX solver). Agreement with OpenCV is `tests/test_ransac.py`.

Usage: ``python -m experiments.bench_pnp [--problems 4] [--valid 300]``
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np

W, H = 320, 240
PP = np.array([W / 2, H / 2], np.float32)


def make_case(rng, n, focal, outlier_frac=0.3, noise=0.5):
    """``(X [n, 3], uv [n, 2])``: a random camera, points 4-12 m ahead, outliers uniform."""
    import cv2

    R = cv2.Rodrigues(rng.normal(size=3) * 0.3)[0]
    t = rng.normal(size=3) * 0.5
    pc = np.stack([rng.uniform(-3, 3, n), rng.uniform(-2, 2, n), rng.uniform(4, 12, n)], -1)
    X = (pc - t) @ R
    uv = focal * pc[:, :2] / pc[:, 2:] + PP + rng.normal(size=(n, 2)) * noise
    out = rng.choice(n, int(outlier_frac * n), replace=False)
    uv[out] = rng.uniform([0, 0], [W, H], (len(out), 2))
    return X.astype(np.float32), uv.astype(np.float32)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--problems", type=int, default=4)
    ap.add_argument("--valid", type=int, default=300)
    args = ap.parse_args()
    from experiments.common import setup_jax

    setup_jax()
    import cv2
    import jax
    import jax.numpy as jnp

    from jaxrig import bootstrap as bs

    rng = np.random.default_rng(0)
    B, n, N = args.problems, args.valid, 2048
    focals = [200.0 + 20 * i for i in range(B)]
    cases = [make_case(rng, n, f) for f in focals]
    Xb = np.zeros((B, N, 3), np.float32)
    Ub = np.zeros((B, N, 2), np.float32)
    Vb = np.zeros((B, N), bool)
    for i, (X, uv) in enumerate(cases):
        Xb[i, :n], Ub[i, :n], Vb[i, :n] = X, uv, True
    cfg = bs.BootstrapConfig()
    grid = W * np.geomspace(cfg.pnp_focal_range[0], cfg.pnp_focal_range[1], cfg.pnp_focal_steps)
    a = (jnp.asarray(Xb), jnp.asarray(Ub), jnp.asarray(Vb), jnp.asarray(PP),
         jnp.asarray(grid, jnp.float32))
    kw = dict(num_hypotheses=cfg.pnp_hypotheses, threshold_px=cfg.pnp_threshold_px,
              min_inliers=cfg.min_pnp_inliers)
    jax.block_until_ready(bs._pnp(jax.random.PRNGKey(0), *a, **kw).focal)  # compile
    ts = []
    for i in range(5):
        t0 = time.perf_counter()
        res = bs._pnp(jax.random.PRNGKey(i), *a, **kw)
        jax.block_until_ready(res.focal)
        ts.append(time.perf_counter() - t0)
    ferr = max(abs(float(res.focal[i]) / f - 1) for i, f in enumerate(focals))

    def cv_all(grid_or_none):
        t0 = time.perf_counter()
        for (X, uv), f in zip(cases, focals, strict=True):
            for g in (grid_or_none if grid_or_none is not None else [f]):
                K = np.array([[g, 0, PP[0] - 0.5], [0, g, PP[1] - 0.5], [0, 0, 1]])
                cv2.solvePnPRansac(X.astype(np.float64), (uv - 0.5).astype(np.float64), K,
                                   None, reprojectionError=cfg.pnp_threshold_px,
                                   iterationsCount=cfg.pnp_hypotheses, confidence=0.9999)
        return time.perf_counter() - t0

    print(json.dumps({
        "figure": "pnp_batched_vs_opencv", "problems": B, "valid": n, "padded": N,
        "outliers": 0.3, "hypotheses": cfg.pnp_hypotheses, "focal_grid": len(grid),
        "jax_all_problems_ms_min": round(1e3 * min(ts), 1),
        "jax_all_problems_ms_median": round(1e3 * float(np.median(ts)), 1),
        "jax_focal_rel_err_max": round(ferr, 4),
        "opencv_true_focal_ms": round(1e3 * min(cv_all(None) for _ in range(3)), 1),
        "opencv_same_focal_grid_ms": round(1e3 * min(cv_all(grid) for _ in range(2)), 1),
        "opencv_threads": cv2.getNumThreads()}))


if __name__ == "__main__":
    main()
