"""Two-view triangulation with known poses, and the checks a new map point must pass.

Host-side NumPy (float64): the tracker triangulates a few hundred points per keyframe,
which is far below what a jitted kernel would win back in dispatch and padding.

* `triangulate_two_view` — linear (DLT) triangulation of ``N`` correspondences between
  two calibrated views (Hartley & Zisserman, *Multiple View Geometry*, §12.2), solved
  in normalised camera coordinates for conditioning.
* `reprojection_errors`, `parallax_deg` — the reprojection and parallax checks.
* `sampson_distance` — epipolar consistency of putative matches given the relative pose
  (first-order geometric error, H&Z eq. 11.9), used to reject matches before
  triangulating.
* `triangulate_checked` — all of the above in one call.

Conventions: OpenCV axes, ``cam_from_world`` ``[4, 4]`` matrices, pixel coordinates with
centres at +0.5 (`jaxrig.camera`); intrinsics ``(f, cx, cy)`` with square pixels.
"""

from __future__ import annotations

import numpy as np

__all__ = [
    "parallax_deg",
    "reprojection_errors",
    "sampson_distance",
    "triangulate_checked",
    "triangulate_two_view",
]


def _normalise(uv: np.ndarray, f: float, principal) -> np.ndarray:
    """``[N, 2]`` pixels → ``[N, 2]`` normalised image coordinates (z = 1 plane)."""
    return (np.asarray(uv, np.float64) - np.asarray(principal, np.float64)[None]) / float(f)


def triangulate_two_view(
    cam_a_from_world: np.ndarray,
    cam_b_from_world: np.ndarray,
    uv_a: np.ndarray,
    uv_b: np.ndarray,
    f_a: float,
    f_b: float,
    principal_a,
    principal_b,
) -> np.ndarray:
    """Linear triangulation of ``N`` correspondences.

    Args:
      cam_a_from_world, cam_b_from_world: ``[4, 4]`` poses of the two views.
      uv_a, uv_b: ``[N, 2]`` pixels in views a and b.
      f_a, f_b: focal lengths (pixels); principal_a, principal_b: ``[2]``.

    Returns:
      ``[N, 3]`` float64 world points (``nan`` rows where the system is degenerate).
    """
    xa = _normalise(uv_a, f_a, principal_a)
    xb = _normalise(uv_b, f_b, principal_b)
    Pa = np.asarray(cam_a_from_world, np.float64)[:3]
    Pb = np.asarray(cam_b_from_world, np.float64)[:3]
    # Rows x P3 - P1, y P3 - P2 for each view: A [N, 4, 4].
    A = np.stack([
        xa[:, 0:1] * Pa[2][None] - Pa[0][None],
        xa[:, 1:2] * Pa[2][None] - Pa[1][None],
        xb[:, 0:1] * Pb[2][None] - Pb[0][None],
        xb[:, 1:2] * Pb[2][None] - Pb[1][None],
    ], axis=1)
    A = A / np.maximum(np.linalg.norm(A, axis=2, keepdims=True), 1e-300)
    _, _, vt = np.linalg.svd(A)
    Xh = vt[:, -1, :]
    w = Xh[:, 3:4]
    with np.errstate(divide="ignore", invalid="ignore"):
        X = Xh[:, :3] / w
    X[~np.isfinite(X).all(1) | (np.abs(w[:, 0]) < 1e-12)] = np.nan
    return X


def reprojection_errors(
    cam_from_world: np.ndarray, X: np.ndarray, uv: np.ndarray, f: float, principal
) -> tuple[np.ndarray, np.ndarray]:
    """Reprojection error norms ``[N]`` (pixels) and depths ``[N]`` of world points ``[N, 3]``."""
    M = np.asarray(cam_from_world, np.float64)
    pc = X @ M[:3, :3].T + M[:3, 3]
    z = pc[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        proj = float(f) * pc[:, :2] / z[:, None] + np.asarray(principal, np.float64)[None]
    e = np.linalg.norm(proj - np.asarray(uv, np.float64), axis=1)
    return np.where(np.isfinite(e), e, np.inf), z


def parallax_deg(
    cam_a_from_world: np.ndarray, cam_b_from_world: np.ndarray, X: np.ndarray
) -> np.ndarray:
    """Angle ``[N]`` in degrees between the two viewing rays of each world point."""
    ca = -np.asarray(cam_a_from_world)[:3, :3].T @ np.asarray(cam_a_from_world)[:3, 3]
    cb = -np.asarray(cam_b_from_world)[:3, :3].T @ np.asarray(cam_b_from_world)[:3, 3]
    ra, rb = X - ca[None], X - cb[None]
    na = np.linalg.norm(ra, axis=1)
    nb = np.linalg.norm(rb, axis=1)
    with np.errstate(divide="ignore", invalid="ignore"):
        c = np.sum(ra * rb, axis=1) / (na * nb)
    return np.degrees(np.arccos(np.clip(np.where(np.isfinite(c), c, 1.0), -1.0, 1.0)))


def _fundamental(cam_a_from_world, cam_b_from_world, f_a, f_b, principal_a, principal_b):
    """``F [3, 3]`` with ``x_bᵀ F x_a = 0`` for pixel coordinates (homogeneous)."""
    A = np.asarray(cam_a_from_world, np.float64)
    B = np.asarray(cam_b_from_world, np.float64)
    b_from_a = B @ np.linalg.inv(A)
    R, t = b_from_a[:3, :3], b_from_a[:3, 3]
    tx = np.array([[0, -t[2], t[1]], [t[2], 0, -t[0]], [-t[1], t[0], 0]])
    E = tx @ R

    def kinv(f, p):
        return np.array([[1 / f, 0, -p[0] / f], [0, 1 / f, -p[1] / f], [0, 0, 1.0]])

    return kinv(f_b, principal_b).T @ E @ kinv(f_a, principal_a)


def sampson_distance(
    cam_a_from_world, cam_b_from_world, uv_a, uv_b, f_a, f_b, principal_a, principal_b
) -> np.ndarray:
    """Sampson epipolar distance ``[N]`` (pixels) of correspondences under the known poses.

    ``inf`` when the two views share their centre (no epipolar geometry).
    """
    F = _fundamental(cam_a_from_world, cam_b_from_world, f_a, f_b, principal_a, principal_b)
    scale = np.linalg.norm(F)
    if not np.isfinite(scale) or scale < 1e-15:
        return np.full(len(uv_a), np.inf)
    F = F / scale
    xa = np.c_[np.asarray(uv_a, np.float64), np.ones(len(uv_a))]
    xb = np.c_[np.asarray(uv_b, np.float64), np.ones(len(uv_b))]
    Fxa = xa @ F.T
    Ftxb = xb @ F
    num = np.sum(xb * Fxa, axis=1) ** 2
    den = Fxa[:, 0] ** 2 + Fxa[:, 1] ** 2 + Ftxb[:, 0] ** 2 + Ftxb[:, 1] ** 2
    with np.errstate(divide="ignore", invalid="ignore"):
        d = np.sqrt(num / den)
    return np.where(np.isfinite(d), d, np.inf)


def triangulate_checked(
    cam_a_from_world, cam_b_from_world, uv_a, uv_b, f_a, f_b, principal_a, principal_b,
    max_reproj_px: float = 2.0, min_parallax_deg: float = 1.0, max_depth: float = np.inf,
) -> tuple[np.ndarray, np.ndarray]:
    """Triangulate and keep the points that pass every check.

    Checks: finite, positive depth in both views (and below ``max_depth``), reprojection
    error below ``max_reproj_px`` in both views, parallax above ``min_parallax_deg``.

    Returns:
      ``(X [N, 3] float64, ok [N] bool)``.
    """
    X = triangulate_two_view(cam_a_from_world, cam_b_from_world, uv_a, uv_b, f_a, f_b,
                             principal_a, principal_b)
    ok = np.isfinite(X).all(1)
    Xs = np.where(ok[:, None], X, 0.0)
    ea, za = reprojection_errors(cam_a_from_world, Xs, uv_a, f_a, principal_a)
    eb, zb = reprojection_errors(cam_b_from_world, Xs, uv_b, f_b, principal_b)
    par = parallax_deg(cam_a_from_world, cam_b_from_world, Xs)
    ok &= (za > 0) & (zb > 0) & (za < max_depth) & (zb < max_depth)
    ok &= (ea < max_reproj_px) & (eb < max_reproj_px) & (par >= min_parallax_deg)
    return X, ok
